"""A recording of real speech with automatic phone labels: the corpus's silver tier inputs."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence, TypeVar

import numpy as np

from ..runtime.phones import Segment

T = TypeVar("T")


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


def take_turns(queues: Sequence[Sequence[T]]) -> list[T]:
    """The queues' items one from each in turn (the first of every queue, then the second, ...), so
    that any prefix of a real source's lines mixes its speakers."""
    return [q[i] for i in range(max(map(len, queues), default=0)) for q in queues if i < len(q)]
