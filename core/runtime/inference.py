"""Speech -> rig curves with a trained model: the one inference path the add-on, batch and eval use."""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Callable

import numpy as np
import torch

from . import features, speech_encoder
from .lip_seals import DEFAULT_LIP_SEALS, seal_lips, seal_weights, sealed
from .models import CVAE, GOLD, CVAEConfig, FaceMesh2Rig
from .tongue_mesh2rig import TongueMesh2Rig

if TYPE_CHECKING:
    from .style import RigCorrection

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
    preset_corrections: dict[str, RigCorrection] = field(default_factory=dict)  # per preset, latent.py

    def eval(self) -> "Voice2FaceModel":
        for m in (self.face, self.tongue, self.face_m2r):
            m.eval()
        return self


@dataclass
class RigCurves:
    """Rig values at the model's 30 fps: frame t is audio time t / 30 s."""

    face: np.ndarray    # (n_frames, len(FACE_CHANNELS)), lips sealed by `seal`
    tongue: np.ndarray  # (n_frames, len(TONGUE_CHANNELS))
    seal: np.ndarray    # (n_frames,) lip_seals.seal_weights: re-applied after a style's rig correction


OnWindow = Callable[[int, int], None]  # (done, total) after each speech-encoder window


def raw_speech_inputs(samples: np.ndarray, cfg: CVAEConfig, encoded: np.ndarray | None = None,
                      on_window: OnWindow | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Per-bin features of a clip, not yet standardized, and the bin indices of every frame's window,
    for the cVAE's front end: MFCC + SSC bins (utterance-normalized) or speech-encoder frames
    (`encoded`, when training has them cached; else `speech_encoder.encode`, reporting to `on_window`).
    Row r of the windows is frame r - (CONTEXT - 1)'s."""
    n_frames = features.frame_count(len(samples))
    if cfg.front_end == "mfcc_ssc":
        feats, offset = features.padded_bin_features(samples)
        return features.normalize_utterance(feats, inplace=True), features.window_indices(n_frames, offset)
    if encoded is None:
        encoded = speech_encoder.encode(samples, cfg.front_end, on_window)
    return encoded, features.window_indices(n_frames, speech_encoder.lead_frames(), speech_encoder.HOP,
                                            cfg.window_bins)


def speech_inputs(samples: np.ndarray, stats: features.FeatureStats, cfg: CVAEConfig,
                  on_window: OnWindow | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Standardized per-bin features (n_bins, n_features) and the bin indices of every frame's window
    (n_frames + CONTEXT - 1, window_bins), as tensors: what the cVAEs read."""
    feats, windows = raw_speech_inputs(samples, cfg, on_window=on_window)
    feats = stats.apply(feats, inplace=True)  # feats is ours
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
        out.append(cvae.decode_windows(bin_codes[windows[lo:hi + k - 1]][None], cond)[0])
    return torch.cat(out)


def decode_offsets(cvae: CVAE, feats: torch.Tensor, windows: torch.Tensor, z: torch.Tensor,
                   quality: int = GOLD) -> torch.Tensor:
    """Normalized mesh offsets (n_frames, out_dim) for a clip."""
    return cvae.dec_out(decoder_hidden(cvae, feats, windows, z, quality))


@torch.no_grad()
def generate(model: Voice2FaceModel, samples: np.ndarray, z: np.ndarray | None = None,
             lip_seals: str = DEFAULT_LIP_SEALS, transcript: str | None = None) -> RigCurves:
    """16 kHz mono speech -> face and tongue rig curves at 30 fps.

    z is the face style latent (a preset's vector); None means the bundled "neutral" preset.
    The tongue decoder always uses z = 0 (paper 3.1.2). `lip_seals` chooses whose /p b m/
    seal the lips (`lip_seals.LIP_SEALS`); a `transcript` (the line's English text) seals them on its
    aligned /p b m/ instead (`lip_seals.seal_weights`). Runs the folded fast path (`rig_curves`);
    `generate_unfolded` is the same computation through the meshes.
    """
    return rig_curves(model, samples, z, lip_seals=lip_seals, transcript=transcript)


@torch.no_grad()
def generate_unfolded(model: Voice2FaceModel, samples: np.ndarray, z: np.ndarray | None = None,
                      lip_seals: str = DEFAULT_LIP_SEALS, transcript: str | None = None) -> RigCurves:
    """The reference path: decoders -> full face/tongue meshes -> Mesh2Rigs (what `rig_curves` folds)."""
    feats, windows = speech_inputs(samples, model.stats, model.face.cfg)
    face_z = torch.as_tensor(_face_z(model, z))
    face = model.face_m2r(decode_offsets(model.face, feats, windows, face_z)).clamp(0, 1)
    tongue_off = decode_offsets(model.tongue, feats, windows, torch.zeros(model.tongue.cfg.z_dim))
    tongue = model.tongue_m2r(tongue_off.numpy() * model.tongue_scale)
    face, seal = sealed(face.numpy(), samples, lip_seals, transcript)
    return RigCurves(face, np.clip(tongue, 0, 1), seal)


def _face_z(model: Voice2FaceModel, z: np.ndarray | None) -> np.ndarray:
    if z is None:
        z = model.presets.get("neutral", np.zeros(model.face.cfg.z_dim, np.float32))
    return np.asarray(z, np.float32)


@dataclass
class FoldedHeads:
    """The decoders' output layers folded into the Mesh2Rigs' first (linear) steps.

    Face: Mesh2Rig's first layer W1 (x) + b1 applied to the decoder's output Wd h + bd is
    (W1 Wd) h + (W1 bd + b1): a 256x256 matrix instead of two 4281-wide layers. Tongue: its
    Mesh2Rig starts with a PCA projection ((s (Wd h + bd)) - mean) C^T, which folds the same
    way into a 256 x k matrix. Products are formed in float64.
    """

    key: tuple
    face_w: torch.Tensor   # (m2r hidden, fc_hidden)
    face_b: torch.Tensor
    tongue_w: np.ndarray   # (fc_hidden, k) float64
    tongue_b: np.ndarray   # (k,)


_FOLD_ATTR = "_voice2face_folded"


def _param_key(*tensors: torch.Tensor) -> tuple:
    return tuple((t.data_ptr(), t._version) for t in tensors)


def folded_heads(model: Voice2FaceModel) -> FoldedHeads:
    """Folded output layers of `model`, cached on it until any of the weights involved change."""
    dec, first, tdec, tm2r = model.face.dec_out, model.face_m2r.first, model.tongue.dec_out, model.tongue_m2r
    key = _param_key(dec.weight, dec.bias, first.weight, first.bias, tdec.weight, tdec.bias) + (
        id(tm2r), id(tm2r.mean), id(tm2r.components), float(model.tongue_scale))
    cached = getattr(model.face_m2r, _FOLD_ATTR, None)
    if cached is not None and cached.key == key:
        return cached
    with torch.no_grad():
        w1, b1 = first.weight.double(), first.bias.double()
        face_w = (w1 @ dec.weight.double()).float().contiguous()
        face_b = (w1 @ dec.bias.double() + b1).float()
    comp = np.asarray(tm2r.components, np.float64)                      # (k, D)
    s = float(np.float32(model.tongue_scale))
    tw = tdec.weight.detach().double().numpy()                          # (D, fc_hidden)
    tb = tdec.bias.detach().double().numpy()
    tongue_w = (tw.T * s) @ comp.T                                      # (fc_hidden, k)
    tongue_b = (tb * s - np.asarray(tm2r.mean, np.float64)) @ comp.T
    folded = FoldedHeads(key, face_w, face_b, tongue_w, tongue_b)
    object.__setattr__(model.face_m2r, _FOLD_ATTR, folded)
    return folded


def _bin_range(windows: torch.Tensor) -> tuple[int, int]:
    return int(windows[0, 0]), int(windows[-1, -1]) + 1


class _Clock:
    """Accumulates CPU seconds per stage into a dict (or does nothing without one)."""

    def __init__(self, timings: dict | None):
        self.timings = timings
        self.t = time.process_time() if timings is not None else 0.0

    def lap(self, stage: str) -> None:
        if self.timings is not None:
            now = time.process_time()
            self.timings[stage] = self.timings.get(stage, 0.0) + now - self.t
            self.t = now


@torch.no_grad()
def rig_curves(model: Voice2FaceModel, samples: np.ndarray, z: np.ndarray | None = None,
               timings: dict | None = None, frame_chunk: int | None = None, lip_seals: str = DEFAULT_LIP_SEALS,
               transcript: str | None = None, on_window: OnWindow | None = None) -> RigCurves:
    """The fast inference path: speech -> rig curves without ever forming a mesh.

    Batched over the whole clip, `frame_chunk` (FRAME_CHUNK) frames at a time: per chunk the
    frequency stacks run once per 8 ms bin the chunk's windows reach, the time stacks once per
    window, the LSTMs over 3 window codes per frame, and the folded output layers (see
    `FoldedHeads`). Memory is bounded by the chunk, not the clip, and chunking does not change
    the result. The lips are sealed where the `lip_seals` choice hears /p b m/, or where a `transcript` aligns
    them (`lip_seals.seal_weights`); those weights come first, so a transcript that cannot be used is
    refused before the network runs.
    `timings` (a dict), if given, accumulates CPU seconds for "features", "network", "mesh2rig"
    and "phones" (the recognizer and the seal); `on_window` hears each speech-encoder window as it is done
    (a long line's progress; an exception it raises stops the line there).
    """
    clock = _Clock(timings)
    chunk = frame_chunk or FRAME_CHUNK
    feats, windows = speech_inputs(samples, model.stats, model.face.cfg, on_window)
    fold = folded_heads(model)
    face_cond = model.face.condition(torch.as_tensor(_face_z(model, z)).reshape(1, -1), torch.tensor([GOLD]))
    tongue_cond = model.tongue.condition(torch.zeros(1, model.tongue.cfg.z_dim), torch.tensor([GOLD]))
    face_layers = model.face.dec_time.folded(face_cond, model.face.cfg.window_bins)
    tongue_layers = model.tongue.dec_time.folded(tongue_cond, model.tongue.cfg.window_bins)
    k = model.face.cfg.context
    n_frames = windows.shape[0] - (k - 1)
    face = np.empty((n_frames, model.face_m2r.n_channels), np.float32)
    tongue = np.empty((n_frames, model.tongue_m2r.coef.shape[1]), np.float32)
    clock.lap("features")
    seal = seal_weights(samples, n_frames, lip_seals, transcript)
    clock.lap("phones")
    for lo in range(0, n_frames, chunk):
        hi = min(n_frames, lo + chunk)
        win = windows[lo:hi + k - 1]
        b0, b1 = _bin_range(win)
        local = win - b0
        part = feats[b0:b1]
        h_face = model.face.decode_hidden_folded(part, local, face_layers)
        h_tongue = model.tongue.decode_hidden_folded(part, local, tongue_layers)
        clock.lap("network")
        h_first = torch.addmm(fold.face_b, h_face, fold.face_w.T)  # Mesh2Rig's first layer, folded
        face[lo:hi] = model.face_m2r.from_first_layer(h_first).clamp(0, 1).numpy()
        proj = h_tongue.double().numpy() @ fold.tongue_w + fold.tongue_b
        tongue[lo:hi] = np.clip(model.tongue_m2r.from_projection(proj), 0, 1)
        clock.lap("mesh2rig")
    face = seal_lips(face, seal)
    clock.lap("phones")
    return RigCurves(face, tongue, seal)
