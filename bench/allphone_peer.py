"""A peer baseline: how well pocketsphinx's own phone recognizer finds /p b m/ frames on the held-out sets.

    python bench/allphone_peer.py [--sets tts,real,queen] [--full] [--lw 2.0]

Pocketsphinx's allphone search (its bundled en-us acoustic model, trained on far more speech than our
corpus, with its phone n-gram: core/runtime/lip_seals' phone search, which seals where heard words cannot be aligned)
decodes each clip; the frames whose time falls inside a recognized P, B or M count as "closed", and the
same frame-level P / R / F1 over speech frames and event share as bench/eval_lipsync.py's closure
columns are printed: the recognizer alone, without the cVAE. A rule-based lip-sync tool built on
such phones (Rhubarb Lip Sync works this way) can do no better on closures than this row. On the real English
set the labels come from pocketsphinx's forced alignment with the same acoustic model, which may
flatter this row there; the TTS set's timings are the synthesizer's own.
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from voice2face.bench import eval_sets
from voice2face.bench.eval_lipsync import Tally
from voice2face.core.runtime import features
from voice2face.core.runtime.lip_seals import (
    LANGUAGE_WEIGHT,
    bilabial_frames,
    recognize,
)
from voice2face.core.training import metrics


def score_set(items: list[eval_sets.EvalItem], lw: float) -> Tally:
    tally = Tally()
    for it in items:
        n = features.frame_count(len(it.samples))
        closed = bilabial_frames(recognize(it.samples, lw), n)
        tally.add_closures(metrics.closure_scores(np.where(closed, 0.0, 1.0), it.phones), it.speaker)  # gap 0 m: closed
    return tally


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="tts,real", help="comma-separated, of: " + ",".join(eval_sets.SETS))
    ap.add_argument("--full", action="store_true", help="the whole TTS set (every voice x every sentence)")
    ap.add_argument("--lw", type=float, default=LANGUAGE_WEIGHT,
                    help="language weight of the phone n-gram (pocketsphinx's default 6.5 finds fewer bilabials)")
    args = ap.parse_args(argv)
    print(f"pocketsphinx allphone, lw {args.lw:g}")
    print(f"{'set':8s} {'clips':>5s} {'P':>6s} {'R':>6s} {'F1':>6s} {'events':>7s}  CPU s per audio s")
    for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        items = eval_sets.load(name)
        if not args.full:
            items = eval_sets.quick_subset(items)
        t0 = time.process_time()
        t = score_set(items, args.lw)
        cpu = (time.process_time() - t0) / max(sum(i.duration_s for i in items), 1e-9)
        p, r, f1 = t.prf(t.tp, t.fp, t.fn)
        print(f"{name:8s} {len(items):5d} {p:6.3f} {r:6.3f} {f1:6.3f} {t.hits / max(t.events, 1):7.3f}  {cpu:.3f}", flush=True)


if __name__ == "__main__":
    main()
