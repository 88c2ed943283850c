"""Training of the face and tongue cVAEs, the face Mesh2Rig and the tongue Mesh2Rig.

Each step takes chunks of consecutive frames, so every 8 ms bin of a chunk goes through the
frequency stack once, not once per window that contains it. Every stage checkpoints on a timer
and resumes from its last checkpoint, so a killed run continues where it stopped.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np
import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel

from ..runtime.models import CVAE, GOLD, FaceMesh2Rig
from ..runtime.progress import Progress
from .dataset import Utterance

Log = Callable[[str], None]
NORMAL_STRIDE = 4  # frames of a batch apart whose vertex normals the normal loss compares


@dataclass
class CVAETrainConfig:
    steps: int = 6000
    chunks: int = 8             # chunks per step
    chunk_frames: int = 16      # frames per chunk whose poses the encoder sees
    lr: float = 1e-3
    kl_weight: float = 0.01     # per nat, against the per-dimension MSE: keeps z to style, not phones
    normal_weight: float = 1.0  # vertex-normal cosine loss (Eq. 6)
    lip_weight: float = 0.0     # lip-gap loss (`LipGapLoss`); the face cVAE trains with LIP_WEIGHT
    labiodental_weight: float = 1.0  # what an /f v/ frame counts in the lip-gap loss, against 1 for the others
    gold_share: float | None = None  # share of gold frames per batch (None: as the corpus has them)
    checkpoint_s: float = 120.0
    observation_var: float = 0.5  # fixed variance of the Gaussian likelihood (Eq. 4), normalized units
    seed: int = 0


@dataclass
class Batch:
    feats: torch.Tensor    # (U, n_bins, 39) bins spanning each chunk's windows
    windows: torch.Tensor  # (U, L + 4, 64) bin indices into feats for frames t0-2 .. t0+L+1
    targets: torch.Tensor  # (U, L + 2, D) normalized offsets of frames t0 .. t0+L+1
    quality: torch.Tensor  # (U,)
    lip_weights: torch.Tensor  # (U, L + 2) each target frame's weight in the lip-gap loss


def sample_batch(utts: list[Utterance], target: str, rng: np.random.Generator, chunks: int, frames: int,
                 gold_share: float | None = None, labiodental_weight: float = 1.0) -> Batch:
    """Random chunks of consecutive frames, utterances drawn in proportion to their length; with
    gold_share, that share of the frames drawn from gold utterances (the rest from silver) however
    the corpus divides its minutes. Frames inside /f v/ weigh labiodental_weight in the lip-gap loss."""
    usable = [u for u in utts if u.n_frames >= frames + 2]
    weights = np.array([u.n_frames for u in usable], np.float64)
    if gold_share is not None:
        gold = np.array([u.quality == GOLD for u in usable])
        if gold.all() or not gold.any():
            raise ValueError("gold_share needs both gold and silver utterances")
        weights = np.where(gold, gold_share / weights[gold].sum(), (1 - gold_share) / weights[~gold].sum()) * weights
    picks = rng.choice(len(usable), size=chunks, p=weights / weights.sum())
    feats, wins, tgts, qual, lipw = [], [], [], [], []
    for i in picks:
        u = usable[i]
        t0 = int(rng.integers(0, u.n_frames - frames - 1))
        w = u.windows[t0:t0 + frames + 4]
        lo = int(w.min())
        feats.append(u.feats[lo:int(w.max()) + 1])
        wins.append(w - lo)
        tgts.append(u.offsets(target, t0, frames + 2))
        qual.append(u.quality)
        lab = u.labiodental[t0:t0 + frames + 2] if u.labiodental is not None else np.zeros(frames + 2, bool)
        lipw.append(np.where(lab, labiodental_weight, 1.0).astype(np.float32))
    n_bins = max(len(f) for f in feats)
    feats = [np.pad(f, ((0, n_bins - len(f)), (0, 0))) for f in feats]
    return Batch(torch.from_numpy(np.stack(feats)), torch.from_numpy(np.stack(wins)).long(),
                 torch.from_numpy(np.stack(tgts)), torch.tensor(qual), torch.from_numpy(np.stack(lipw)))


def fan_triangles(indices: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """(F, 3) triangles from flat polygon corner indices and corner counts (fan from corner 0)."""
    starts = np.concatenate([[0], np.cumsum(counts)[:-1]])
    return np.array([(indices[s], indices[s + k], indices[s + k + 1])
                     for s, c in zip(starts, counts) for k in range(1, c - 1)], np.int64)


class NormalLoss:
    """1 - mean cosine between predicted and true vertex normals (Eq. 6) over the moving vertices."""

    def __init__(self, basis: np.ndarray, triangles: np.ndarray, active: np.ndarray, scale: float):
        used = np.unique(triangles[np.isin(triangles, active).any(1)].ravel()) if len(active) else active
        self.tris = torch.from_numpy(np.searchsorted(used, triangles[np.isin(triangles, used).all(1)])).long()
        self.basis = torch.from_numpy(basis[used]).float()
        self.slot = torch.from_numpy(np.searchsorted(used, active)).long()
        self.measured = torch.from_numpy(np.isin(used, active))
        self.scale = scale

    def normals(self, offsets: torch.Tensor) -> torch.Tensor:
        pos = self.basis.expand(len(offsets), -1, -1).clone()
        pos[:, self.slot] = pos[:, self.slot] + offsets.reshape(len(offsets), -1, 3) * self.scale
        a, b, c = (pos[:, self.tris[:, i]] for i in range(3))
        face_n = torch.cross(b - a, c - a, dim=2)
        vert_n = torch.zeros_like(pos)
        for i in range(3):
            vert_n.index_add_(1, self.tris[:, i], face_n)
        return torch.nn.functional.normalize(vert_n[:, self.measured], dim=2)

    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return 1 - (self.normals(pred) * self.normals(target)).sum(2).mean()


class LipGapLoss:
    """Mean distance between the predicted and the true vector from the lower to the upper lip centre
    (normalized units).

    The per-dimension mesh MSE spreads over 1,400 vertices, of which the few that decide whether
    the lips meet weigh next to nothing: a 1.5 mm slit at /p b m/ costs the MSE almost nothing
    but is what a viewer sees first. This term prices the gap itself (supervised, like the MSE).
    A distance, not its square: where the audio leaves it unsure whether the lips meet, the squared
    error is least at a half-closed slit (the mean of shut and open), the distance nearer the more
    likely of the two. At 3,424 steps the distance (weight 0.5) gave held-out TTS closure F1 0.495
    where the square gave 0.438 (weight 1.0) and 0.333 (weight 0.1).
    Frames can weigh more than others: /f v/ sound most like /b/ but keep the lips apart.
    """

    EPS = 1e-8  # under the square root: a finite gradient where the gaps agree exactly

    def __init__(self, upper: np.ndarray, lower: np.ndarray):
        self.upper = torch.from_numpy(np.asarray(upper)).long()  # indices of active vertices
        self.lower = torch.from_numpy(np.asarray(lower)).long()

    def gap(self, offsets: torch.Tensor) -> torch.Tensor:
        v = offsets.reshape(*offsets.shape[:-1], -1, 3)
        return v[..., self.upper, :].mean(-2) - v[..., self.lower, :].mean(-2)

    def __call__(self, pred: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None) -> torch.Tensor:
        """The mean distance over frames, each frame's scaled by its weight (1 without weights)."""
        dist = (((self.gap(pred) - self.gap(target)) ** 2).sum(-1) + self.EPS).sqrt()
        return (dist if weights is None else dist * weights).mean()


def cvae_losses(model: CVAE, batch: Batch, cfg: CVAETrainConfig, normal_loss: NormalLoss | None,
                lip_loss: LipGapLoss | None = None) -> dict[str, torch.Tensor]:
    """Eq. 4-7, with one z per chunk: the per-frame posteriors (each from frame t's pose and audio
    context) averaged over the chunk, as a style preset's z is held over a whole line.

    With a z per frame (the paper's temporal latent stability, z_t decoding frames t..t+2) the
    latent learned to carry the frame's pose: decoding with the posterior had 7x less MSE than with
    z = 0, and the /p b m/ seals were in z, not in the audio path, so at inference (z a constant)
    the lips stayed 5 mm apart. A chunk-wide z still holds some of the chunk's timing (on training
    lines, each chunk decoded with its own posterior scored closure F1 0.81, with the line's 0.75),
    but taking z from another chunk of the same line instead did worse on held-out TTS (F1 0.47:
    precision 0.85, recall 0.33), as did a 5x KL weight (0.64): what z holds of a chunk helps.

    Since z is the chunk's, each frame is predicted once, as inference does (`CVAE.decode_windows`).
    """
    u, rows = batch.windows.shape[:2]
    n = rows - 4
    codes = model.freq(batch.feats)
    w = codes[torch.arange(u)[:, None, None], batch.windows]               # (U, L+4, bins, C)
    enc = model.enc_time(w.flatten(0, 1)).reshape(u, rows, -1)
    enc_ctx = enc.unfold(1, 3, 1)[:, :n].permute(0, 1, 3, 2).flatten(0, 1)  # (U*L, 3, T)
    pose = batch.targets[:, :n].flatten(0, 1)
    mu, logvar = (x.reshape(u, n, -1).mean(1) for x in model.encode_codes(enc_ctx, pose))  # (U, Z)
    z = mu + torch.randn_like(mu) * (0.5 * logvar).exp()
    pred = model.dec_out(model.decode_windows(w, model.condition(z, batch.quality))).flatten(0, 1)  # (U*(L+2), D)
    tgt = batch.targets.flatten(0, 1)
    mse = ((pred - tgt) ** 2).mean()
    out = {
        "mse": mse,
        "nll": mse / (2 * cfg.observation_var),
        "kl": 0.5 * (mu ** 2 + logvar.exp() - 1 - logvar).sum(1).mean(),
    }
    # Every NORMAL_STRIDE-th frame: the 3,000-triangle normals of all frames cost more than the
    # network's forward and backward together, and neighbouring frames give nearly the same term.
    out["normal"] = (normal_loss(pred[::NORMAL_STRIDE], tgt[::NORMAL_STRIDE]) if normal_loss is not None
                     else torch.zeros(()))
    out["lip"] = lip_loss(pred, tgt, batch.lip_weights.flatten()) if lip_loss is not None else torch.zeros(())
    out["loss"] = (out["nll"] + cfg.kl_weight * out["kl"] + cfg.normal_weight * out["normal"]
                   + cfg.lip_weight * out["lip"])
    return out


def distributed() -> tuple[int, int]:
    """(rank, world size) of this process: (0, 1) unless torchrun started it and the process group is up.

    With several ranks each one trains on its own data stream with the config's per-rank batch, so
    the global batch is world size times bigger (DDP averages the gradients; the learning rate is
    kept as it is).
    """
    if dist.is_available() and dist.is_initialized():
        return dist.get_rank(), dist.get_world_size()
    return 0, 1


def _rank0(log: Log) -> Log:
    """`log` on rank 0 and silence on the others, which would print the same progress again."""
    return log if distributed()[0] == 0 else lambda msg: None


def _parallel(module: torch.nn.Module) -> torch.nn.Module:
    """`module` in DistributedDataParallel when there are several ranks (it broadcasts rank 0's weights
    now and averages the gradients in every backward), else `module` itself."""
    return DistributedDataParallel(module) if distributed()[1] > 1 else module


class _CVAEObjective(torch.nn.Module):
    """`cvae_losses` as a forward: DDP only averages gradients of work done inside its module's forward,
    and cvae_losses calls the cVAE's parts, never CVAE.forward."""

    def __init__(self, model: CVAE):
        super().__init__()
        self.model = model

    def forward(self, *args: Any) -> dict[str, torch.Tensor]:
        return cvae_losses(self.model, *args)


class Checkpoint:
    """Model + optimizer + step + RNG state of one stage in a file of our own (weights-only load).

    With several ranks every rank restores from the same file and calls maybe_save at every step:
    rank 0's clock decides for all of them, the file holds each rank's RNG state, only rank 0 writes
    it, and the others wait until it is on disk.
    """

    def __init__(self, path: Path, every_s: float = 120.0):
        self.path, self.every_s, self.last = Path(path), every_s, time.monotonic()

    def restore(self, module: torch.nn.Module, opt: torch.optim.Optimizer) -> tuple[int, dict | None]:
        if not self.path.is_file():
            return 0, None
        state = torch.load(self.path, weights_only=True)
        module.load_state_dict(state["model"])
        opt.load_state_dict(state["opt"])
        rank, world = distributed()
        per_rank = state["rng"] if isinstance(state["rng"], list) else [state["rng"]]
        # resumed with another number of ranks: each rank keeps the stream it was just seeded with
        return int(state["step"]), per_rank[rank] if len(per_rank) == world else None

    def maybe_save(self, module, opt, step: int, rng_state: dict, force: bool = False) -> None:
        rank, world = distributed()
        due = force or time.monotonic() - self.last >= self.every_s
        if world > 1:
            flag = torch.tensor(int(due))
            dist.broadcast(flag, 0)
            due = bool(flag)
        if not due:
            return
        rng: dict | list[dict] = rng_state  # a single process keeps the file format of before
        if world > 1:
            rng = [{} for _ in range(world)]
            dist.all_gather_object(rng, rng_state)
        if rank == 0:
            tmp = self.path.with_suffix(".tmp")
            torch.save({"model": module.state_dict(), "opt": opt.state_dict(), "step": step, "rng": rng}, tmp)
            tmp.replace(self.path)
        if world > 1:
            dist.barrier()
        self.last = time.monotonic()


def _rng_state(rng: np.random.Generator) -> dict:
    return {"numpy": rng.bit_generator.state, "torch": torch.get_rng_state()}


def _set_rng_state(rng: np.random.Generator, state: dict | None) -> None:
    if state:
        rng.bit_generator.state = state["numpy"]
        torch.set_rng_state(state["torch"])


def _start_or_resume(module: torch.nn.Module, lr: float, seed: int, ckpt_path: Path, every_s: float
                     ) -> tuple[np.random.Generator, torch.optim.Optimizer, Checkpoint, int]:
    """Seeded RNGs and Adam, restored from the stage's checkpoint when there is one.

    Each rank draws its own stream, seeded seed * world + rank: the seed itself in a single process.
    """
    rank, world = distributed()
    rng = np.random.default_rng(seed * world + rank)
    torch.manual_seed(seed * world + rank)
    opt = torch.optim.Adam(module.parameters(), lr=lr)
    ckpt = Checkpoint(ckpt_path, every_s)
    start, rng_state = ckpt.restore(module, opt)
    _set_rng_state(rng, rng_state)
    return rng, opt, ckpt, start


def _cosine_lr(opt: torch.optim.Optimizer, lr: float, step: int, steps: int) -> None:
    """Cosine decay from lr to 0, a pure function of the step so that resuming matches."""
    for group in opt.param_groups:
        group["lr"] = lr * 0.5 * (1 + math.cos(math.pi * step / steps))


def train_cvae(model: CVAE, utts: list[Utterance], target: str, cfg: CVAETrainConfig, ckpt_path: Path,
               normal_loss: NormalLoss | None = None, log: Log = print, name: str = "cvae",
               lip_loss: LipGapLoss | None = None) -> list[float]:
    """Train (or resume) a cVAE on `target` ("face" or "tongue") offsets; returns the loss history.

    Under torchrun each rank draws cfg.chunks chunks per step (global batch: world size x chunks),
    rank 0 logs and checkpoints, and the history is this rank's own loss.
    """
    utts = [u for u in utts if u.has(target)]
    rng, opt, ckpt, start = _start_or_resume(model, cfg.lr, cfg.seed, ckpt_path, cfg.checkpoint_s)
    objective = _parallel(_CVAEObjective(model))
    progress = Progress(name, cfg.steps, start, _rank0(log))
    history: list[float] = []
    model.train()
    for step in range(start, cfg.steps):
        _cosine_lr(opt, cfg.lr, step, cfg.steps)
        batch = sample_batch(utts, target, rng, cfg.chunks, cfg.chunk_frames, cfg.gold_share, cfg.labiodental_weight)
        losses = objective(batch, cfg, normal_loss, lip_loss)
        opt.zero_grad()
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        history.append(float(losses["loss"].detach()))
        progress.update(step + 1, {k: float(v.detach()) for k, v in losses.items()})
        ckpt.maybe_save(model, opt, step + 1, _rng_state(rng), force=step + 1 == cfg.steps)
    model.eval()
    return history


@dataclass
class Mesh2RigTrainConfig:
    steps: int = 4000
    batch: int = 256
    lr: float = 1e-3
    sigma: float = 0.3  # additive Gaussian input noise (paper 3.2, Table 3)
    checkpoint_s: float = 120.0
    seed: int = 0


def train_face_mesh2rig(m2r: FaceMesh2Rig, offsets: np.ndarray, rig_values: np.ndarray,
                        cfg: Mesh2RigTrainConfig, ckpt_path: Path, log: Log = print) -> list[float]:
    """MSE from noisy normalized offsets (N, D) to rig values (N, P); under torchrun each rank draws
    cfg.batch rows per step (global batch: world size x batch), as train_cvae does."""
    x, y = torch.from_numpy(offsets), torch.from_numpy(rig_values)
    rng, opt, ckpt, start = _start_or_resume(m2r, cfg.lr, cfg.seed, ckpt_path, cfg.checkpoint_s)
    net = _parallel(m2r)
    progress = Progress(f"face Mesh2Rig σ={cfg.sigma}", cfg.steps, start, _rank0(log))
    history = []
    m2r.train()
    for step in range(start, cfg.steps):
        _cosine_lr(opt, cfg.lr, step, cfg.steps)  # a decayed end: without it the last weights are noisy
        idx = torch.from_numpy(rng.integers(0, len(x), cfg.batch))
        xb = x[idx] + cfg.sigma * torch.randn(len(idx), x.shape[1])
        loss = ((net(xb) - y[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        history.append(float(loss.detach()))
        progress.update(step + 1, {"mse": float(loss.detach())})
        ckpt.maybe_save(m2r, opt, step + 1, _rng_state(rng), force=step + 1 == cfg.steps)
    m2r.eval()
    return history
