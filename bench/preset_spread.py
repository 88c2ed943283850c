"""How much a draw of the neutral preset's clips would move held-out closure F1, on one trained bundle.

    python bench/preset_spread.py [--bundle DIR] [--corpus data/train/corpus] [--draws 5] [--clips 24]

Training makes the bundled "neutral" z by latent optimization on a clip at every lip closure of the
corpus's neutral held-out lines outside the dev sets (`train_cli.neutral_clips`). This script re-runs
that optimization on the whole set and on draws 0..N-1 of `--clips` of its clips (what training did
before 2026-12-25), with the networks fixed, and prints each z's norm, reconstruction MSE and held-out
TTS quick-set closure P / R / F1 (`eval_lipsync.evaluate_set`), then the mean and spread of the draws' F1.
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
from voice2face.bench import eval_lipsync, eval_sets
from voice2face.core.corpus import build as corpus_build
from voice2face.core.head import rig
from voice2face.core.runtime.inference import Voice2FaceModel
from voice2face.core.runtime.style import StyleChoice, optimize_latent
from voice2face.core.training.cli import neutral_clips
from voice2face.core.training.dataset import Utterance, load_utterance


def neutral_lines(corpus: Path, model: Voice2FaceModel) -> list[Utterance]:
    """The lines training fits the neutral preset on (`corpus_build.preset_lines`), normalized as training
    normalized them."""
    index = json.loads((corpus / "index.json").read_text())
    fit_on = corpus_build.preset_lines(index)
    lines = [load_utterance(corpus / "utt" / f"{e['id']}.npz", model.face.cfg) for e in index["utterances"] if e["id"] in fit_on]
    for u in lines:
        u.feats = model.stats.apply(u.feats).astype(np.float32)
        u.face = rig.face_offsets(u.face_rig) / model.face_scale
    return lines


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", help="model bundle folder (default: as bench/eval_lipsync.py)")
    ap.add_argument("--corpus", type=Path, default=eval_lipsync.ROOT / "data" / "train" / "corpus",
                    help="the corpus the bundle trained on (default: the training command's)")
    ap.add_argument("--draws", type=int, default=5)
    ap.add_argument("--clips", type=int, default=24, help="clips per draw (training drew 24 before 2026-12-25)")
    args = ap.parse_args(argv)
    from voice2face.weights_io.bundle import load_bundle
    model = load_bundle(eval_lipsync.find_bundle(args.bundle))
    lines = neutral_lines(args.corpus, model)
    items = eval_sets.quick_subset(eval_sets.load("tts"))
    every = neutral_clips(lines)
    print(f"{len(lines)} neutral held-out lines outside the dev sets, {len(every)} closures; held-out TTS quick set, "
          f"{len(items)} clips")

    def run(label: str, clips: list) -> float:
        res = optimize_latent(model.face, clips)
        t = eval_lipsync.evaluate_set(model, StyleChoice(res.z, 1.0, label), items)[0]["model"]
        p, r, f1 = eval_lipsync.Tally.prf(t.tp, t.fp, t.fn)
        print(f"{label}: |z| {np.linalg.norm(res.z):5.2f}  MSE {res.mse_zero:.4f} -> {res.mse_after:.4f}  "
              f"P {p:.3f} R {r:.3f} F1 {f1:.3f}", flush=True)
        return f1

    run(f"every closure ({len(every)} clips)", every)
    f1s = []
    for d in range(args.draws):
        pick = np.random.default_rng(d).permutation(len(every))[:args.clips]
        f1s.append(run(f"draw {d} of {args.clips}", [every[i] for i in pick]))
    print(f"draws of {args.clips}: F1 mean {np.mean(f1s):.3f}, min {min(f1s):.3f}, max {max(f1s):.3f} over {args.draws} draws")


if __name__ == "__main__":
    main()
