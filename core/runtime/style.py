"""Latent optimization (paper 3.1.2): find the style z that makes the frozen decoder reproduce clips.

Also the bpy-free pieces of style references: rig curves -> targets (`clip_from_rig`), the rig-space
correction fitted after z (`RigCorrection`: a per-channel gain/offset for what z cannot express),
and the style arithmetic Generate uses (`style_latent`, `blend_corrections`, `apply_intensity`).

Speed: with the decoder frozen, everything that does not depend on z is computed once per clip
(`_Prepared`): the frequency stack's per-bin codes, the z-free part of the decoder time stack's
first layer, and the output layer folded into the loss (||W h + b - t||^2 = h'Gh + 2h'u + c, with
G = W'W and u = W'(b - t)), so a step never builds the 4281-wide mesh. `clip_mse` (through the
ordinary `decode_offsets`) stays the reference the reported errors use.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from .inference import RigCurves, decode_offsets, generate, speech_inputs
from .lip_seals import seal_lips
from .models import CVAE, GOLD

MAX_INTENSITY = 2.0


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
    steps: int = 0    # steps run (fewer than asked when cancelled)
    cancelled: bool = False


def clip_mse(cvae: CVAE, clips: list[Clip], z: torch.Tensor) -> torch.Tensor:
    """Frame-weighted MSE of the decoder's output over all clips."""
    total = sum(((decode_offsets(cvae, c.feats, c.windows, z) - c.target) ** 2).mean(1).sum() for c in clips)
    return total / sum(len(c.target) for c in clips)


def slice_clip(feats: torch.Tensor, windows: torch.Tensor, t0: int, target: torch.Tensor, context: int = 3) -> Clip:
    """Frames t0 .. t0+len(target)-1 of an utterance, given its whole-audio speech inputs: only the
    bins their windows read are kept (a step then costs what the clip costs, not the utterance)."""
    w = windows[t0:t0 + len(target) + context - 1]
    lo, hi = int(w.min()), int(w.max()) + 1
    return Clip(feats[lo:hi], (w - lo).long(), target)


def clip_from_rig(samples: np.ndarray, model, face_rig: np.ndarray, first_frame: int) -> Clip:
    """A reference clip from 16 kHz audio and template face rig values at 30 fps.

    face_rig[i] is the pose at model frame first_frame + i (audio time (first_frame + i) / 30 s).
    Features are computed over the whole audio (as Generate does: utterance normalization uses
    all of it) and sliced to the bins the clip's windows need. Targets go through the rig
    function and are divided by the model's face offset scale.
    """
    from ..head import rig
    from . import features
    feats, windows = speech_inputs(samples, model.stats, model.face.cfg)
    context = features.CONTEXT
    n_total = windows.shape[0] - (context - 1)
    n = len(face_rig)
    if n == 0 or first_frame < 0 or first_frame + n > n_total:
        raise ValueError(f"frames {first_frame}..{first_frame + n - 1} are outside the audio's {n_total} frames")
    target = torch.from_numpy((rig.face_offsets(face_rig) / model.face_scale).astype(np.float32))
    return slice_clip(feats, windows, first_frame, target, context)


class _Prepared:
    """The z-independent part of one clip's decoder pass, computed once with the decoder frozen."""

    def __init__(self, cvae: CVAE, clip: Clip, gram: torch.Tensor):
        first = cvae.dec_time.convs[0]
        c_feat = cvae.cfg.freq_channels
        with torch.no_grad():
            codes = cvae.freq(clip.feats)                                    # (bins, C)
            x = codes[clip.windows].transpose(1, 2)                          # (W, C, bins)
            self.first_feat = F.conv1d(x, first.weight[:, :c_feat], first.bias, first.stride, first.padding)
            w_out, b_out = cvae.dec_out.weight, cvae.dec_out.bias            # (D, H), (D,)
            resid = b_out[None] - clip.target                                # (n, D)
            self.u = resid @ w_out                                           # (n, H)
            self.c = (resid ** 2).sum(1)                                     # (n,)
        self.first_cond_w = first.weight[:, c_feat:].detach()
        self.length = clip.windows.shape[1]
        self.gram = gram
        self.n = len(clip.target)
        self.dim = clip.target.shape[1]

    def sq_error_sum(self, cvae: CVAE, cond: torch.Tensor) -> torch.Tensor:
        """Sum over frames of the per-frame mean squared error, for condition (1, z+q)."""
        dec = cvae.dec_time
        first = dec.convs[0]
        c_map = cond[:, :, None].expand(-1, -1, self.length)
        cond_term = F.conv1d(c_map, self.first_cond_w, None, first.stride, first.padding)  # (1, C, L1)
        x = F.leaky_relu(self.first_feat + cond_term, 0.2)
        for conv in dec.convs[1:]:
            x = torch.cat([x, cond[:, :, None].expand(x.shape[0], -1, x.shape[2])], 1)
            x = F.leaky_relu(conv(x), 0.2)
        codes = x[:, :, 0]
        k = cvae.cfg.context
        ctx = codes.unfold(0, k, 1).transpose(1, 2)
        h = cvae.dec_hidden_features(ctx)                                    # (n, H)
        sq = ((h @ self.gram) * h).sum(1) + 2 * (h * self.u).sum(1) + self.c
        return sq.sum() / self.dim


class _Frozen:
    """Decoder weights without gradients, in eval mode, for the duration of a block (restored after)."""

    def __init__(self, cvae: CVAE):
        self.cvae = cvae

    def __enter__(self):
        self.flags = [p.requires_grad for p in self.cvae.parameters()]
        self.training = self.cvae.training
        for p in self.cvae.parameters():
            p.requires_grad_(False)
        self.cvae.eval()
        return self

    def __exit__(self, *exc):
        for p, f in zip(self.cvae.parameters(), self.flags):
            p.requires_grad_(f)
        self.cvae.train(self.training)


class LatentOptimizer:
    """Adam on z with the decoder frozen, one step at a time (so a UI can run it from a timer).

    z starts at 0; `mse_zero` is the reference reconstruction error there (the paper's NLO
    ablation). The model is only frozen inside each call, never between calls.
    """

    def __init__(self, cvae: CVAE, clips: list[Clip], lr: float = 0.05, quality: int = GOLD):
        if not clips:
            raise ValueError("latent optimization needs at least one reference clip")
        self.cvae, self.clips = cvae, clips
        self.z = torch.zeros(cvae.cfg.z_dim, requires_grad=True)
        self.q = torch.tensor([quality])
        self.n_frames = sum(len(c.target) for c in clips)
        self.steps_done = 0
        self.loss = float("nan")
        with _Frozen(cvae), torch.no_grad():
            self.mse_zero = float(clip_mse(cvae, clips, self.z))
            w = cvae.dec_out.weight
            gram = w.T @ w
            self.prepared = [_Prepared(cvae, c, gram) for c in clips]
        self.opt = torch.optim.Adam([self.z], lr=lr)

    def step(self) -> float:
        with _Frozen(self.cvae):
            self.opt.zero_grad()
            cond = self.cvae.condition(self.z.reshape(1, -1), self.q)
            loss = sum(p.sq_error_sum(self.cvae, cond) for p in self.prepared) / self.n_frames
            loss.backward()
            self.opt.step()
        self.steps_done += 1
        self.loss = float(loss.detach())
        return self.loss

    def result(self, cancelled: bool = False) -> LatentResult:
        with _Frozen(self.cvae), torch.no_grad():
            mse_after = float(clip_mse(self.cvae, self.clips, self.z))
        return LatentResult(self.z.detach().numpy().astype(np.float32).copy(), self.mse_zero, mse_after,
                            self.steps_done, cancelled)


def optimize_latent(cvae: CVAE, clips: list[Clip], steps: int = 150, lr: float = 0.05,
                    progress: Callable[[int, float], bool] | None = None,
                    quality: int = GOLD) -> LatentResult:
    """Gradient descent (Adam) on z with the decoder frozen; z starts at 0.

    `progress(step, mse)` is called every step; returning False stops early (UI cancel), and
    the z reached so far is returned with `cancelled` set.
    """
    opt = LatentOptimizer(cvae, clips, lr, quality)
    for step in range(steps):
        loss = opt.step()
        if progress is not None and progress(step, loss) is False:
            return opt.result(cancelled=True)
    return opt.result()


# ---------------------------------------------------------------------------- rig correction
@dataclass
class RigCorrection:
    """A per-channel gain and offset on the generated face rig values: out = clip(gain * v + bias, 0, 1).

    What a style's references show that the latent cannot express (a decoder that learned little
    style in z, or an artist's edit outside the training styles) is fitted here, in rig space, after
    z; with a decoder that does express the style it stays near identity.
    """

    gain: np.ndarray  # (P,)
    bias: np.ndarray  # (P,)

    @classmethod
    def identity(cls, n: int) -> "RigCorrection":
        return cls(np.ones(n, np.float32), np.zeros(n, np.float32))

    def is_identity(self) -> bool:
        return bool(np.all(self.gain == 1.0) and np.all(self.bias == 0.0))

    def apply(self, face: np.ndarray) -> np.ndarray:
        if self.is_identity():
            return face
        return np.clip(face * self.gain + self.bias, 0.0, 1.0).astype(np.float32)


def fit_rig_correction(generated: Sequence[np.ndarray], target: Sequence[np.ndarray], fit: np.ndarray | None = None,
                       ridge_gain: float = 0.005, ridge_bias: float = 0.01,
                       gain_range: tuple[float, float] = (0.5, 2.0)) -> RigCorrection:
    """Least squares gain/offset per channel from generated to target rig values (frames x P each).

    Ridge terms pull towards identity (gain 1, offset 0), so channels that barely move are not
    amplified; `fit` masks the channels to fit (the others stay identity).
    """
    x = np.concatenate([np.asarray(g, np.float64) for g in generated])
    y = np.concatenate([np.asarray(t, np.float64) for t in target])
    n, p = x.shape
    fit = np.ones(p, bool) if fit is None else np.asarray(fit, bool)
    gain, bias = np.ones(p), np.zeros(p)
    for c in np.nonzero(fit)[0]:
        xc, yc = x[:, c], y[:, c]
        a = np.array([[xc @ xc + ridge_gain * n, xc.sum()], [xc.sum(), n * (1 + ridge_bias)]])
        rhs = np.array([xc @ yc + ridge_gain * n, yc.sum()])
        g, b = np.linalg.solve(a, rhs)
        g = float(np.clip(g, *gain_range))
        gain[c], bias[c] = g, float(np.clip((yc.sum() - g * xc.sum()) / (n * (1 + ridge_bias)), -1.0, 1.0))
    return RigCorrection(gain.astype(np.float32), bias.astype(np.float32))


@dataclass
class CorrectionFit:
    """A style's rig correction and what it changed: rig-space MSE of the generations with z, before and after."""

    correction: RigCorrection
    mse_before: float
    mse_after: float

    def summary(self, channels: Sequence[str]) -> str:
        big = np.argsort(-np.abs(self.correction.bias) - np.abs(self.correction.gain - 1))[:3]
        shown = ", ".join(f"{channels[i]} x{self.correction.gain[i]:.2f}{self.correction.bias[i]:+.2f}" for i in big)
        return f"rig-space MSE with z {self.mse_before:.4f} -> {self.mse_after:.4f} with the rig correction ({shown})"


def fit_style_correction(model, z: np.ndarray, clips: Sequence[tuple[np.ndarray, int, np.ndarray]],
                         fit: np.ndarray | None = None) -> CorrectionFit:
    """The rig correction fitted after z (Optimize Style, the bundled presets), for what z cannot express.

    `clips` are (16 kHz audio, first frame, target face rig values (n, P)) at the model's FPS; each distinct
    audio array is generated once with z; `fit` masks the channels to fit (`fit_rig_correction`)."""
    faces: dict[int, np.ndarray] = {}
    gen, target = [], []
    for samples, first, values in clips:
        if id(samples) not in faces:
            faces[id(samples)] = generate(model, samples, z).face
        gen.append(faces[id(samples)][first:first + len(values)])
        target.append(values)
    corr = fit_rig_correction(gen, target, fit)
    before = float(np.mean([((g - t) ** 2).mean() for g, t in zip(gen, target)]))
    after = float(np.mean([((corr.apply(g) - t) ** 2).mean() for g, t in zip(gen, target)]))
    return CorrectionFit(corr, before, after)


def blend_corrections(c1: RigCorrection | None, c2: RigCorrection | None, blend: float, n: int) -> RigCorrection:
    """Linear mix of two corrections (None = identity), like the latents."""
    a = c1 or RigCorrection.identity(n)
    b = c2 or RigCorrection.identity(n)
    t = float(min(max(blend, 0.0), 1.0))
    if t <= 0.0:
        return a
    if t >= 1.0:
        return b
    return RigCorrection(((1 - t) * a.gain + t * b.gain).astype(np.float32),
                         ((1 - t) * a.bias + t * b.bias).astype(np.float32))


# ---------------------------------------------------------------------------- style arithmetic
def style_latent(z1: Sequence[float], z2: Sequence[float] | None = None, blend: float = 0.0) -> np.ndarray:
    """The z Generate uses: preset z1 mixed linearly towards z2 by `blend` in [0, 1]."""
    a = np.asarray(z1, np.float32)
    if z2 is None or blend <= 0.0:
        return a.copy()
    b = np.asarray(z2, np.float32)
    if b.shape != a.shape:
        raise ValueError(f"cannot blend latents of {a.size} and {b.size} values")
    t = float(min(max(blend, 0.0), 1.0))
    if t >= 1.0:
        return b.copy()
    return ((1.0 - t) * a + t * b).astype(np.float32)


@dataclass
class StyleChoice:
    z: np.ndarray
    intensity: float
    label: str
    correction: RigCorrection | None = None

    def face_output(self, curves: RigCurves) -> np.ndarray:
        """The generated face rig values as this style delivers them (before intensity): its rig
        correction, then the lip seals again, which a correction of the jaw or mouthClose would undo."""
        if self.correction is None:
            return curves.face
        return seal_lips(self.correction.apply(curves.face), curves.seal)


def apply_intensity(values: np.ndarray, intensity: float) -> np.ndarray:
    """Scale rig values around the rest pose (all zeros in this rig): 0 = rest, 1 = unchanged.

    Values stay in the rig's [0, 1] range.
    """
    k = float(min(max(intensity, 0.0), MAX_INTENSITY))
    if k == 1.0:
        return values
    return np.clip(np.asarray(values, np.float32) * k, 0.0, 1.0).astype(np.float32)
