"""Lip seals where a recognizer hears /p b m/: the lips meet on those frames, whatever the cVAE made.

Why: the model alone (the default) hears /p b m/ in any language, but on real English speech a known
or heard text places them better (README "Figures"). A seal puts the lips where they meet for the
frame's own jaw: mouthClose cancels the jaw's opening (`template_head.seal_to_mouth_close`), mouthPress
closes what is left of the lips' rest gap (as the ground truth's /p b m/ press), a jaw opened wider than
mouthClose can cancel comes up to that, and the channels that part the lips (lower lip down, upper lip up,
funnel) are taken out. Smile, stretch and the rest stay the cVAE's. The frame either side gets half a
seal so the lips do not snap shut.

One Lip Seals choice beside the model alone (`LIP_SEALS`): "english_words" for English dialogue, the
words Whisper tiny.en hears (`whisper_words.py`), force-aligned for their phones by pocketsphinx and then
sealed as a transcript is (below). It costs several times the model's CPU time, and on speech in other
languages it hears English words that are not there, so it is the user's choice, not the default.
pocketsphinx's US-English phone search (`recognize`) seals only what the aligner cannot place; as a
choice of its own ("phones") it lowered every development set of the Whisper-encoder model, and was
removed (docs/experiments.md, 2026-12-23).

A transcript (the line's English text, as game dialogue has; `transcript.py`) replaces the choice: its words
are force-aligned, the lips are sealed on their P, B and M, and kept from meeting on the frames aligned to
the other speech phones more than OPEN_MARGIN frames from a seal (the cVAE's own closures there are false
ones). From recognized phones that opening lowered every language of the development set; from a known
text it raised it (docs/experiments.md).
bpy-free.
"""
from __future__ import annotations

import functools
import os
import tempfile
import threading

import numpy as np

from ..head.channels import CLOSE, FACE_CHANNELS, FPS, JAW, PRESS
from ..head.template_head import CLOSE_SEAL_JAW, PRESS_SEAL, seal_to_mouth_close
from .aligner import align_pocketsphinx, decode_utterance, pcm16
from .audio import SAMPLE_RATE
from .phones import is_silence
from .transcript import align_transcript
from .whisper_words import heard_words

LANGUAGE_WEIGHT = 2.0  # against pocketsphinx's default 6.5: closure F1 0.774 / 0.663 vs 0.627 / 0.500
                       # (held-out TTS / real English, measured with noise removal still on)
BEAM = 1e-20
FRAMES_PER_S = 100     # pocketsphinx's frame rate
PIECE_S = 60.0         # longer audio is recognized in pieces of this length: bounds the search's memory
BILABIAL_PHONES = frozenset({"P", "B", "M"})
EDGE_SEAL = 0.5        # seal on the frame before and after a sealed run
OPEN_MARGIN = 1        # frames next to a seal that a transcript's other phones do not open: corpus English
                       # validation lines scored closure F1 0.810 with 0, 0.843 with 1, 2 and 3
PARTING = [FACE_CHANNELS.index(c) for c in ("mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
                                            "mouthUpperUpRight", "mouthFunnel")]  # they open the lips whatever the jaw

LIP_SEALS = ("none", "english_words")  # the Lip Seals choice: UI, CLI, curve files, ledger
DEFAULT_LIP_SEALS = "none"  # the model alone: the seals add nothing measurable to this bundle (README "Figures")
Segment = tuple[str, int, int]  # phone, first and last recognizer frame (inclusive)
_LOCK = threading.Lock()        # the cached decoder, used by one caller at a time


@functools.cache
def _decoder(language_weight: float):
    """The phone search (allphone, the en-us phone n-gram) with the acoustic model's own front-end settings
    but for its noise removal, whose noise estimate carries over from one utterance to the next: with it, a
    clip's phones depended on the clip decoded before."""
    from pocketsphinx import Decoder, get_model_path

    models = get_model_path()
    with open(os.path.join(models, "en-us", "en-us", "feat.params"), encoding="ascii") as f:
        params = [line for line in f if not line.startswith("-remove_noise")]
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "feat.params")
        with open(path, "w", encoding="ascii") as f:
            f.writelines(params + ["-remove_noise no\n"])
        return Decoder(featparams=path, loglevel="FATAL", samprate=SAMPLE_RATE, lw=language_weight, beam=BEAM,
                       pbeam=BEAM, allphone=os.path.join(models, "en-us", "en-us-phone.lm.bin"))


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


def recognize_words(samples: np.ndarray) -> list[Segment]:
    """The phones of the English words Whisper hears in 16 kHz mono speech (`english_words`), force-aligned,
    as (phone, first frame, last frame) at 100 fps; pauses PAU (SIL). Long audio goes in PIECE_S pieces; a
    piece whose words the aligner cannot place gets the phone search's P, B and M instead: sealed on those,
    none of it opened."""
    piece = int(PIECE_S * SAMPLE_RATE)
    out: list[Segment] = []
    for lo in range(0, max(len(samples), 1), piece):
        part = samples[lo:lo + piece]
        words = heard_words(part)
        if not words:
            continue
        first = lo * FRAMES_PER_S // SAMPLE_RATE
        try:
            phones, _ = align_pocketsphinx(part, " ".join(words))
        except RuntimeError:
            out += [(p, first + start, first + end) for p, start, end in recognize(part) if p in BILABIAL_PHONES]
            continue
        out += _segments(phones, first)
    return out


def _segments(phones: list[tuple[float, float, str]], first: int = 0) -> list[Segment]:
    """An aligner's (start_s, end_s, phone) as (PHONE, first frame, last frame) at 100 fps, from frame `first`."""
    return [(p.upper(), first + round(s * FRAMES_PER_S), first + round(e * FRAMES_PER_S) - 1) for s, e, p in phones]


def bilabial_frames(recognized: list[Segment], n_frames: int) -> np.ndarray:
    """Animation frames (at FPS) whose time lies inside a recognized P, B or M."""
    return _frames_inside(recognized, n_frames, BILABIAL_PHONES.__contains__)


def _frames_inside(segments: list[Segment], n_frames: int, keep) -> np.ndarray:
    """Animation frames (at FPS) whose time lies inside a segment whose phone `keep` accepts."""
    t = np.arange(n_frames) / FPS * FRAMES_PER_S
    out = np.zeros(n_frames, bool)
    for phone, first, last in segments:
        if keep(phone):
            out |= (t >= first) & (t < last + 1)
    return out


def sealed(face: np.ndarray, samples: np.ndarray, lip_seals: str = DEFAULT_LIP_SEALS,
           transcript: str | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The generated face rig values of `samples` with their seals, and the seal weights (kept so a
    style's rig correction can be followed by the same seals)."""
    weights = seal_weights(samples, len(face), lip_seals, transcript)
    return seal_lips(face, weights), weights


def seal_weights(samples: np.ndarray, n_frames: int, lip_seals: str = DEFAULT_LIP_SEALS,
                 transcript: str | None = None) -> np.ndarray:
    """(n_frames,) how far to seal each frame: 1 inside a /p b m/, EDGE_SEAL next to one, else 0; with a
    transcript or heard English words, -1 on the frames aligned to other speech phones, more than
    OPEN_MARGIN from a seal."""
    if lip_seals not in LIP_SEALS:
        raise ValueError(f"unknown lip seals {lip_seals!r}: use one of {', '.join(LIP_SEALS)}")
    if transcript:
        segments = _segments(align_transcript(samples, transcript))
    elif lip_seals == "none":  # the model alone
        return np.zeros(n_frames, np.float32)
    else:
        segments = recognize_words(samples)
    inside = bilabial_frames(segments, n_frames)
    weights = inside.astype(np.float32)
    edges = np.maximum(np.r_[weights[1:], 0.0], np.r_[0.0, weights[:-1]]) * EDGE_SEAL
    weights = np.maximum(weights, edges)
    near = np.convolve(inside, np.ones(2 * OPEN_MARGIN + 1), "same") > 0
    other_speech = _frames_inside(segments, n_frames, lambda p: p not in BILABIAL_PHONES and not is_silence(p))
    weights[other_speech & ~near] = -1.0
    return weights.astype(np.float32)


def seal_lips(face: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Face rig values sealed by `weights` (0: unchanged, 1: lips meet, -1: mouthClose and mouthPress out,
    so the lips do not meet).

    mouthClose cancels jawOpen's opening up to jawOpen = CLOSE_SEAL_JAW, so a wider jaw is brought up to
    that; it closes only that share of the lips' rest gap, so mouthPress closes the rest (without it, the
    lips stayed 1-1.5 mm apart on a nearly shut jaw, as most /p b m/ have). Closing channels are raised
    to the seal's values, never lowered; the lip-parting channels are scaled by 1 - weight."""
    out = np.array(face, np.float32)
    keep = 1.0 + np.minimum(weights, 0.0)
    out[:, CLOSE] *= keep
    out[:, PRESS] *= keep[:, None]
    weights = np.maximum(weights, 0.0)
    out[:, JAW] -= weights * np.maximum(out[:, JAW] - CLOSE_SEAL_JAW, 0.0)
    close = np.clip(seal_to_mouth_close(np.ones(len(out)), out[:, JAW]), 0.0, 1.0)
    out[:, CLOSE] = np.maximum(out[:, CLOSE], weights * close)
    out[:, PRESS] = np.maximum(out[:, PRESS], (weights * PRESS_SEAL * (1.0 - close))[:, None])
    out[:, PARTING] *= (1.0 - weights)[:, None]
    return out
