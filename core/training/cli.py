"""One command from nothing to a model bundle: corpus (TTS gold + real silver), both cVAEs, both
Mesh2Rigs, the neutral preset and the bundled style presets.

    ./dev train --work data/train --out weights_io/bundled

Every stage resumes: the corpus skips finished utterances, each network continues from its last
checkpoint in --work. Killing the command and running it again continues the run.

Several CPU processes on one machine train the cVAEs and the face Mesh2Rig data-parallel (gloo);
every rank keeps the per-step batch, so the global batch is N times bigger:

    .venv/bin/torchrun --standalone --nproc_per_node N -m voice2face.core.training.cli --work data/train

Rank 0 builds the corpus, logs, checkpoints and, once the data-parallel stages are done, fits the
tongue Mesh2Rig, makes the presets and writes the bundle; the other ranks stop there (on a 24 GB
machine two ranks each holding the corpus ran out of memory in the tongue fit).
"""
from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import asdict
from datetime import timedelta
from pathlib import Path

import numpy as np
import torch
import torch.distributed as dist

from ..corpus import build as corpus_builder
from ..corpus.coarticulation import STYLE_PRESETS
from ..head import template_head
from ..head.channels import FPS
from ..runtime import speech_encoder
from ..runtime.inference import Voice2FaceModel
from ..runtime.models import CVAE, CVAEConfig, FaceMesh2Rig, encoder_config
from ..runtime.style import Clip, optimize_latent, slice_clip
from ..runtime.tongue_mesh2rig import TongueMesh2Rig
from . import metrics
from . import presets as style_presets
from .dataset import Corpus, Utterance, cache_encoded, load_corpus
from .train import (
    CVAETrainConfig,
    LipGapLoss,
    Mesh2RigTrainConfig,
    NormalLoss,
    distributed,
    fan_triangles,
    train_cvae,
    train_face_mesh2rig,
)

PRESET_CLIP_FRAMES = 20  # paper 3.1.2: short validation clips of ca. 20 frames
DEFAULT_REAL = {"queen": 200.0, "fillets": 45.0}  # minutes of real speech (silver) per source (queen: all
#                                                   its training characters hold, 174 min)
FACE_STEPS = 10000  # the bundled model's: 58 min at 2.7-3.0 steps/s of FACE_CHUNKS on one core. 20,000 steps
#                    of 8 chunks did no better
FACE_CHUNKS = 12  # chunks of 16 frames per face cVAE step (8 for the tongue): 10,000 steps of 8 drew
#                  1.3M frames from a corpus of 0.8M: more speech per step, not more steps
LIP_WEIGHT = 3.0  # the face cVAE's lip-gap distance against its mesh NLL. Whole runs, held-out TTS / real
#                   English / queen closure F1: 1.5 gave 0.702 / 0.560 / 0.271, 3 0.699 / 0.595 / 0.328,
#                   5 0.709 / 0.548 / 0.348 (one seed each; weight 3 with seed 1 gave 0.646 / 0.596 / 0.317)
LABIODENTAL_WEIGHT = 2.0  # what an /f v/ frame counts in the lip-gap loss: the bundle of a9832c0 closed the lips
#                          on 11.5% of the langs set's /f v/ frames, /v/ heard as /b/ (on training voices too);
#                          at 3, real English closure F1 fell to 0.791 (docs/experiments.md, 2026-12-25)
GOLD_SHARE = 0.6  # of the face cVAE's batch frames: silver (its closures lagged and undershot) is 60% of
#                   the corpus, and as it was, the gold closures came out as a slit


def log(msg: str) -> None:
    if distributed()[0] == 0:
        print(time.strftime("%H:%M:%S"), msg, flush=True)


def face_lip_loss() -> LipGapLoss:
    """The lip-gap term over the template's lip centre vertices."""
    return LipGapLoss(*metrics.lip_slots())


def face_normal_loss(scale: float) -> NormalLoss:
    head = template_head.template_head()
    return NormalLoss(head.face_basis, fan_triangles(head.face_indices, head.face_counts),
                      template_head.active_vertices(), scale)


def neutral_clips(utts: list[Utterance]) -> list[Clip]:
    """A short clip centred on every lip closure of the held-out neutral lines (paper 3.1.2).

    Every closure, not a draw: z barely changes the clips' MSE (0.048 to 0.047), so which clips are drawn
    decides where it ends, and with it how often the lips close. Over 5 draws of 24 clips the bundled
    networks scored held-out TTS quick-set F1 0.78-0.85 (langs 0.77-0.84); on every closure (435 clips of
    103 lines) 0.858 (0.837), the same every run (docs/experiments.md, 2026-12-25)."""
    clips = []
    for u in utts:
        for time_s in u.bilabial_times:
            centre = int(time_s * FPS)
            t0 = max(0, min(u.n_frames - PRESET_CLIP_FRAMES, centre - PRESET_CLIP_FRAMES // 2))
            n = min(PRESET_CLIP_FRAMES, u.n_frames - t0)
            clips.append(slice_clip(torch.from_numpy(u.feats), torch.from_numpy(u.windows), t0,
                                    torch.from_numpy(u.offsets("face", t0, n))))
    return clips


def batch_gold_share(requested: float, utts: list[Utterance]) -> float | None:
    """The face cVAE's gold share of batch frames: None (as the corpus has them) when asked for a
    negative share or when the corpus has one tier only, where there is nothing to balance."""
    tiers = {u.quality for u in utts}
    if requested < 0 or len(tiers) < 2:
        if requested >= 0:
            log(f"gold share {requested:g} not applied: the training lines are all of one tier")
        return None
    return requested


def gold_arrays(utts: list[Utterance], what: str) -> tuple[np.ndarray, np.ndarray]:
    """Stacked (offsets, rig values) of every gold frame, for the Mesh2Rigs."""
    gold = [u for u in utts if u.quality == 0 and u.tongue_rig is not None]
    return (np.concatenate([u.offsets(what) for u in gold]),
            np.concatenate([u.face_rig if what == "face" else u.tongue_rig for u in gold]))


def cvae_config(front_end: str, out_dim: int, z_dim: int = 16) -> CVAEConfig:
    """Layer sizes of a cVAE hearing `front_end` ("mfcc_ssc", or a speech encoder's name)."""
    if front_end == "mfcc_ssc":
        return CVAEConfig(out_dim=out_dim, z_dim=z_dim)
    return encoder_config(out_dim, front_end, speech_encoder.ENCODERS[front_end].dim, z_dim=z_dim)


def train_networks(data: Corpus, work: Path, front_end: str, face_cfg: CVAETrainConfig,
                   tongue_cfg: CVAETrainConfig, m2r_cfg: Mesh2RigTrainConfig) -> tuple[CVAE, CVAE, FaceMesh2Rig, dict]:
    """The data-parallel stages (every rank): both cVAEs and the face Mesh2Rig, with their last losses."""
    work.mkdir(parents=True, exist_ok=True)
    d_face = data.train[0].offsets("face", 0, 1).shape[1]
    d_tongue = next(u for u in data.train if u.has("tongue")).tongue.shape[1]
    face, tongue = CVAE(cvae_config(front_end, d_face)), CVAE(cvae_config(front_end, d_tongue, z_dim=4))
    summary: dict = {}
    hist = train_cvae(face, data.train, "face", face_cfg, work / "face_cvae.pt", face_normal_loss(data.face_scale),
                      log, "face cVAE", face_lip_loss())
    summary["face_cvae_loss_last100"] = float(np.mean(hist[-100:])) if hist else None
    hist = train_cvae(tongue, data.train, "tongue", tongue_cfg, work / "tongue_cvae.pt", None, log, "tongue cVAE")
    summary["tongue_cvae_loss_last100"] = float(np.mean(hist[-100:])) if hist else None
    x, y = gold_arrays(data.train, "face")
    m2r = FaceMesh2Rig(x.shape[1], y.shape[1])
    hist = train_face_mesh2rig(m2r, x, y, m2r_cfg, work / "face_m2r.pt", log)
    summary["face_m2r_mse_last100"] = float(np.mean(hist[-100:])) if hist else None
    return face, tongue, m2r, summary


def assemble(data: Corpus, face: CVAE, tongue: CVAE, m2r: FaceMesh2Rig, summary: dict) -> Voice2FaceModel:
    """The model from the trained networks (rank 0 only): the tongue Mesh2Rig fit and the neutral preset."""
    tx, ty = gold_arrays(data.train, "tongue")
    tx *= data.tongue_scale
    tongue_m2r = TongueMesh2Rig.fit(tx, ty)
    model = Voice2FaceModel(face, tongue, m2r, tongue_m2r, data.stats, data.face_scale, data.tongue_scale,
                            template_head.fingerprint()).eval()
    pool = data.neutral_val or data.val
    result = optimize_latent(face, neutral_clips(pool))
    model.presets["neutral"] = result.z
    summary["neutral_preset"] = {"clips_from": "neutral validation lines outside the dev sets" if data.neutral_val
                                 else "validation",
                                 "mse_z0": result.mse_zero, "mse_optimized": result.mse_after}
    log(f"neutral preset: reconstruction MSE {result.mse_zero:.4f} (z=0) -> {result.mse_after:.4f}")
    return model


def revision() -> str:
    """The checkout's git commit, "+changes" when its tracked files differ from it: the bundle says what made it."""
    import subprocess
    root = Path(__file__).resolve().parents[2]
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        return "unknown (not a git checkout)"
    return head.stdout.strip() + ("+changes" if dirty.stdout.strip() else "")


def encoder_record(front_end: str) -> dict:
    """The speech encoder a bundle was trained on: name, the packages holding its weights and their versions."""
    if front_end == "mfcc_ssc":
        return {"name": front_end}
    from importlib.metadata import PackageNotFoundError, version
    spec = speech_encoder.ENCODERS[front_end]
    packages = {}
    for pkg in dict.fromkeys(p for p, _ in spec.parts):
        dist = pkg.replace("_", "-")
        try:
            packages[dist] = version(dist)
        except PackageNotFoundError:
            packages[dist] = "unknown"
    layers = {"layers": spec.layers} if spec.layers is not None else {}
    return {"name": front_end, **layers, "packages": packages, "license": spec.license}


def main(argv: list[str] | None = None) -> None:
    from ...weights_io.bundle import save_bundle
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", type=Path, default=Path("data/train"), help="corpus and checkpoints go here")
    ap.add_argument("--minutes", type=float, default=125.0, help="minutes of TTS speech in the corpus")
    ap.add_argument("--real", type=corpus_builder.parse_real, default=DEFAULT_REAL,
                    help="real speech (silver) as SOURCE:MINUTES,... (queen: English, fillets: Dutch)")
    ap.add_argument("--out", type=Path, default=None, help="bundle folder to write (default WORK/bundle)")
    ap.add_argument("--face-steps", type=int, default=FACE_STEPS)
    ap.add_argument("--tongue-steps", type=int, default=2000)
    ap.add_argument("--m2r-steps", type=int, default=Mesh2RigTrainConfig.steps)
    ap.add_argument("--sigma", type=float, default=Mesh2RigTrainConfig.sigma, help="Mesh2Rig input noise")
    ap.add_argument("--lip-weight", type=float, default=LIP_WEIGHT, help="weight of the face cVAE's lip-gap loss")
    ap.add_argument("--labiodental-weight", type=float, default=LABIODENTAL_WEIGHT,
                    help="what an /f v/ frame counts in the face cVAE's lip-gap loss (1: as any frame)")
    ap.add_argument("--kl-weight", type=float, default=CVAETrainConfig.kl_weight,
                    help="weight per nat of the face cVAE's KL term")
    ap.add_argument("--gold-share", type=float, default=GOLD_SHARE,
                    help="share of gold frames in the face cVAE's batches (negative: as the corpus has them)")
    ap.add_argument("--preset-steps", type=int, default=style_presets.PresetSettings.steps,
                    help="latent optimization steps of each bundled style preset")
    ap.add_argument("--front-end", default=speech_encoder.DEFAULT_ENCODER,
                    choices=("mfcc_ssc", *speech_encoder.ENCODERS),
                    help="what the cVAEs hear: a speech encoder's frames, or the paper's MFCC + SSC")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    made_by = revision()  # at the start: the code that trains, whatever is edited while it runs
    if int(os.environ.get("WORLD_SIZE", "1")) > 1:  # started by torchrun
        # the other ranks wait in a barrier while rank 0 builds the corpus: longer than gloo's 30 min
        dist.init_process_group("gloo", timeout=timedelta(hours=12))
    rank, world = distributed()
    corpus_dir = args.work / "corpus"
    log(f"corpus: {args.minutes:g} min of TTS and real speech {args.real} into {corpus_dir}")
    if rank == 0:
        corpus_builder.build(corpus_dir, args.minutes, seed=args.seed, real=args.real)
        if args.front_end != "mfcc_ssc":
            cache_encoded(corpus_dir, args.front_end, log=log)
    if world > 1:
        dist.barrier()
    index = json.loads((corpus_dir / "index.json").read_text())
    data = load_corpus(corpus_dir, cvae_config(args.front_end, 1))
    log(f"loaded {len(data.train)} training and {len(data.val)} held-out utterances")
    face_cfg = CVAETrainConfig(steps=args.face_steps, chunks=FACE_CHUNKS, seed=args.seed, lip_weight=args.lip_weight,
                               labiodental_weight=args.labiodental_weight, kl_weight=args.kl_weight,
                               gold_share=batch_gold_share(args.gold_share, data.train))
    tongue_cfg = CVAETrainConfig(steps=args.tongue_steps, seed=args.seed)
    m2r_cfg = Mesh2RigTrainConfig(steps=args.m2r_steps, sigma=args.sigma, seed=args.seed)
    face, tongue, m2r, summary = train_networks(data, args.work / "checkpoints", args.front_end, face_cfg,
                                                tongue_cfg, m2r_cfg)
    if rank == 0:
        model = assemble(data, face, tongue, m2r, summary)
        summary.update(revision=made_by, front_end=args.front_end, encoder=encoder_record(args.front_end),
                       corpus_minutes=index["total_minutes"], corpus_summary=index["summary"],
                       face=asdict(face_cfg), tongue=asdict(tongue_cfg), m2r=asdict(m2r_cfg),
                       n_train_utterances=len(data.train), n_val_utterances=len(data.val))
        preset_cfg = style_presets.PresetSettings(steps=args.preset_steps, seed=args.seed)
        summary["style_presets"] = style_presets.make_presets(model, corpus_dir, index, list(STYLE_PRESETS),
                                                              preset_cfg, log)
        summary["style_check"] = style_presets.check(model, corpus_dir, index, list(STYLE_PRESETS), log=log)
        out = save_bundle(model, args.out or args.work / "bundle", summary)
        log(f"bundle written to {out}")
        print(json.dumps(summary, indent=1))
    if world > 1:
        dist.destroy_process_group()


if __name__ == "__main__":
    main()
