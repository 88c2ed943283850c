"""Latent optimization (paper 3.1.2): find the style z that makes the frozen decoder reproduce clips."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from .inference import decode_offsets
from .models import CVAE


@dataclass
class Clip:
    """One reference clip: the speech inputs of its frames and the target normalized offsets."""

    feats: torch.Tensor    # (n_bins, 39) normalized bin features of the clip's audio
    windows: torch.Tensor  # (n_frames + context - 1, window_bins) bin indices
    target: torch.Tensor   # (n_frames, out_dim) normalized mesh offsets


@dataclass
class LatentResult:
    z: np.ndarray
    mse_zero: float   # reconstruction MSE with z = 0 (the paper's NLO ablation)
    mse_after: float  # with the optimized z


def clip_mse(cvae: CVAE, clips: list[Clip], z: torch.Tensor) -> torch.Tensor:
    """Frame-weighted MSE of the decoder's output over all clips."""
    total = sum(((decode_offsets(cvae, c.feats, c.windows, z) - c.target) ** 2).mean(1).sum() for c in clips)
    return total / sum(len(c.target) for c in clips)


def optimize_latent(cvae: CVAE, clips: list[Clip], steps: int = 150, lr: float = 0.05,
                    progress: Callable[[int, float], bool] | None = None) -> LatentResult:
    """Gradient descent on z with the decoder frozen.

    `progress(step, mse)` is called every step; returning False stops early (UI cancel).
    """
    if not clips:
        raise ValueError("latent optimization needs at least one reference clip")
    for p in cvae.parameters():
        p.requires_grad_(False)
    z = torch.zeros(cvae.cfg.z_dim, requires_grad=True)
    with torch.no_grad():
        mse_zero = float(clip_mse(cvae, clips, z))
    opt = torch.optim.Adam([z], lr=lr)
    try:
        for step in range(steps):
            opt.zero_grad()
            loss = clip_mse(cvae, clips, z)
            loss.backward()
            opt.step()
            if progress is not None and progress(step, float(loss)) is False:
                break
    finally:
        for p in cvae.parameters():
            p.requires_grad_(True)
    with torch.no_grad():
        mse_after = float(clip_mse(cvae, clips, z))
    return LatentResult(z.detach().numpy().astype(np.float32), mse_zero, mse_after)
