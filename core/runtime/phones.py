"""Phone names as the project writes them (festival/flite ARPAbet-like, lower case), and silence.

The aligner, the lip seals and the corpus all name phones this way; what each phone asks of the
template rig (its viseme) is corpus knowledge and lives in `corpus/visemes.py`.
"""
from __future__ import annotations

import logging
from collections import Counter

log = logging.getLogger(__name__)

SILENCE = frozenset({"pau", "h#", "sil", "#", "sp", "spn", ""})
BILABIALS = frozenset({"p", "b", "m"})
LABIODENTALS = frozenset({"f", "v"})
NEUTRAL_PHONE = "ax"  # stands in for phones the table does not know
PHONE_NAMES = frozenset(
    "aa ae ah ao aw ax ay eh er ey ih iy ow oy uh uw p b m f v w th dh t d n l s z sh zh ch jh y r k g ng hh".split())
# common aliases from other phone sets (TIMIT/CMU/festival variants)
ALIASES = {"ah0": "ax", "axr": "er", "ix": "ih", "ux": "uw", "el": "l", "em": "m", "en": "n", "nx": "n",
           "dx": "d", "q": "t", "hv": "hh", "ax-h": "ax"}

Segment = tuple[float, float, str]  # a timed phone: start s, end s, name
unknown_phones: Counter[str] = Counter()


def is_silence(phone: str) -> bool:
    """Pauses and utterance-boundary markers: the face rests during these."""
    return phone.lower() in SILENCE


def normalize(phone: str) -> str:
    """Lower-case, strip stress digits, resolve aliases; unknown phones become NEUTRAL_PHONE (counted)."""
    p = phone.strip().lower()
    if p in SILENCE:
        return "pau"
    p = ALIASES.get(p, p.rstrip("012"))
    p = ALIASES.get(p, p)
    if p not in PHONE_NAMES:
        if not unknown_phones[p]:
            log.warning("unknown phone %r mapped to %r", phone, NEUTRAL_PHONE)
        unknown_phones[p] += 1
        return NEUTRAL_PHONE
    return p
