"""Face Mesh2Rig against additive Gaussian input noise σ: the paper's Table 3 (sec. 3.2, 4.2.2).

    OMP_NUM_THREADS=1 .venv/bin/python bench/mesh2rig_sigma.py --corpus data/train/corpus --work data/sigma

Trains one face Mesh2Rig per σ (core.training.train_face_mesh2rig, the bundle's recipe) on the
corpus's training gold frames, checkpointing into --work (a rerun with the same corpus, bundle,
steps and seed loads the finished nets instead of training; a killed run resumes). Then, for
each σ, prints
  GT mesh      mesh-space MSE on held-out ground truth: the corpus's validation gold frames
               (mesh -> Mesh2Rig -> rig values clamped to [0, 1] -> rig.face_offsets -> mesh,
               against the input mesh), in mm² per coordinate of the moving vertices
  GT rig       MSE of those rig values against the true ones (rig units, 0..1)
  GT Δgap      mean |lip gap of the reconstructed mesh - lip gap of the input| (mm) over the
               /p b m/ frames (lip_upper_center / lip_lower_center vertex groups)
  cVAE mesh    the same mesh MSE on cVAE generations: the bundle's face cVAE decoding the
               audio of those validation utterances with the bundle's "neutral" z (at most
               --gen-minutes of audio, paper: a 2.5 min animation)
  cVAE Δgap    the lip-gap error at /p b m/ frames on the generations
and two reference rows: the bundle's own face Mesh2Rig, and the rest pose (all-zero rig: the
mesh MSE is then the mean squared offset, the scale of the numbers). With --seeds K > 1 every
cell is the mean ± SD over K nets (the paper: 10 per σ, from 10-fold cross-validation; here one
fixed speaker split).

Units. The Mesh2Rigs are trained on offsets normalized by the *bundle's* face_scale (metres per
normalized unit), not by the corpus's own: the generations come out of the bundle's cVAE in
those units, σ then means what it means for the shipped model, and the bundle's Mesh2Rig reads
the same inputs. (A corpus built by the same code has nearly the same scale; both are printed.)
The bundle's feature stats normalize the audio for the generations. The paper's Table 3 says
"micrometre" for a squared error over all 7071 vertices; here MSE is over the moving vertices
only (the others never move), so compare the shape of the columns (which σ is lowest, how much
the generations cost over the ground truth), not the absolute numbers.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from voice2face.core.head import (
    channels,
    rig,
)
from voice2face.core.runtime.models import FaceMesh2Rig
from voice2face.core.training import metrics
from voice2face.core.training.train import Mesh2RigTrainConfig, train_face_mesh2rig

ROOT = Path(__file__).resolve().parents[1]
SIGMAS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)  # paper Table 3
M2_TO_MM2 = 1e6


@dataclass
class EvalSet:
    """Meshes to push through a Mesh2Rig, in its normalized input units."""

    offsets: np.ndarray                  # (N, D) normalized offsets of the active vertices
    scale: float                         # metres per normalized unit
    rig: np.ndarray | None = None        # (N, P) true rig values, where known
    pbm: np.ndarray | None = None        # (N,) bool: frame inside a /p b m/ segment


@dataclass
class Scores:
    mesh_mse_mm2: float
    rig_mse: float | None
    gap_err_mm: float | None  # mean |Δ lip gap| at /p b m/ frames


@dataclass
class Row:
    label: str
    sigma: float | None
    scores: dict[str, list[Scores]] = field(default_factory=dict)  # set name -> one per seed


@torch.no_grad()
def predict_rig(m2r: FaceMesh2Rig | None, offsets: np.ndarray, chunk: int = 4096) -> np.ndarray:
    """Clamped rig values, as inference does; None means the rest pose (all zeros)."""
    if m2r is None:
        return np.zeros((len(offsets), len(channels.FACE_CHANNELS)), np.float32)
    m2r.eval()
    return np.concatenate([m2r(torch.from_numpy(np.ascontiguousarray(offsets[i:i + chunk], np.float32)))
                           .clamp(0, 1).numpy() for i in range(0, len(offsets), chunk)])


def evaluate(m2r: FaceMesh2Rig | None, data: EvalSet) -> Scores:
    """Mesh -> Mesh2Rig -> clamped rig -> rig.face_offsets -> mesh, against the input mesh."""
    pred = predict_rig(m2r, data.offsets)
    target_m = data.offsets.astype(np.float64) * data.scale
    recon_m = rig.face_offsets(pred, np.float64)
    mesh = float(np.mean((recon_m - target_m) ** 2)) * M2_TO_MM2
    rig_mse = float(np.mean((pred - data.rig) ** 2)) if data.rig is not None else None
    gap = None
    if data.pbm is not None and data.pbm.any():
        sel = data.pbm
        gap = 1000 * float(np.mean(np.abs(metrics.mesh_lip_gap(recon_m[sel]) - metrics.mesh_lip_gap(target_m[sel]))))
    return Scores(mesh, rig_mse, gap)


def data_tag(x: np.ndarray, y: np.ndarray) -> str:
    """Short hash of the training arrays: checkpoints of other data are never reused."""
    h = hashlib.sha1()
    h.update(f"{x.shape}|{y.shape}|".encode())
    h.update(np.ascontiguousarray(x[::97], np.float32).tobytes())
    h.update(np.ascontiguousarray(y, np.float32).tobytes())
    return h.hexdigest()[:10]


def train_sigma(x: np.ndarray, y: np.ndarray, sigma: float, steps: int, seed: int, work: Path,
                batch: int = Mesh2RigTrainConfig.batch, log=print) -> FaceMesh2Rig:
    """One face Mesh2Rig with input noise σ (resumes / reloads WORK/m2r_<data>_s<σ>_n<steps>_b<batch>_r<seed>.pt)."""
    work.mkdir(parents=True, exist_ok=True)
    cfg = Mesh2RigTrainConfig(steps=steps, batch=batch, sigma=sigma, seed=seed)
    torch.manual_seed(seed)  # the initial weights (before a checkpoint, if any, replaces them)
    m2r = FaceMesh2Rig(x.shape[1], y.shape[1])
    path = work / f"m2r_{data_tag(x, y)}_s{sigma:g}_n{steps}_b{batch}_r{seed}.pt"
    train_face_mesh2rig(m2r, x, y, cfg, path, log)
    return m2r.eval()


def sigma_table(x: np.ndarray, y: np.ndarray, sets: dict[str, EvalSet], sigmas, steps: int, work: Path,
                seeds: int = 1, batch: int = Mesh2RigTrainConfig.batch, log=print) -> list[Row]:
    """A Row per σ (in the order given), each scored on every eval set once per seed."""
    rows = []
    for s in sigmas:
        row = Row(f"σ={s:g}", float(s))
        for seed in range(seeds):
            m2r = train_sigma(x, y, float(s), steps, seed, work, batch, log)
            for name, data in sets.items():
                row.scores.setdefault(name, []).append(evaluate(m2r, data))
        rows.append(row)
    return rows


def reference_row(label: str, m2r: FaceMesh2Rig | None, sets: dict[str, EvalSet]) -> Row:
    return Row(label, None, {name: [evaluate(m2r, data)] for name, data in sets.items()})


# -- corpus and bundle --------------------------------------------------------------------------

def _pbm_mask(npz: Path, n_frames: int) -> np.ndarray:
    d = np.load(npz, allow_pickle=False)
    phones = [(float(s), float(e), str(p)) for s, e, p in zip(d["phones_start"], d["phones_end"], d["phones"])]
    return metrics.frame_labels(phones, n_frames)[1]


def build_sets(corpus_dir: Path, data, model, gen_minutes: float, gt_frames: int, seed: int = 0,
               log=print) -> tuple[np.ndarray, np.ndarray, dict[str, EvalSet]]:
    """Training arrays and the two eval sets, all in the bundle's normalized units."""
    from voice2face.core.runtime import audio
    from voice2face.core.runtime.inference import decode_offsets, speech_inputs
    from voice2face.core.training.cli import gold_arrays

    to_bundle = data.face_scale / model.face_scale  # corpus-normalized -> bundle-normalized
    x, y = gold_arrays(data.train, "face")
    x = (x * to_bundle).astype(np.float32)
    val = [u for u in data.val if u.quality == 0 and u.tongue_rig is not None]
    if not val:
        raise SystemExit(f"{corpus_dir}: no held-out gold utterances")
    rng = np.random.default_rng(seed)
    masks = {u.uid: _pbm_mask(corpus_dir / "utt" / f"{u.uid}.npz", u.n_frames) for u in val}
    gt_x = np.concatenate([u.offsets("face") for u in val]) * to_bundle
    gt_y = np.concatenate([u.face_rig for u in val])
    gt_pbm = np.concatenate([masks[u.uid] for u in val])
    if gt_frames and len(gt_x) > gt_frames:
        keep = np.sort(rng.choice(len(gt_x), gt_frames, replace=False))
        gt_x, gt_y, gt_pbm = gt_x[keep], gt_y[keep], gt_pbm[keep]
    sets = {"gt": EvalSet(gt_x.astype(np.float32), model.face_scale, gt_y, gt_pbm)}
    z = torch.as_tensor(np.asarray(model.presets.get("neutral", np.zeros(model.face.cfg.z_dim)), np.float32))
    budget, gen, pbm = gen_minutes * 60 * channels.FPS, [], []
    t0 = time.perf_counter()
    with torch.no_grad():
        for i in rng.permutation(len(val)):
            if sum(map(len, gen)) >= budget:
                break
            u = val[i]
            feats, windows = speech_inputs(audio.load_audio(corpus_dir / "utt" / f"{u.uid}.wav"), model.stats, model.face.cfg)
            off = decode_offsets(model.face, feats, windows, z).numpy()
            if len(off) != u.n_frames:
                raise RuntimeError(f"{u.uid}: the cVAE gave {len(off)} frames, the utterance has {u.n_frames}")
            gen.append(off)
            pbm.append(masks[u.uid])
    sets["cvae"] = EvalSet(np.concatenate(gen).astype(np.float32), model.face_scale, None, np.concatenate(pbm))
    log(f"generated {len(sets['cvae'].offsets) / channels.FPS / 60:.2f} min from {len(gen)} held-out utterances "
        f"in {time.perf_counter() - t0:.1f} s")
    return x, y, sets


# -- table --------------------------------------------------------------------------------------

def _cell(vals: list[float | None], fmt: str, width: int) -> str:
    vals = [v for v in vals if v is not None]
    if not vals:
        return f"{'-':>{width}s}"
    if len(vals) == 1:
        return f"{format(vals[0], fmt):>{width}s}"
    return f"{format(float(np.mean(vals)), fmt) + '±' + format(float(np.std(vals, ddof=1)), fmt):>{width}s}"


def print_table(rows: list[Row], seeds: int) -> None:
    w = 17 if seeds > 1 else 10
    cols = [("gt", "mesh_mse_mm2", "GT mesh", ".5f"), ("gt", "rig_mse", "GT rig", ".5f"),
            ("gt", "gap_err_mm", "GT Δgap", ".3f"), ("cvae", "mesh_mse_mm2", "cVAE mesh", ".5f"),
            ("cvae", "gap_err_mm", "cVAE Δgap", ".3f")]
    print(f"{'':16s}" + "".join(f" {c[2]:>{w}s}" for c in cols))
    print(f"{'':16s}" + "".join(f" {u:>{w}s}" for u in ("mm²", "rig²", "mm @pbm", "mm²", "mm @pbm")))
    best = {}
    for name, key, _, _ in cols:
        vals = [(float(np.mean([getattr(s, key) for s in r.scores[name]])), r.label) for r in rows
                if r.sigma is not None and getattr(r.scores[name][0], key) is not None]
        if vals:
            best[(name, key)] = min(vals)[1]
    for r in rows:
        line = f"{r.label:16s}"
        for name, key, _, fmt in cols:
            line += " " + _cell([getattr(s, key) for s in r.scores[name]], fmt, w)
        print(line)
    print("lowest: " + ", ".join(f"{label} {best[(n, k)]}" for n, k, label, _ in cols if (n, k) in best))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--corpus", type=Path, required=True, help="corpus folder (core.corpus --out)")
    ap.add_argument("--bundle", type=Path, default=ROOT / "weights_io" / "bundled",
                    help="bundle whose face cVAE makes the generations (default weights_io/bundled)")
    ap.add_argument("--work", type=Path, default=ROOT / "data" / "sigma", help="Mesh2Rig checkpoints")
    ap.add_argument("--steps", type=int, default=Mesh2RigTrainConfig.steps, help="training steps per net")
    ap.add_argument("--batch", type=int, default=Mesh2RigTrainConfig.batch)
    ap.add_argument("--sigmas", default=",".join(f"{s:g}" for s in SIGMAS))
    ap.add_argument("--seeds", type=int, default=1, help="nets per σ (mean ± SD); the paper: 10")
    ap.add_argument("--gen-minutes", type=float, default=2.5, help="held-out audio the cVAE decodes (paper: 2.5)")
    ap.add_argument("--gt-frames", type=int, default=20000, help="subsample held-out gold frames (0: all)")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--quiet", action="store_true", help="no training progress lines")
    args = ap.parse_args(argv)
    wall = time.perf_counter()
    if args.threads:
        torch.set_num_threads(args.threads)
    log = (lambda _msg: None) if args.quiet else (lambda msg: print(time.strftime("%H:%M:%S"), msg, flush=True))
    from voice2face.core.training.dataset import load_corpus
    from voice2face.weights_io.bundle import load_bundle
    sigmas = [float(s) for s in args.sigmas.split(",") if s.strip()]
    model = load_bundle(args.bundle)
    t0 = time.perf_counter()
    data = load_corpus(args.corpus, model.face.cfg)
    load_s = time.perf_counter() - t0
    x, y, sets = build_sets(args.corpus, data, model, args.gen_minutes, args.gt_frames, log=print)
    t0 = time.perf_counter()
    rows = sigma_table(x, y, sets, sigmas, args.steps, args.work, args.seeds, args.batch, log)
    train_s = time.perf_counter() - t0
    rows.append(reference_row("bundle M2R", model.face_m2r, sets))
    rows.append(reference_row("rest pose", None, sets))
    summary = json.loads((args.bundle / "manifest.json").read_text()).get("training", {}).get("m2r", {})
    gt = sets["gt"]
    print(f"\ncorpus {args.corpus}: {len(x)} training gold frames, {len(gt.offsets)} held-out gold frames "
          f"({int(gt.pbm.sum())} /p b m/), {len(sets['cvae'].offsets)} generated frames "
          f"({int(sets['cvae'].pbm.sum())} /p b m/)")
    print(f"bundle {args.bundle}: face_scale {model.face_scale * 1000:.4f} mm (corpus's own "
          f"{data.face_scale * 1000:.4f} mm; inputs use the bundle's), its Mesh2Rig: σ={summary.get('sigma', '?')}, "
          f"{summary.get('steps', '?')} steps on its own corpus")
    print(f"{len(sigmas)} σ x {args.seeds} seed(s), {args.steps} steps of batch {args.batch}, "
          f"checkpoints in {args.work}\n")
    print_table(rows, args.seeds)
    print(f"\nwall time {time.perf_counter() - wall:.1f} s (corpus load {load_s:.1f} s, Mesh2Rigs + scoring "
          f"{train_s:.1f} s), torch threads {torch.get_num_threads()}")


if __name__ == "__main__":
    main()
