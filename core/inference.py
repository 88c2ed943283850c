"""Speech -> rig curves with a trained model: the one inference path the add-on, batch and eval use."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from . import features
from .models import CVAE, GOLD, FaceMesh2Rig
from .tongue_mesh2rig import TongueMesh2Rig

FRAME_CHUNK = 2048  # frames decoded at once: bounds memory on hour-long audio, same result


@dataclass
class Voice2FaceModel:
    """Everything a bundle holds, ready to run."""

    face: CVAE
    tongue: CVAE
    face_m2r: FaceMesh2Rig
    tongue_m2r: TongueMesh2Rig
    stats: features.FeatureStats
    face_scale: float    # metres per unit of the face cVAE's normalized offsets
    tongue_scale: float
    fingerprint: str     # template head the model was trained on
    presets: dict[str, np.ndarray] = field(default_factory=dict)

    def eval(self) -> "Voice2FaceModel":
        for m in (self.face, self.tongue, self.face_m2r):
            m.eval()
        return self


@dataclass
class RigCurves:
    """Rig values at the model's 30 fps: frame t is audio time t / 30 s."""

    face: np.ndarray    # (n_frames, len(FACE_CHANNELS))
    tongue: np.ndarray  # (n_frames, len(TONGUE_CHANNELS))


def speech_inputs(samples: np.ndarray, stats: features.FeatureStats) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalized, padded per-bin features and the bin indices of every frame's window.

    Returns feats (n_bins, 39) and windows (n_frames + CONTEXT - 1, WINDOW_BINS); row r of
    windows is the window of frame r - (CONTEXT - 1).
    """
    feats, offset = features.padded_bin_features(samples)
    feats = stats.apply(features.normalize_utterance(feats))
    n_frames = features.frame_count(len(samples))
    windows = features.window_indices(n_frames, offset)
    return torch.from_numpy(np.ascontiguousarray(feats, np.float32)), torch.from_numpy(windows).long()


def decoder_hidden(cvae: CVAE, feats: torch.Tensor, windows: torch.Tensor, z: torch.Tensor,
                   quality: int = GOLD) -> torch.Tensor:
    """The decoder's last hidden layer for every frame, with one z for the whole clip.

    The frequency stack runs once per bin; the decoder's time stack once per window; the LSTM
    over each frame's 3 consecutive window codes. Works with and without autograd (latent
    optimization differentiates through it).
    """
    k = cvae.cfg.context
    bin_codes = cvae.freq(feats)
    cond = cvae.condition(z.reshape(1, -1), torch.tensor([quality]))
    n_frames = windows.shape[0] - (k - 1)
    out = []
    for lo in range(0, n_frames, FRAME_CHUNK):
        hi = min(n_frames, lo + FRAME_CHUNK)
        w = bin_codes[windows[lo:hi + k - 1]]                      # (m + k - 1, bins, C)
        codes = cvae.dec_time(w, cond.expand(w.shape[0], -1))      # (m + k - 1, T)
        ctx = codes.unfold(0, k, 1).transpose(1, 2)                # (m, k, T)
        out.append(cvae.dec_hidden_features(ctx))
    return torch.cat(out)


def decode_offsets(cvae: CVAE, feats: torch.Tensor, windows: torch.Tensor, z: torch.Tensor,
                   quality: int = GOLD) -> torch.Tensor:
    """Normalized mesh offsets (n_frames, out_dim) for a clip."""
    return cvae.dec_out(decoder_hidden(cvae, feats, windows, z, quality))


@torch.no_grad()
def generate(model: Voice2FaceModel, samples: np.ndarray, z: np.ndarray | None = None) -> RigCurves:
    """16 kHz mono speech -> face and tongue rig curves at 30 fps.

    z is the face style latent (a preset's vector); None means the bundled "neutral" preset.
    The tongue decoder always uses z = 0 (paper 3.1.2).
    """
    if z is None:
        z = model.presets.get("neutral", np.zeros(model.face.cfg.z_dim, np.float32))
    feats, windows = speech_inputs(samples, model.stats)
    face_z = torch.as_tensor(np.asarray(z, np.float32))
    face = model.face_m2r(decode_offsets(model.face, feats, windows, face_z)).clamp(0, 1)
    tongue_off = decode_offsets(model.tongue, feats, windows, torch.zeros(model.tongue.cfg.z_dim))
    tongue = model.tongue_m2r(tongue_off.numpy() * model.tongue_scale)
    return RigCurves(face.numpy().astype(np.float32), np.clip(tongue, 0, 1))
