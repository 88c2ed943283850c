"""Phone timings of real English speech from pocketsphinx's bundled US-English models: forced
alignment of a known transcript, in the words of pocketsphinx's bundled CMU dictionary.

Timings are an aligner's (10 ms frames), in the project's phone names. bpy-free.
"""
from __future__ import annotations

import functools
import re

import numpy as np

from .audio import SAMPLE_RATE as SR
from .phones import Segment, normalize

ALIGN_SILPROB = 1.0  # pocketsphinx's optional-silence prior between words (its default 0.005 misses
                     # most commas' pauses: 3 of 9 on flite clips, against 9 of 9 and none spurious at 1.0)
WIDE_BEAMS = {"beam": 1e-80, "wbeam": 1e-60, "pbeam": 1e-80}  # the retry when the default beams (1e-48) prune the
                     # text's one path away: 10 of 210 corpus English validation lines failed with their own text,
                     # 3 with the retry


def pcm16(samples: np.ndarray) -> bytes:
    """Float samples in [-1, 1] as the 16-bit little-endian PCM pocketsphinx decodes."""
    return (np.clip(samples, -1, 1) * 32767).astype("<i2").tobytes()


def decode_utterance(decoder, pcm: bytes) -> None:
    """One whole utterance through `decoder` (its results are then read off the decoder)."""
    decoder.start_utt()
    decoder.process_raw(pcm, no_search=False, full_utt=True)
    decoder.end_utt()


@functools.cache
def cmu_dictionary() -> dict[str, tuple[tuple[str, ...], ...]]:
    """Word -> its pronunciations (ARPAbet phones, no stress marks) in the dictionary that
    `align_pocketsphinx` aligns with: pocketsphinx's bundled CMU dictionary, read once (126k words,
    about 0.4 s). A word missing from it cannot be aligned."""
    from pocketsphinx import Config

    prons: dict[str, list[tuple[str, ...]]] = {}
    with open(Config()["dict"], encoding="ascii") as f:
        for line in f:
            word, *phones = line.split()
            prons.setdefault(re.sub(r"\(\d+\)$", "", word), []).append(tuple(phones))
    return {w: tuple(p) for w, p in prons.items()}


def align_pocketsphinx(samples: np.ndarray, text: str, silprob: float = ALIGN_SILPROB) -> tuple[list[Segment], list[Segment]]:
    """Force-align `text` (lower-case words in the CMU dictionary) to 16 kHz speech.

    Returns (phones, words) as (start_s, end_s, name); phones in the project's names (SIL -> pau),
    words with pocketsphinx's pronunciation-variant suffix "(2)" dropped and "<sil>" for pauses.
    Gaps the aligner leaves (none in practice) and the audio before/after are filled with pau, and
    neighbouring pauses merged.
    """
    from pocketsphinx import Decoder

    pcm = pcm16(samples)
    alignment = None
    for beams in ({}, WIDE_BEAMS):  # the default beams first: where they find a path, it stays as it was
        decoder = Decoder(lm=None, bestpath=False, loglevel="FATAL", samprate=SR, silprob=silprob, **beams)
        decoder.set_align_text(text)
        decode_utterance(decoder, pcm)        # first pass: word segmentation
        try:
            decoder.set_alignment()           # raises where the first pass found no path
        except RuntimeError:
            continue
        decode_utterance(decoder, pcm)        # second pass: phone and state durations
        alignment = decoder.get_alignment()
        if alignment is not None:
            break
    if alignment is None:
        raise RuntimeError(f"pocketsphinx could not align {text!r}")
    frame_s = 1.0 / 100  # pocketsphinx's default 100 frames per second
    phones, words = [], []
    for w in alignment:
        name = re.sub(r"\(\d+\)$", "", w.name)
        words.append((w.start * frame_s, (w.start + w.duration) * frame_s, name))
        for p in w:
            phones.append((p.start * frame_s, (p.start + p.duration) * frame_s, normalize(p.name)))
    dur = len(samples) / SR
    filled: list[Segment] = []
    t = 0.0

    def put(s: float, e: float, p: str) -> None:
        if filled and p == "pau" and filled[-1][2] == "pau":  # one pause, however many <sil> words
            filled[-1] = (filled[-1][0], e, "pau")
        else:
            filled.append((s, e, p))

    for s, e, p in phones:
        s, e = min(s, dur), min(e, dur)
        if s > t + 1e-9:
            put(t, s, "pau")
        if e > s:
            put(s, e, p)
        t = max(t, e)
    if t < dur - 1e-9:
        put(t, dur, "pau")
    return filled, words
