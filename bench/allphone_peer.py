"""A peer baseline: how well pocketsphinx's own phone recognizer finds /p b m/ frames on the held-out sets.

    python bench/allphone_peer.py [--sets tts,real,queen] [--full] [--lw 2.0]

Pocketsphinx's allphone search (its bundled en-us acoustic model, trained on far more speech than our
corpus, with its phone n-gram) decodes each clip; the frames whose time falls inside a recognized P,
B or M count as "closed", and the same frame-level P / R / F1 over speech frames and event share as
bench/eval_lipsync.py's closure columns are printed. A rule-based lip-sync tool built on such phones
(Rhubarb Lip Sync works this way) can do no better on closures than this row. On the real English
set the labels come from pocketsphinx's forced alignment with the same acoustic model, which may
flatter this row there; the TTS set's timings are the synthesizer's own.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import eval_sets  # noqa: E402  (also makes `voice2face` importable)
from eval_lipsync import Tally  # noqa: E402

from voice2face.core import audio, features, metrics  # noqa: E402
from voice2face.core.pocketsphinx_align import decode_utterance, pcm16  # noqa: E402

PS_FRAMES_PER_S = 100  # pocketsphinx's default frame rate
BILABIAL_PHONES = frozenset({"P", "B", "M"})

Recognized = list[tuple[str, int, int]]  # (phone, first frame, last frame), pocketsphinx frames


def allphone_decoder(lw: float):
    """A pocketsphinx decoder for phone recognition with its bundled en-us phone n-gram.

    It keeps the acoustic model's front-end settings but for its noise removal, whose noise estimate
    carries over from one utterance to the next: with it, a clip's phones depended on the clip decoded
    before (7 of 9 corpus lines came out different when decoded after other lines than before).
    """
    from pocketsphinx import Decoder, get_model_path

    models = get_model_path()
    with open(os.path.join(models, "en-us", "en-us", "feat.params"), encoding="ascii") as f:
        params = [line for line in f if not line.startswith("-remove_noise")]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "feat.params")
        with open(path, "w", encoding="ascii") as f:
            f.writelines(params + ["-remove_noise no\n"])
        return Decoder(allphone=os.path.join(models, "en-us", "en-us-phone.lm.bin"), featparams=path, lw=lw,
                       beam=1e-20, pbeam=1e-20, loglevel="FATAL", samprate=audio.SAMPLE_RATE)


def recognize(decoder, samples: np.ndarray) -> Recognized:
    """The phones pocketsphinx recognizes in 16 kHz speech, with their pocketsphinx frame spans."""
    decode_utterance(decoder, pcm16(samples))
    return [(s.word, s.start_frame, s.end_frame) for s in decoder.seg()]


def bilabial_frames(recognized: Recognized, n_frames: int) -> np.ndarray:
    """Animation frames (at features.FPS) whose time lies inside a recognized P, B or M."""
    t = np.arange(n_frames) / features.FPS * PS_FRAMES_PER_S
    out = np.zeros(n_frames, bool)
    for phone, first, last in recognized:
        if phone in BILABIAL_PHONES:
            out |= (t >= first) & (t < last + 1)
    return out


def score_set(decoder, items: list[eval_sets.EvalItem]) -> Tally:
    tally = Tally()
    for it in items:
        n = features.frame_count(len(it.samples))
        closed = bilabial_frames(recognize(decoder, it.samples), n)
        tally.add_closures(metrics.closure_scores(np.where(closed, 0.0, 1.0), it.phones), it.speaker)  # gap 0 m: closed
    return tally


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sets", default="tts,real", help="comma-separated, of: " + ",".join(eval_sets.SETS))
    ap.add_argument("--full", action="store_true", help="the whole TTS set (every voice x every sentence)")
    ap.add_argument("--lw", type=float, default=2.0, help="language weight of the phone n-gram (pocketsphinx's "
                                                          "default 6.5 finds fewer bilabials)")
    args = ap.parse_args(argv)
    decoder = allphone_decoder(args.lw)
    print(f"pocketsphinx allphone, lw {args.lw:g}")
    print(f"{'set':8s} {'clips':>5s} {'P':>6s} {'R':>6s} {'F1':>6s} {'events':>7s}  CPU s per audio s")
    for name in [s.strip() for s in args.sets.split(",") if s.strip()]:
        items = eval_sets.load(name)
        if not args.full:
            items = eval_sets.quick_subset(items)
        t0 = time.process_time()
        t = score_set(decoder, items)
        cpu = (time.process_time() - t0) / max(sum(i.duration_s for i in items), 1e-9)
        p, r, f1 = t.prf(t.tp, t.fp, t.fn)
        print(f"{name:8s} {len(items):5d} {p:6.3f} {r:6.3f} {f1:6.3f} {t.hits / max(t.events, 1):7.3f}  {cpu:.3f}", flush=True)


if __name__ == "__main__":
    main()
