"""A dialogue line's English text -> the words of pocketsphinx's dictionary -> their phones, force-aligned.

Game dialogue comes with its script, so the lip seals can follow the text instead of a recognizer's guess
(`lip_seals.seal_weights`). Numbers written in digits are spelled out; any other word the dictionary lacks
(a made-up name) is refused with the word named, because the aligner has no pronunciation for it.
bpy-free.
"""
from __future__ import annotations

import re
import unicodedata

import numpy as np

from .aligner import align_pocketsphinx, cmu_dictionary
from .audio import SAMPLE_RATE
from .phones import Segment

MAX_SECONDS = 300.0  # aligned in one piece, for a line, not a whole recording (287 s of speech took 31 CPU s
                     # and peaked at 2.2 GB)
ONES = ("zero one two three four five six seven eight nine ten eleven twelve thirteen fourteen fifteen sixteen "
        "seventeen eighteen nineteen").split()
TENS = "_ _ twenty thirty forty fifty sixty seventy eighty ninety".split()
SCALES = ((10 ** 9, "billion"), (10 ** 6, "million"), (1000, "thousand"), (100, "hundred"))


class TranscriptError(ValueError):
    """A transcript that cannot be used; the message says why and what to do."""


def spell_number(n: int) -> str:
    """A non-negative integer in words, as it is usually read ("two hundred forty five")."""
    if n < 20:
        return ONES[n]
    if n < 100:
        return TENS[n // 10] + ("" if n % 10 == 0 else " " + ONES[n % 10])
    for size, name in SCALES:
        if n >= size:
            rest = n % size
            return f"{spell_number(n // size)} {name}" + (f" {spell_number(rest)}" if rest else "")
    raise AssertionError(n)


def _spell_digits(text: str) -> str:
    """Digits as words: "1,500" -> "one thousand five hundred", "2.5" -> "two point five"."""
    def number(m: re.Match) -> str:
        whole, _, frac = m.group(0).replace(",", "").partition(".")
        words = spell_number(int(whole))
        return words + (" point " + " ".join(ONES[int(d)] for d in frac) if frac else "")
    return re.sub(r"\d{1,3}(?:,\d{3})+(?:\.\d+)?|\d+(?:\.\d+)?", lambda m: f" {number(m)} ", text)


# Latin letters NFKD does not take apart into a base letter and a mark
_UNSPLIT = str.maketrans({"ß": "ss", "æ": "ae", "œ": "oe", "ø": "o", "ł": "l", "đ": "d", "ð": "d", "þ": "th",
                          "ı": "i", "ŀ": "l"})


def fold(word: str) -> str:
    """A word's letters without accents ("café" -> "cafe", "Straße" -> "strasse"), lower case. Letters of
    other scripts are kept as they are: no English word is spelled with them."""
    parts = unicodedata.normalize("NFKD", word.lower().translate(_UNSPLIT))
    return "".join(c for c in parts if not unicodedata.combining(c))


def _tokens(text: str) -> list[str]:
    """The words of `text` as written (any script; apostrophes kept inside words; digits spelled out)."""
    text = _spell_digits(text.replace("\u2019", "'").replace("\u02bc", "'"))
    return [w.strip("'") for w in re.findall(r"(?:[^\W_]|')+", text) if w.strip("'")]


def spoken_words(text: str) -> list[str]:
    """The words of English text as the dictionary would spell them (lower case, accents folded:
    "café" is "cafe"; hyphens and punctuation split words; digits spelled out), whether or not the
    dictionary has them."""
    return [fold(w) for w in _tokens(text)]


def transcript_words(text: str) -> list[str]:
    """`spoken_words` of a transcript. Raises TranscriptError naming, as the user wrote them, the words the
    dictionary lacks, and saying so when the text does not look like English at all."""
    tokens = _tokens(text)
    if not tokens:
        raise TranscriptError("the transcript has no words: type the line's text, or clear it to seal from the audio")
    known = cmu_dictionary()
    words = [fold(w) for w in tokens]
    unknown = sorted({t.lower() for t, w in zip(tokens, words) if w not in known})
    if not unknown:
        return words
    shown = ", ".join(unknown[:12]) + (f" and {len(unknown) - 12} more" if len(unknown) > 12 else "")
    n_unknown = sum(w not in known for w in words)
    if n_unknown * 2 >= len(words) and len(words) >= 2:
        raise TranscriptError(f"the transcript does not look like English: {n_unknown} of its {len(words)} words "
                              f"are not in the English dictionary ({shown}). Transcripts seal English lines only: "
                              "clear it to seal this line from the audio, which works in any language")
    foreign = any(not w.isascii() for w in tokens)
    raise TranscriptError(f"transcript words not in the English dictionary: {shown}. Write them as they sound in "
                          "dictionary words, or clear the transcript" +
                          (". If the line is not in English: transcripts seal English lines only; clear it to seal "
                           "from the audio, which works in any language" if foreign else ""))


MAX_WORDS_PER_SECOND = 8.0  # fast speech is 4-6 words/s; more means the text is not this line's


def align_transcript(samples: np.ndarray, text: str) -> list[Segment]:
    """The phones of `text` force-aligned to 16 kHz mono speech, as (start_s, end_s, phone) in the project's
    names, pauses "pau". Raises TranscriptError when the text cannot be used or aligned to the audio."""
    words = transcript_words(text)
    seconds = len(samples) / SAMPLE_RATE
    if len(words) > MAX_WORDS_PER_SECOND * seconds + 4:
        raise TranscriptError(f"the transcript has {len(words)} words for {seconds:.1f} s of audio, more than anyone "
                              "says in that time: check that it is this line's text (or clear it)")
    if len(samples) > MAX_SECONDS * SAMPLE_RATE:
        raise TranscriptError(f"a transcript is aligned for a line of up to {MAX_SECONDS:.0f} s, and this audio "
                              f"is {len(samples) / SAMPLE_RATE:.0f} s: split it into lines, or clear the transcript")
    try:
        phones, _ = align_pocketsphinx(samples, " ".join(words))
    except RuntimeError as e:
        raise TranscriptError("the transcript could not be aligned to the audio: check that it is this line's "
                              "text") from e
    return phones
