"""Phone timings -> coarticulated template-rig curves at 30 fps (the corpus's ground truth).

Cohen–Massaro dominance blending: every phone pulls each rig channel toward its viseme target with
a dominance that is flat over the phone's core and decays (and is cut off) away from it, so
neighbouring phones shape each other and long pauses relax to rest. Lip-constrained phones
(/p b m/, /f v/) then force their key channels during the phone, so a bilabial seals the lips on at
least one frame however short it is. Loudness scales jaw and articulation mildly, as JALI's
jaw/lip fields do. Pure numpy, no bpy.
"""
from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from typing import Sequence

import numpy as np

from ..head.channels import CLOSE, FACE_CHANNELS, FPS, JAW, PRESS, TONGUE_CHANNELS
from ..head.template_head import seal_to_mouth_close
from ..runtime.phones import BILABIALS, Segment, is_silence, normalize
from . import visemes as ph

_CI = {c: i for i, c in enumerate(FACE_CHANNELS)}
PROTRUSION = [_CI["mouthFunnel"], _CI["mouthPucker"]]
SMILE = [_CI["mouthSmileLeft"], _CI["mouthSmileRight"]]
LEFT = [i for i, c in enumerate(FACE_CHANNELS) if c.endswith("Left")]
RIGHT = [i for i, c in enumerate(FACE_CHANNELS) if c.endswith("Right")]

CORE_SPEECH = 0.5  # share of a phone's duration over which its dominance is flat
CUTOFF_S = 0.18  # dominance reaches exactly 0 this far from a phone's core: pauses can rest
REST_DOMINANCE = 1e-4  # the rest pose's weak, ever-present pull (keeps the blend defined)
HOLD_RAMP_S = 0.045  # ramp in/out of a lip constraint. 25 ms made the ground truth's closures more precise
#                     but not the model's (held-out TTS closure F1 0.680 against 0.699, one seed); 20 ms for
#                     /p b m/ alone left F1 level and closed fewer of them (docs/experiments.md, 2026-12-23)
LOUD_GAIN = 0.25  # max relative change of jaw/articulation with loudness
LOUD_DB_SPAN = 10.0  # dB from the speech median that gives the full LOUD_GAIN


@dataclass(frozen=True)
class Style:
    """A speaker's way of articulating; applied to the viseme targets before blending."""

    articulation: float = 1.0  # scales lip shapes
    jaw_range: float = 1.0  # scales jaw opening
    smile_bias: float = 0.0  # added smile while speaking
    protrusion: float = 1.0  # scales funnel/pucker
    asymmetry: float = 0.0  # >0: left side stronger, <0: right
    anticipation_s: float = 0.04  # how early visual targets lead the audio

    @classmethod
    def neutral(cls) -> "Style":
        return cls()

    @classmethod
    def random(cls, rng: np.random.Generator) -> "Style":
        """A plausible delivery: variation around neutral wide enough to span the bundled styles
        (`STYLE_PRESETS`), so the latent learns to express each of them."""
        return cls(
            articulation=float(rng.uniform(0.65, 1.35)),
            jaw_range=float(rng.uniform(0.6, 1.4)),
            smile_bias=float(rng.choice([0.0, rng.uniform(0.05, 0.35)])),
            protrusion=float(rng.uniform(0.6, 1.4)),
            asymmetry=float(rng.uniform(-0.15, 0.15)),
            anticipation_s=float(rng.uniform(0.02, 0.06)),
        )

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)


# the bundled style presets, as the corpus's Styles that the references are performed in
STYLE_PRESETS = {
    "articulate": Style(articulation=1.3, jaw_range=1.35, protrusion=1.3),
    "relaxed": Style(articulation=0.7, jaw_range=0.65, protrusion=0.7),
    "smiling": Style(smile_bias=0.3),
}


def styled_face_target(phone: str, style: Style) -> np.ndarray:
    """The phone's face target as this speaker would form it (silence stays at rest)."""
    t = ph.face_vector(ph.spec(phone).face)
    if is_silence(normalize(phone)):
        return t
    close = t[CLOSE]
    t *= style.articulation
    t[JAW] *= style.jaw_range / style.articulation
    t[PROTRUSION] *= style.protrusion / style.articulation
    t[SMILE] += style.smile_bias
    t[LEFT] *= 1.0 + style.asymmetry
    t[RIGHT] *= 1.0 - style.asymmetry
    t[CLOSE] = close  # closure is binary-ish: a style never weakens a seal
    return np.clip(t, 0.0, 1.0)


def frame_times(n_frames: int) -> np.ndarray:
    """Time in seconds of each model frame (frame t at t/30 s)."""
    return np.arange(n_frames) / FPS


def frame_loudness(samples_16k: np.ndarray, n_frames: int, sr: int = 16000, window_s: float = 0.032) -> np.ndarray:
    """RMS level in dB of a window centred at each frame time (the loudness the jaw follows)."""
    x = np.asarray(samples_16k, dtype=np.float64).reshape(-1)
    half = int(window_s * sr / 2)
    csum = np.concatenate([[0.0], np.cumsum(x * x)])
    centre = np.round(frame_times(n_frames) * sr).astype(int)
    lo = np.clip(centre - half, 0, len(x))
    hi = np.clip(centre + half, 0, len(x))
    energy = (csum[hi] - csum[lo]) / np.maximum(hi - lo, 1)
    return 10.0 * np.log10(energy + 1e-10)


def smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 (frames) with edge padding."""
    if sigma <= 0:
        return x
    r = max(1, int(3 * sigma))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    pad = np.pad(x, [(r, r)] + [(0, 0)] * (x.ndim - 1), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(pad, 2 * r + 1, axis=0)
    return windows @ k


def _dominance_shape(t: np.ndarray, segs: Sequence[Segment], lead: float) -> np.ndarray:
    """(n_frames, n_segs) temporal dominance: 1 over each phone's core, decaying to 0 at CUTOFF_S."""
    start = np.array([s for s, _, _ in segs])
    end = np.array([e for _, e, _ in segs])
    silent = np.array([is_silence(normalize(p)) for _, _, p in segs])
    rate = np.array([ph.spec(p).rate for _, _, p in segs])
    centre = (start + end) / 2 - lead
    half_core = (end - start) / 2 * np.where(silent, 1.0, CORE_SPEECH)
    d = np.maximum(np.abs(t[:, None] - centre[None, :]) - half_core[None, :], 0.0)
    taper = 0.5 * (1 + np.cos(np.pi * np.minimum(d / CUTOFF_S, 1.0)))
    return np.exp(-rate[None, :] * d) * taper


def _blend(shape: np.ndarray, strength: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """Dominance-weighted average of the targets, with a faint pull to rest (zeros)."""
    w = shape[:, :, None] * strength[None, :, :]  # (frames, segs, channels)
    return (w * targets[None]).sum(1) / (w.sum(1) + REST_DOMINANCE)


def _hold_window(t: np.ndarray, start: float, end: float, lead: float) -> np.ndarray:
    """1 while a lip constraint holds (the phone shifted by lead, always including the frame nearest
    its centre), with cosine ramps of HOLD_RAMP_S either side."""
    nearest = np.round((start + end) / 2 * FPS) / FPS
    lo = min(start - lead, nearest)
    hi = max(end - lead, nearest)
    d = np.maximum(np.maximum(lo - t, t - hi), 0.0)
    return 0.5 * (1 + np.cos(np.pi * np.minimum(d / HOLD_RAMP_S, 1.0)))


def _loudness_gain(loudness_db: np.ndarray, speaking: np.ndarray) -> np.ndarray:
    """Per-frame gain in [1-LOUD_GAIN, 1+LOUD_GAIN] from loudness relative to the speech median."""
    ref = np.median(loudness_db[speaking]) if speaking.any() else np.median(loudness_db)
    rel = np.clip((loudness_db - ref) / LOUD_DB_SPAN, -1.0, 1.0)
    return smooth(1.0 + LOUD_GAIN * rel, 2.0)


def perform(
    segments: Sequence[Segment],
    n_frames: int,
    style: Style | None = None,
    loudness_db: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Face (n_frames, len(FACE_CHANNELS)) and tongue (n_frames, len(TONGUE_CHANNELS)) curves in [0, 1]
    for phone segments [(start_s, end_s, phone)], as `style` speaks them at the given loudness."""
    style = style or Style.neutral()
    t = frame_times(n_frames)
    face = np.zeros((n_frames, len(FACE_CHANNELS)))
    tongue = np.zeros((n_frames, len(TONGUE_CHANNELS)))
    segs = [(float(s), float(e), normalize(p)) for s, e, p in segments if e > s]
    if not segs or n_frames == 0:
        return face.astype(np.float32), tongue.astype(np.float32)
    specs = [ph.spec(p) for _, _, p in segs]
    shape = _dominance_shape(t, segs, style.anticipation_s)

    face_t = np.stack([styled_face_target(p, style) for _, _, p in segs])
    face_s = np.stack([np.full(len(FACE_CHANNELS), s.dom_lips) for s in specs])
    face_s[:, JAW] = [s.dom_jaw for s in specs]
    face = smooth(_blend(shape, face_s, face_t), 0.8)

    tongue_t = np.stack([ph.tongue_vector(s.tongue) for s in specs])
    tongue_s = np.stack([np.full(len(TONGUE_CHANNELS), s.dom_tongue) for s in specs])
    tongue = smooth(_blend(shape, tongue_s, tongue_t), 0.8)

    if loudness_db is not None:
        speaking = shape[:, [i for i, (_, _, p) in enumerate(segs) if p != "pau"]].sum(1) > 0.5
        gain = _loudness_gain(np.asarray(loudness_db, dtype=np.float64)[:n_frames], speaking)
        face[:, JAW] *= gain
        others = [i for i in range(len(FACE_CHANNELS)) if i not in (JAW, CLOSE)]
        face[:, others] *= (1.0 + 0.5 * (gain - 1.0))[:, None]

    # the seal comes from the lip constraints alone: blended by dominance it would leak into neighbours
    face[:, CLOSE] = 0.0
    # bilabials last: a seal wins over a neighbouring /f v/ (as in "up from")
    constrained = sorted(((p in BILABIALS, s, e, sp, target)
                          for (s, e, p), sp, target in zip(segs, specs, face_t) if sp.keys), key=lambda c: c[0])
    for _, s, e, sp, target in constrained:
        w = _hold_window(t, s, e, 0.0)[:, None]  # acoustically, the closure is the segment: no lead
        k = [_CI[c] for c in sp.keys]
        face[:, k] = (1 - w) * face[:, k] + w * target[k]
    face[:, CLOSE] = seal_to_mouth_close(face[:, CLOSE], face[:, JAW])
    return np.clip(face, 0, 1).astype(np.float32), np.clip(tongue, 0, 1).astype(np.float32)


def degrade_silver(face: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Face curves as a video-based solver would deliver them: late, smoothed, noisy, and with lip
    closures that undershoot (the silver tier of the corpus)."""
    lag = int(rng.integers(1, 4))
    out = np.concatenate([np.repeat(face[:1], lag, 0), face[:-lag]])[: len(face)].astype(np.float64)
    out = smooth(out, float(rng.uniform(0.8, 2.0)))
    under = float(rng.uniform(0.55, 0.85))
    out[:, [CLOSE] + PRESS] *= under
    out += smooth(rng.normal(0.0, rng.uniform(0.01, 0.03), out.shape), 1.0)
    return np.clip(out, 0, 1).astype(np.float32)
