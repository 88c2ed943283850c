"""A recording of real speech with automatic phone labels: the corpus's silver tier inputs."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

Segment = tuple[float, float, str]


@dataclass(frozen=True)
class RealClip:
    """One real line: 16 kHz mono audio and the phones a labeller found in it (project phone names,
    covering the whole clip, pauses as "pau")."""

    uid: str        # unique across sources, usable as a file name
    speaker: str    # the voice (actor or character) that says it: the unit of the held-out split
    lang: str       # espeak-style language code ("en", "nl")
    source: str     # where it came from ("queen:ANDSON.SB")
    samples: np.ndarray
    segments: list[Segment]
    text: str = ""  # the words it says (subtitle or script)
