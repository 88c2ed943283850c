"""Lip seals where a phone recognizer hears /p b m/: the lips meet on those frames, whatever the cVAE made.

Why: pocketsphinx's phone recognizer (allphone search with its bundled US-English acoustic model and
phone n-gram, trained on far more speech than our corpus) finds /p b m/ frames better than the
bundled cVAE's lips (closure F1 0.771 against 0.699 on held-out TTS, 0.650 against 0.595 on real
English), and sealing the cVAE's curves on the frames it marks beats the cVAE on every set (README
"Measured"). A seal puts the lips where they meet for the frame's own jaw: mouthClose cancels the jaw's
opening (`performance.seal_to_mouth_close`), mouthPress closes what is left of the lips' rest gap (as
the ground truth's /p b m/ press), a jaw opened wider than mouthClose can cancel comes up to that, and
the channels that part the lips (lower lip down, upper lip up, funnel) are taken out. Smile, stretch
and the rest stay the cVAE's. The frame either side gets half a seal so the lips do not snap shut.
bpy-free.
"""
from __future__ import annotations

import functools
import os
import tempfile
import threading

import numpy as np

from .audio import SAMPLE_RATE
from .channels import FACE_CHANNELS, FPS
from .performance import CLOSE, JAW, PRESS, seal_to_mouth_close
from .pocketsphinx_align import decode_utterance, pcm16
from .template_head import CLOSE_SEAL_JAW, PRESS_SEAL

LANGUAGE_WEIGHT = 2.0  # against pocketsphinx's default 6.5: closure F1 0.774 / 0.663 vs 0.627 / 0.500
                       # (held-out TTS / real English, measured with noise removal still on)
BEAM = 1e-20
FRAMES_PER_S = 100     # pocketsphinx's frame rate
PIECE_S = 60.0         # longer audio is recognized in pieces of this length: bounds the search's memory
BILABIAL_PHONES = frozenset({"P", "B", "M"})
EDGE_SEAL = 0.5        # seal on the frame before and after a sealed run
PARTING = [FACE_CHANNELS.index(c) for c in ("mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
                                            "mouthUpperUpRight", "mouthFunnel")]  # they open the lips whatever the jaw

Segment = tuple[str, int, int]  # phone, first and last recognizer frame (inclusive)
_LOCK = threading.Lock()        # one decoder per language weight, used by one caller at a time


@functools.cache
def _decoder(language_weight: float):
    """The acoustic model's own front-end settings but for its noise removal, whose noise estimate carries
    over from one utterance to the next: with it, a clip's phones depended on the clip decoded before."""
    from pocketsphinx import Decoder, get_model_path

    models = get_model_path()
    with open(os.path.join(models, "en-us", "en-us", "feat.params"), encoding="ascii") as f:
        params = [line for line in f if not line.startswith("-remove_noise")]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "feat.params")
        with open(path, "w", encoding="ascii") as f:
            f.writelines(params + ["-remove_noise no\n"])
        return Decoder(allphone=os.path.join(models, "en-us", "en-us-phone.lm.bin"), featparams=path,
                       lw=language_weight, beam=BEAM, pbeam=BEAM, loglevel="FATAL", samprate=SAMPLE_RATE)


def recognize(samples: np.ndarray, language_weight: float = LANGUAGE_WEIGHT) -> list[Segment]:
    """Best phone sequence of 16 kHz mono speech, as (phone, first frame, last frame) at 100 fps.
    The same samples always give the same phones, whatever was recognized before."""
    piece = int(PIECE_S * SAMPLE_RATE)
    out: list[Segment] = []
    with _LOCK:
        decoder = _decoder(language_weight)
        for lo in range(0, max(len(samples), 1), piece):
            decode_utterance(decoder, pcm16(samples[lo:lo + piece]))
            first = lo * FRAMES_PER_S // SAMPLE_RATE
            out += [(s.word, first + s.start_frame, first + s.end_frame) for s in decoder.seg()]
    return out


def bilabial_frames(recognized: list[Segment], n_frames: int) -> np.ndarray:
    """Animation frames (at FPS) whose time lies inside a recognized P, B or M."""
    t = np.arange(n_frames) / FPS * FRAMES_PER_S
    out = np.zeros(n_frames, bool)
    for phone, first, last in recognized:
        if phone in BILABIAL_PHONES:
            out |= (t >= first) & (t < last + 1)
    return out


def sealed(face: np.ndarray, samples: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The generated face rig values of `samples` with their seals, and the seal weights (kept so a
    style's rig correction can be followed by the same seals)."""
    weights = seal_weights(samples, len(face))
    return seal_lips(face, weights), weights


def seal_weights(samples: np.ndarray, n_frames: int) -> np.ndarray:
    """(n_frames,) how far to seal each frame: 1 inside a recognized /p b m/, EDGE_SEAL next to one, else 0."""
    inside = bilabial_frames(recognize(samples), n_frames).astype(np.float32)
    edges = np.maximum(np.r_[inside[1:], 0.0], np.r_[0.0, inside[:-1]]) * EDGE_SEAL
    return np.maximum(inside, edges).astype(np.float32)


def seal_lips(face: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Face rig values sealed by `weights` (0: unchanged, 1: lips meet).

    mouthClose cancels jawOpen's opening up to jawOpen = CLOSE_SEAL_JAW, so a wider jaw is brought up to
    that; it closes only that share of the lips' rest gap, so mouthPress closes the rest (without it, the
    lips stayed 1-1.5 mm apart on a nearly shut jaw, as most /p b m/ have). Closing channels are raised
    to the seal's values, never lowered; the lip-parting channels are scaled by 1 - weight."""
    out = np.array(face, np.float32)
    out[:, JAW] -= weights * np.maximum(out[:, JAW] - CLOSE_SEAL_JAW, 0.0)
    close = np.clip(seal_to_mouth_close(np.ones(len(out)), out[:, JAW]), 0.0, 1.0)
    out[:, CLOSE] = np.maximum(out[:, CLOSE], weights * close)
    out[:, PRESS] = np.maximum(out[:, PRESS], (weights * PRESS_SEAL * (1.0 - close))[:, None])
    out[:, PARTING] *= (1.0 - weights)[:, None]
    return out
