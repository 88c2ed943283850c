"""Phone set, viseme targets and dominance parameters for the template rig.

Phones use festival/flite ARPAbet-like lower-case names. Each phone carries a face target, a tongue
target (both dicts of rig channel values in [0, 1]) and Cohen–Massaro dominance parameters that
the coarticulation model in `coarticulation.py` blends. Silence is the rest pose: all zeros.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..head.channels import FACE_CHANNELS, TONGUE_CHANNELS
from ..runtime.phones import PHONE_NAMES, normalize

# channels a lip-constrained phone forces in its hold window, so closure is reached whatever the
# neighbours and the style say. Not the jaw for /p b m/: the seal is made relative to the jaw
# (head.template_head.seal_to_mouth_close), so the jaw may move smoothly through the closure.
BILABIAL_KEYS = (
    "mouthClose", "mouthPressLeft", "mouthPressRight", "mouthFunnel",
    "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft", "mouthUpperUpRight",
    "mouthRollLower", "mouthRollUpper",
)
LABIODENTAL_KEYS = ("jawOpen", "mouthClose", "mouthRollLower", "mouthUpperUpLeft", "mouthUpperUpRight")

_SIDED = ("mouthSmile", "mouthStretch", "mouthPress", "mouthLowerDown", "mouthUpperUp", "mouthFrown")


@dataclass(frozen=True)
class PhoneSpec:
    """What one phone asks of the rig and how strongly it insists (dominance per channel group)."""

    face: dict[str, float]
    tongue: dict[str, float] = field(default_factory=dict)
    dom_jaw: float = 0.6
    dom_lips: float = 0.5
    dom_tongue: float = 0.4
    rate: float = 18.0  # 1/s: how fast dominance decays away from the phone's core
    keys: tuple[str, ...] = ()  # face channels forced to target during the phone (lip constraints)


def _face(**kw: float) -> dict[str, float]:
    """Expand sided names (mouthSmile=0.2 -> Left and Right) into a full-name dict."""
    out: dict[str, float] = {}
    for name, value in kw.items():
        if name in _SIDED:
            out[name + "Left"] = out[name + "Right"] = value
        else:
            out[name] = value
    bad = set(out) - set(FACE_CHANNELS)
    assert not bad, bad
    return out


def _vowel(face: dict[str, float], tongue: dict[str, float] | None = None) -> PhoneSpec:
    return PhoneSpec(face, tongue or {}, dom_jaw=0.6, dom_lips=0.5, dom_tongue=0.25, rate=18.0)


def _lingual(face: dict[str, float], tongue: dict[str, float], jaw: float = 0.5, lips: float = 0.2) -> PhoneSpec:
    """Tongue consonants: the tongue insists, the lips mostly follow the neighbouring vowels."""
    return PhoneSpec(face, tongue, dom_jaw=jaw, dom_lips=lips, dom_tongue=1.0, rate=30.0)


def _bilabial(press: float) -> PhoneSpec:
    return PhoneSpec(_face(jawOpen=0.1, mouthClose=1.0, mouthPress=press), {}, dom_jaw=0.9,
                     dom_lips=1.0, dom_tongue=0.1, rate=40.0, keys=BILABIAL_KEYS)


_LABIODENTAL = PhoneSpec(_face(jawOpen=0.12, mouthRollLower=0.65, mouthUpperUp=0.2, mouthShrugUpper=0.1),
                         {}, dom_jaw=0.8, dom_lips=1.0, dom_tongue=0.1, rate=40.0, keys=LABIODENTAL_KEYS)

PHONES: dict[str, PhoneSpec] = {
    # vowels
    "aa": _vowel(_face(jawOpen=0.55, mouthLowerDown=0.3, mouthUpperUp=0.1, mouthStretch=0.05)),
    "ae": _vowel(_face(jawOpen=0.45, mouthStretch=0.25, mouthSmile=0.1, mouthLowerDown=0.25, mouthUpperUp=0.15),
                 {"tongueWide": 0.2}),
    "ah": _vowel(_face(jawOpen=0.4, mouthLowerDown=0.2)),
    "ao": _vowel(_face(jawOpen=0.45, mouthFunnel=0.35, mouthPucker=0.1, mouthLowerDown=0.2)),
    "aw": _vowel(_face(jawOpen=0.45, mouthFunnel=0.3, mouthPucker=0.2, mouthLowerDown=0.15), {"tongueBackUp": 0.2}),
    "ax": _vowel(_face(jawOpen=0.25, mouthLowerDown=0.1)),
    "ay": _vowel(_face(jawOpen=0.45, mouthStretch=0.2, mouthSmile=0.1, mouthLowerDown=0.15), {"tongueBodyUp": 0.2}),
    "eh": _vowel(_face(jawOpen=0.35, mouthStretch=0.25, mouthLowerDown=0.2, mouthUpperUp=0.1),
                 {"tongueBodyUp": 0.3, "tongueWide": 0.2}),
    "er": _vowel(_face(jawOpen=0.25, mouthFunnel=0.35, mouthPucker=0.2, mouthShrugUpper=0.1),
                 {"tongueBodyUp": 0.3, "tongueTipUp": 0.2}),
    "ey": _vowel(_face(jawOpen=0.3, mouthStretch=0.3, mouthSmile=0.2), {"tongueBodyUp": 0.4, "tongueWide": 0.3}),
    "ih": _vowel(_face(jawOpen=0.22, mouthStretch=0.3, mouthSmile=0.2), {"tongueBodyUp": 0.45, "tongueWide": 0.4}),
    "iy": _vowel(_face(jawOpen=0.15, mouthStretch=0.45, mouthSmile=0.35, mouthUpperUp=0.1),
                 {"tongueBodyUp": 0.6, "tongueWide": 0.5}),
    "ow": _vowel(_face(jawOpen=0.35, mouthFunnel=0.5, mouthPucker=0.35), {"tongueBackUp": 0.3}),
    "oy": _vowel(_face(jawOpen=0.35, mouthFunnel=0.4, mouthPucker=0.3), {"tongueBackUp": 0.2, "tongueBodyUp": 0.2}),
    "uh": _vowel(_face(jawOpen=0.2, mouthFunnel=0.35, mouthPucker=0.35), {"tongueBackUp": 0.4}),
    "uw": _vowel(_face(jawOpen=0.12, mouthFunnel=0.35, mouthPucker=0.75), {"tongueBackUp": 0.6}),
    # lip consonants
    "p": _bilabial(0.45),
    "b": _bilabial(0.4),
    "m": _bilabial(0.3),
    "f": _LABIODENTAL,
    "v": _LABIODENTAL,
    "w": PhoneSpec(_face(jawOpen=0.1, mouthPucker=0.8, mouthFunnel=0.3), {"tongueBackUp": 0.4},
                   dom_jaw=0.6, dom_lips=0.9, dom_tongue=0.4, rate=30.0),
    # tongue consonants
    "th": _lingual(_face(jawOpen=0.15, mouthLowerDown=0.1), {"tongueOut": 0.6, "tongueTipUp": 0.2}),
    "dh": _lingual(_face(jawOpen=0.15, mouthLowerDown=0.1), {"tongueOut": 0.5, "tongueTipUp": 0.2}),
    "t": _lingual(_face(jawOpen=0.15), {"tongueTipUp": 0.9}),
    "d": _lingual(_face(jawOpen=0.15), {"tongueTipUp": 0.9}),
    "n": _lingual(_face(jawOpen=0.15), {"tongueTipUp": 0.85}),
    "l": _lingual(_face(jawOpen=0.2), {"tongueTipUp": 0.8}),
    "s": _lingual(_face(jawOpen=0.08, mouthStretch=0.25, mouthSmile=0.1),
                  {"tongueTipUp": 0.6, "tongueBodyUp": 0.3}, jaw=0.7, lips=0.4),
    "z": _lingual(_face(jawOpen=0.08, mouthStretch=0.2, mouthSmile=0.1),
                  {"tongueTipUp": 0.6, "tongueBodyUp": 0.3}, jaw=0.7, lips=0.4),
    "sh": _lingual(_face(jawOpen=0.1, mouthFunnel=0.5, mouthPucker=0.25, mouthUpperUp=0.2, mouthLowerDown=0.2),
                   {"tongueBodyUp": 0.7, "tongueTipUp": 0.3}, jaw=0.7, lips=0.8),
    "zh": _lingual(_face(jawOpen=0.1, mouthFunnel=0.5, mouthPucker=0.25, mouthUpperUp=0.2, mouthLowerDown=0.2),
                   {"tongueBodyUp": 0.7, "tongueTipUp": 0.3}, jaw=0.7, lips=0.8),
    "ch": _lingual(_face(jawOpen=0.1, mouthFunnel=0.45, mouthPucker=0.25, mouthUpperUp=0.15),
                   {"tongueBodyUp": 0.7, "tongueTipUp": 0.5}, jaw=0.7, lips=0.8),
    "jh": _lingual(_face(jawOpen=0.1, mouthFunnel=0.45, mouthPucker=0.25, mouthUpperUp=0.15),
                   {"tongueBodyUp": 0.7, "tongueTipUp": 0.5}, jaw=0.7, lips=0.8),
    "y": _lingual(_face(jawOpen=0.12, mouthStretch=0.2, mouthSmile=0.15),
                  {"tongueBodyUp": 0.8, "tongueWide": 0.3}, lips=0.4),
    "r": _lingual(_face(jawOpen=0.15, mouthFunnel=0.3, mouthPucker=0.3),
                  {"tongueTipUp": 0.35, "tongueBodyUp": 0.3}, lips=0.6),
    "k": _lingual(_face(jawOpen=0.2), {"tongueBackUp": 0.9}),
    "g": _lingual(_face(jawOpen=0.2), {"tongueBackUp": 0.9}),
    "ng": _lingual(_face(jawOpen=0.2), {"tongueBackUp": 0.9}),
    "hh": PhoneSpec(_face(jawOpen=0.3), {}, dom_jaw=0.1, dom_lips=0.1, dom_tongue=0.1, rate=15.0),
}
SILENCE_SPEC = PhoneSpec({}, {}, dom_jaw=0.8, dom_lips=0.8, dom_tongue=0.8, rate=20.0)
def spec(phone: str) -> PhoneSpec:
    """The PhoneSpec of any phone name (silence and unknowns included)."""
    p = normalize(phone)
    return SILENCE_SPEC if p == "pau" else PHONES[p]


def face_vector(targets: dict[str, float]) -> np.ndarray:
    """A channel dict as a (len(FACE_CHANNELS),) vector; missing channels are 0 (rest)."""
    return np.array([targets.get(c, 0.0) for c in FACE_CHANNELS], dtype=np.float64)


def tongue_vector(targets: dict[str, float]) -> np.ndarray:
    """A channel dict as a (len(TONGUE_CHANNELS),) vector; missing channels are 0 (rest)."""
    return np.array([targets.get(c, 0.0) for c in TONGUE_CHANNELS], dtype=np.float64)


assert set(PHONES) == PHONE_NAMES, set(PHONES) ^ PHONE_NAMES
