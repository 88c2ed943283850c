"""Name maps: which of a character's controls each template rig channel drives, and how strongly.

A head used without Fit to Character is keyed by name. Heads carry the same ARKit shapes under
several naming conventions, so a map is built from the convention that finds most of the model's
channels among the head's shape-key names. A map is a list of rows (model channel, control, gain):
a control's value is the sum over its rows of gain x channel value, clipped to the control's range.
The name conventions give one row per channel (a gain of 1); the Oculus viseme convention sums a
few channels into each viseme, because 15 visemes cannot be named after 28 channels one to one
(see VISEME_ROWS). A user's own map (the head's Name Map rows in the sidebar) overrides all of it.
"""
from __future__ import annotations

import re
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

import numpy as np

from ..head.channels import FACE_CHANNELS, TONGUE_CHANNELS

CHANNELS: tuple[str, ...] = FACE_CHANNELS + TONGUE_CHANNELS


@dataclass(frozen=True)
class MapRow:
    """One term of a control's value: `gain` x the model channel `channel`."""

    channel: str
    control: str
    gain: float = 1.0


def _split_side(channel: str) -> tuple[str, str]:
    """('mouthSmile', 'Left') for mouthSmileLeft; ('mouthLeft', '') for the direction mouthLeft."""
    m = re.fullmatch(r"(.*[a-z].*[A-Z].*?)(Left|Right)", channel)
    return (m.group(1), m.group(2)) if m else (channel, "")


def _lr_name(channel: str) -> str:
    stem, side = _split_side(channel)
    return f"{stem}_{side[0]}" if side else channel


def normalized(name: str) -> str:
    """Case and separators dropped, a trailing L/R side spelled out: 'Mouth_Smile.L' -> 'mouthsmileleft'."""
    m = re.fullmatch(r"(.*?)[_.\- ]([LlRr])", name)
    if m:
        name = m.group(1) + ("left" if m.group(2) in "Ll" else "right")
    return re.sub(r"[_.\- ]", "", name).lower()


_AK = re.compile(r"AK_\d+_(.+)")

# The Oculus/Meta viseme set (Ready Player Me and many game avatars) and a small fixed linear map
# from the model's channels to it. Lips together (mouthClose + the presses, less the jaw) is PP;
# an open jaw without closure is aa; spread lips are E (jaw partly open) or I (jaw nearly shut);
# funnel and pucker are O and U; the lower lip rolled in is FF; tongue tip up is DD, tongue back up
# kk, tongue out TH. The gains were set on the bundled model's output for the sample line (at
# its /p b m/: mouthClose ~0.35, presses ~0.45, jaw ~0.18; at open vowels jaw 0.3-0.6, no closure)
# so that PP reaches ~0.8-1 on /p b m/ and stays near 0 on vowels. It is approximate: Fit to
# Character learns the character's own controls instead.
VISEMES: tuple[str, ...] = ("sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "I", "O", "U")
VISEME_ROWS: tuple[tuple[str, str, float], ...] = (
    ("PP", "mouthClose", 1.0), ("PP", "mouthPressLeft", 0.75), ("PP", "mouthPressRight", 0.75),
    ("PP", "jawOpen", -0.5),
    ("aa", "jawOpen", 1.5), ("aa", "mouthClose", -1.5),
    ("E", "mouthStretchLeft", 0.75), ("E", "mouthStretchRight", 0.75),
    ("E", "mouthSmileLeft", 0.5), ("E", "mouthSmileRight", 0.5),
    ("I", "mouthSmileLeft", 0.75), ("I", "mouthSmileRight", 0.75),
    ("I", "mouthStretchLeft", 0.75), ("I", "mouthStretchRight", 0.75), ("I", "jawOpen", -1.0),
    ("O", "mouthFunnel", 2.0), ("O", "mouthPucker", 0.5),
    ("U", "mouthPucker", 2.0), ("U", "mouthFunnel", 0.5),
    ("FF", "mouthRollLower", 1.5),
    ("DD", "tongueTipUp", 0.8),
    ("kk", "tongueBackUp", 1.5),
    ("TH", "tongueOut", 2.0),
)


def _one_to_one(names: Iterable[str], target_of) -> list[MapRow]:
    have = set(names)
    return [MapRow(c, target_of(c)) for c in CHANNELS if target_of(c) in have]


def _by_lookup(names: Iterable[str], key) -> list[MapRow]:
    """Rows for the channels whose normalized name equals key(name) for one of `names`."""
    found: dict[str, str] = {}
    for n in sorted(names):
        k = key(n)
        if k is not None:
            found.setdefault(k, n)
    return [MapRow(c, found[normalized(c)]) for c in CHANNELS if normalized(c) in found]


def _visemes(names: Iterable[str]) -> list[MapRow]:
    by_code = {n[len("viseme_"):].lower(): n for n in names if n.lower().startswith("viseme_")}
    return [MapRow(ch, by_code[v.lower()], g) for v, ch, g in VISEME_ROWS if v.lower() in by_code]


@dataclass(frozen=True)
class Convention:
    """A naming convention: its id, what the report calls it, and the rows it finds among names."""

    id: str
    label: str
    rows_for: object  # Callable[[Iterable[str]], list[MapRow]]


CONVENTIONS: tuple[Convention, ...] = (
    Convention("ARKIT", "ARKit names (mouthSmileLeft)", lambda names: _one_to_one(names, lambda c: c)),
    Convention("ARKIT_LR", "ARKit names with _L/_R sides (mouthSmile_L)", lambda names: _one_to_one(names, _lr_name)),
    Convention("LIVE_LINK", "Live Link Face names (MouthSmileLeft)",
               lambda names: _one_to_one(names, lambda c: c[0].upper() + c[1:])),
    Convention("AK_PREFIX", "AK_nn_ prefixed ARKit names (AK_37_mouthSmileLeft)",
               lambda names: _by_lookup(names, lambda n: normalized(m.group(1)) if (m := _AK.fullmatch(n)) else None)),
    Convention("VISEMES", "Oculus visemes (viseme_PP, viseme_aa, ...), by a fixed approximate map",
               _visemes),
)
BY_ID = {c.id: c for c in CONVENTIONS}


def detect(names: Iterable[str]) -> tuple[Convention, list[MapRow]]:
    """The convention that finds the most of its controls among `names` (the first on a tie), and its rows."""
    names = list(names)
    best, best_rows, best_n = CONVENTIONS[0], [], 0
    for conv in CONVENTIONS:
        rows = conv.rows_for(names)
        n = len({r.control for r in rows})
        if n > best_n:
            best, best_rows, best_n = conv, rows, n
    return best, best_rows


def check_rows(rows: Iterable[MapRow]) -> None:
    """ValueError naming the rows whose channel is not one of the model's."""
    bad = [f"row {i + 1} ('{r.channel}')" for i, r in enumerate(rows) if r.channel not in CHANNELS]
    if bad:
        raise ValueError(f"the name map names channels the model does not have: {', '.join(bad)}; "
                         f"the model's channels are {', '.join(CHANNELS)}")


def control_values(rows: Iterable[MapRow], values: Mapping[str, np.ndarray],
                   bounds: Mapping[str, tuple[float, float]] | None = None) -> dict[str, np.ndarray]:
    """Each control's curve: sum of gain x channel over its rows (rows whose channel `values` lacks
    are left out), clipped to bounds[control] where given."""
    out: dict[str, np.ndarray] = {}
    for r in rows:
        if r.channel in values:
            term = r.gain * np.asarray(values[r.channel], np.float32)
            out[r.control] = out[r.control] + term if r.control in out else term
    for control, (lo, hi) in (bounds or {}).items():
        if control in out:
            out[control] = np.clip(out[control], lo, hi)
    return out


def one_to_one(rows: Iterable[MapRow]) -> list[MapRow]:
    """The rows that alone make their control (so that a keyed control reads back as its channel)."""
    rows = list(rows)
    count: dict[str, int] = {}
    for r in rows:
        count[r.control] = count.get(r.control, 0) + 1
    return [r for r in rows if count[r.control] == 1 and r.gain != 0.0]
