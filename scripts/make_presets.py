"""Remake the bundled style presets of a model bundle (core/style_presets.py says how).

    OMP_NUM_THREADS=1 .venv/bin/python scripts/make_presets.py [--bundle weights_io/bundled]
        [--corpus data/train/corpus] [--styles articulate,relaxed,smiling] [--dry-run]

`./dev train` already does this as its last stage; run it after changing a style or the
reference settings. Prints each preset's reconstruction MSE before (z = 0) and after, then the
check on unseen audio; exits 1 when a preset moves its signature channel the wrong way.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
from dataclasses import asdict
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]


sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ itself, also under `blender --python`
from checkout import import_checkout  # noqa: E402

import_checkout()
from voice2face.core.corpus.coarticulation import STYLE_PRESETS  # noqa: E402
from voice2face.core.runtime.audio import load_audio  # noqa: E402
from voice2face.core.training import presets as style_presets  # noqa: E402
from voice2face.weights_io.bundle import load_bundle, model_fingerprint, save_bundle  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bundle", type=Path, default=ROOT / "weights_io" / "bundled")
    ap.add_argument("--corpus", type=Path, default=ROOT / "data" / "train" / "corpus")
    ap.add_argument("--styles", default=",".join(STYLE_PRESETS))
    ap.add_argument("--clips", type=int, default=style_presets.PresetSettings.clips)
    ap.add_argument("--steps", type=int, default=style_presets.PresetSettings.steps)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--dry-run", action="store_true", help="optimize and check, but do not write the bundle")
    args = ap.parse_args(argv)
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
    model = load_bundle(args.bundle)
    index = json.loads((args.corpus / "index.json").read_text())
    print(f"model {args.bundle} (fingerprint {model_fingerprint(model)}), corpus {args.corpus}")
    kinds = [k for k in args.styles.split(",") if k]
    cfg = style_presets.PresetSettings(clips=args.clips, steps=args.steps, seed=args.seed)
    info = style_presets.make_presets(model, args.corpus, index, kinds, cfg)
    result = style_presets.check(model, args.corpus, index, kinds, [load_audio(ROOT / "samples" / "sample_line.wav")])
    if not args.dry_run:
        training = json.loads((args.bundle / "manifest.json").read_text()).get("training", {})
        training["style_presets"] = {**training.get("style_presets", {}), **info, "settings": asdict(cfg)}
        save_bundle(model, args.bundle, training)
        print(f"wrote presets {', '.join(sorted(model.presets))} into {args.bundle}")
    return 0 if all(r["moved_right_way"] for k, r in result.items() if "correction" in k) else 1


if __name__ == "__main__":
    sys.exit(main())
