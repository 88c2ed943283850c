"""Real English speech for the corpus's silver tier: the voice acting of Flight of the Amazon Queen
(Debian's flight-of-the-amazon-queen: ScummVM's data file queen.1c), phone-labelled by pocketsphinx.

    python -m voice2face.core.corpus.acted_english --cache DIR --minutes M

What queen.1c holds (checked against the file and ScummVM's engines/queen):

- "QTBL", a 5-byte version ("CEM10"), a big-endian u32 compression type (1: MP3) and u16 entry count,
  then per entry a 12-byte NUL-padded name, a u8 bundle, a big-endian u32 absolute offset and a u32
  size. The entries' data follow the table back to back, up to the end of the file.
- The 6,745 `*.SB` entries are the sounds: MP3 (MPEG 2.5 layer III, 11,025 Hz mono) from their first
  byte (the compressed release dropped the header of the CD's .SB files), 4.62 h in all.
- Who speaks is in the name (ScummVM talk.cpp, logic.cpp, cutaway.cpp):
  `TTHHHHRS.SB` is a dialogue line: talk file TT (decimal), sentence HHHH (hex; SSSS: Joe's opening
  line on a first visit, XXXX: the greetings on a later one), R = P for the person Joe talks to or J
  for Joe, S the part of the sentence (hex). The talk file (.DOG) holds TT in its header and is named
  for the person: AND1.DOG is Anderson, SPARKY1.DOG to SPARKY8.DOG are Sparky. `JOEnnnnS.SB` are
  Joe's responses (nnnn up to 40) and object descriptions.
  `Cxxx_nnS.SB` are cutaway scenes, whose speaker is a per-object field of the .CUT script and not
  in the name: left out (77.5 min), as is everything else (room sound effects such as 3SSSSSSS.SB).
  That leaves 4,548 lines, 194 min, with a known speaker.
- Speaker is the character: "queen-joe" for J and JOE lines, else "queen-" and the .DOG name without
  its digits (a character has several talk files), 30 in all. Where one name covers two people
  (MAN1/MAN2, ZOMBIE1/ZOMBIE2 may) their voices merge, which keeps a held-out speaker held out; one
  character under two names, or an actor voicing several characters, would leak and is not visible
  in the data. Some lines are not English (APE's and DOG's grunts, CHIEF4's and WITCH4's pygmy).

Labels: each line's subtitle (`subtitles`: the .DOG files' sentences for dialogue, QUEEN2.JAS for
JOE lines), turned into CMU-dictionary words and force-aligned by pocketsphinx. Recognition is no
substitute: pocketsphinx's en-us language model misheard most words of these band-limited cartoon
voices (word error rate 0.92 against the subtitles of 96 dialogue lines; its hypothesis' alignment
found 0.33 of the subtitles' /p b m/), and a misheard word becomes plausible-looking wrong phones.
Lines whose subtitle has a word outside the dictionary (names such as Floda, the pygmy and ape
languages, spelled-out grunts: 7% of lines), a number or a bracketed sound (<gulp>) are skipped and
counted; so is the one line without a subtitle. Labels are cached per entry as small JSON files:
aligning costs about 0.05 CPU s per audio second (recognizing cost 0.55), decoding 0.0004. bpy-free.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import logging
import os
import re
import struct
import time
from collections import Counter, defaultdict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..runtime import audio
from ..runtime.aligner import ALIGN_SILPROB, align_pocketsphinx, cmu_dictionary
from ..runtime.files import write_atomic
from .real_clip import RealClip, take_turns

QUEEN_1C = Path("/usr/share/scummvm/flight-of-the-amazon-queen/queen.1c")
SR = audio.SAMPLE_RATE
MIN_S, MAX_S = 0.8, 12.0           # under 0.8 s: single words ("No.", "Who?"); no voiced line is over 12 s
SPEECH_DBFS = -40.0                # a 10 ms frame louder than this (RMS) counts as sound
MIN_SOUND_S = 0.3                  # clips with less of it are near-silent (a guard: the game's lines are
                                   # normalized near 0 dBFS, and none of 0.8 s or more has so little)
LABELLER = {"transcript": "subtitles", "aligner": "pocketsphinx en-us", "silprob": ALIGN_SILPROB,
            "format": 2}       # cache key (format 1: recognized words)

_HEADER = struct.Struct(">4s5sIH")
_ENTRY = struct.Struct(">12sBII")
_DIALOGUE = re.compile(r"(\d\d)([0-9A-F]{4}|SSSS|XXXX)([PJ])[0-9A-F]\.SB")

_RESOURCE_HEADER = 20             # a .DOG or .JAS entry's header, before its data
# .DOG talk files (ScummVM talk.cpp): the talk data follow the resource header, their offsets counted
# from there. Strings are a u8 length and Latin-1 text; the next field starts at the next
# multiple of 2 (4 inside sentence tables) after the text, right after the length byte if it is 0.
_TALK = struct.Struct(">5h12x3H")  # levels (negative: no quitting), unique key, talk key (TT of the
                                   # voice names), Joe's and the person's sentence counts, game-state
                                   # tests, offsets of the person's sentences, cutaway, later greetings
_TREE_AT, _TREE_LEVEL = 32, 96     # the dialogue tree, 96 bytes a level; Joe's sentences follow it
_SENTENCE = struct.Struct(">2xh")  # a sentence table entry: 2 unused bytes, the id, then the string
_COMMAND = re.compile(r"\*(?:XY.{11}|..)", re.S)  # a speech command ends a part: *FL, *03, *XY00(237,112)
_NO_SENTENCE = "0"                 # what the files hold where a sentence is absent
# QUEEN.JAS's data start with its counts: rooms, object names, objects, object
# descriptions. QUEEN2.JAS is text, a CRLF line per string: object descriptions, object names, room
# names, 12 verbs, Joe's _JOE_RESPONSES general responses, then others.
_JAS_COUNTS = struct.Struct(">4H")
_JAS_VERBS = 12
_JOE_RESPONSES = 40                # ScummVM's JOE_RESPONSE_MAX: JOEnnnn is response n up to it, else
                                   # object description n - _JOE_RESPONSES
_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Entry:
    """One file inside queen.1c."""

    name: str
    offset: int   # from the start of queen.1c
    size: int


def read_table(path: Path = QUEEN_1C) -> list[Entry]:
    """The entries of a queen.1c resource table, checked to lie inside the file."""
    with open(path, "rb") as f:
        head = f.read(_HEADER.size)
        if len(head) < _HEADER.size or head[:4] != b"QTBL":
            raise ValueError(f"{path} is not a Flight of the Amazon Queen data file (no QTBL tag)")
        count = _HEADER.unpack(head)[3]
        table = f.read(count * _ENTRY.size)
        file_size = os.fstat(f.fileno()).st_size
    if len(table) < count * _ENTRY.size:
        raise ValueError(f"{path} is truncated: its table of {count} entries ends early")
    entries = [Entry(raw.rstrip(b"\0").decode("ascii"), offset, size)
               for raw, _bundle, offset, size in _ENTRY.iter_unpack(table)]
    if any(e.offset + e.size > file_size for e in entries):
        raise ValueError(f"{path} is truncated or damaged: its table lists data past the end of the file")
    return entries


def read_entry(path: Path, entry: Entry) -> bytes:
    """One entry's bytes."""
    with open(path, "rb") as f:
        f.seek(entry.offset)
        return f.read(entry.size)


def decode_sb(data: bytes, source: str = "queen sound") -> np.ndarray:
    """A .SB entry (plain MP3) as float32 mono 16 kHz, the way every other sound is read."""
    return audio.decode_bytes(data, source)


def speakers(path: Path = QUEEN_1C, entries: list[Entry] | None = None) -> dict[str, str]:
    """SB entry name -> speaker ("queen-joe", "queen-sparky", ...) for the lines whose name tells."""
    entries = read_table(path) if entries is None else entries
    talk: dict[int, str] = {}
    with open(path, "rb") as f:
        for e in entries:
            if e.name.endswith(".DOG") and e.size >= _RESOURCE_HEADER + _TALK.size:
                f.seek(e.offset + _RESOURCE_HEADER)
                key = _TALK.unpack(f.read(_TALK.size))[2]
                talk[key] = "queen-" + re.sub(r"\d+$", "", e.name[:-4]).lower()
    out = {}
    for e in entries:
        m = _DIALOGUE.fullmatch(e.name)
        if (e.name.startswith("JOE") and e.name.endswith(".SB")) or (m and m[3] == "J"):
            out[e.name] = "queen-joe"
        elif m and int(m[1]) in talk:
            out[e.name] = talk[int(m[1])]
    return out


def _string(data: bytes, at: int, align: int = 2) -> tuple[str, int]:
    """The string at `at` and where the next field starts."""
    if at >= len(data) or at + 1 + data[at] > len(data):
        raise ValueError(f"string at {at} runs past the end ({len(data)} bytes)")
    n = data[at]
    text = data[at + 1: at + 1 + n].decode("latin-1")
    return text, (at + 1 + n + align - 1) // align * align if n else at + 1


def _sentences(data: bytes, at: int, count: int) -> list[tuple[int, str]]:
    """A sentence table's (id, sentence) entries."""
    out = []
    for _ in range(count):
        (sid,) = _SENTENCE.unpack_from(data, at)
        text, at = _string(data, at + _SENTENCE.size, align=4)
        out.append((sid, text))
    return out


def _parts(prefix: str, sentence: str) -> dict[str, str]:
    """SB name -> text of each spoken part of a sentence: the game plays `prefix` + the part's number
    (hex, from 1) for the text before each speech command and after the last, text or none."""
    if sentence == _NO_SENTENCE:
        return {}
    pieces = _COMMAND.split(sentence)
    if pieces[-1] == "":  # a sentence ending in a command has no part after it
        pieces.pop()
    return {f"{prefix}{i:X}.SB": t.strip() for i, t in enumerate(pieces, 1) if t.strip()}


def _dog_subtitles(data: bytes) -> dict[str, str]:
    """SB name -> text of the lines of one talk file (without its resource header): the person's
    sentences, Joe's (the first of them his opening line, voiced as TTSSSSJ), and at the third offset
    the greetings of a later visit, the person's then Joe's, voiced as TTXXXXP and TTXXXXJ."""
    levels, _unique, key, joe_count, person_count, person_at, _cutaway, again_at = _TALK.unpack_from(data)
    if joe_count < 0 or person_count < 0:
        raise ValueError(f"negative sentence counts {joe_count}, {person_count}")
    out: dict[str, str] = {}
    for sid, text in _sentences(data, person_at, person_count):
        out.update(_parts(f"{key:02d}{sid:04X}P", text))
    for i, (sid, text) in enumerate(_sentences(data, _TREE_AT + abs(levels) * _TREE_LEVEL, joe_count)):
        if i > 0:
            out.update(_parts(f"{key:02d}{sid:04X}J", text))
        elif sid == 0:  # the first is the opening line, its id field a "has none" flag
            out.update(_parts(f"{key:02d}SSSSJ", text))
    person_again, at = _string(data, again_at)
    joe_again, _ = _string(data, at)
    out.update(_parts(f"{key:02d}XXXXP", person_again))
    out.update(_parts(f"{key:02d}XXXXJ", joe_again))
    return out


def _joe_subtitles(jas: bytes, jas2: bytes) -> dict[str, str]:
    """SB name -> text of the JOEnnnnS lines, from QUEEN.JAS's counts (without its resource header)
    and QUEEN2.JAS's strings."""
    rooms, names, _objects, descriptions = _JAS_COUNTS.unpack_from(jas)
    strings = jas2.decode("latin-1").split("\r\n")
    responses_at = descriptions + names + rooms + _JAS_VERBS
    if len(strings) < responses_at + _JOE_RESPONSES:
        raise ValueError(f"{len(strings)} strings, fewer than the {responses_at + _JOE_RESPONSES} its counts promise")
    out: dict[str, str] = {}
    for n in range(1, _JOE_RESPONSES + descriptions + 1):
        text = strings[responses_at + n - 1] if n <= _JOE_RESPONSES else strings[n - _JOE_RESPONSES - 1]
        out.update(_parts(f"JOE{n:04d}", text))
    return out


def subtitles(path: Path = QUEEN_1C, entries: list[Entry] | None = None) -> dict[str, str]:
    """SB entry name -> the subtitle of its voice line, for the lines that have one: the .DOG talk
    files' sentences (every dialogue line but one, opening and later-visit greetings included) and
    QUEEN2.JAS (every JOE line). Lines are parts of a sentence, as the game splits it at its speech
    commands; the text is as displayed. A damaged talk file or JAS pair is skipped, with a warning."""
    entries = read_table(path) if entries is None else entries
    by_name = {e.name: e for e in entries}
    out: dict[str, str] = {}
    damaged = []
    for e in entries:
        if e.name.endswith(".DOG"):
            try:
                out.update(_dog_subtitles(read_entry(path, e)[_RESOURCE_HEADER:]))
            except (ValueError, struct.error):
                damaged.append(e.name)
    if "QUEEN.JAS" in by_name and "QUEEN2.JAS" in by_name:
        try:
            out.update(_joe_subtitles(read_entry(path, by_name["QUEEN.JAS"])[_RESOURCE_HEADER:],
                                      read_entry(path, by_name["QUEEN2.JAS"])))
        except (ValueError, struct.error):
            damaged.append("QUEEN.JAS/QUEEN2.JAS")
    else:
        damaged.append("QUEEN.JAS/QUEEN2.JAS (missing)")
    if damaged:
        _log.warning("queen: %d damaged text files skipped, their lines have no subtitle: %s",
                    len(damaged), ", ".join(damaged))
    return {name: text for name, text in out.items() if name in by_name}


def dictionary_words(subtitle: str) -> tuple[list[str], str | None]:
    """The words of a subtitle as `align_pocketsphinx` takes them (lower case, punctuation gone but
    in-word apostrophes kept, hyphens and dots split words: "Mary-Lou", "C.I.A."), and the reason
    the line cannot be aligned, or None: a word outside the dictionary, a number (rare: years and
    codes, not worth spelling out), a bracketed sound ("<gulp>") or no words at all."""
    if "<" in subtitle:
        return [], "bracketed sound in the subtitle"
    vocabulary = cmu_dictionary()
    words = []
    for token in re.findall(r"[a-z0-9']+", subtitle.lower().replace("\u2019", "'")):
        if token not in vocabulary:
            token = token.strip("'")  # quotation marks ('cause is a word, 'Hello' is not)
        if token:
            words.append(token)
    if any(c.isdigit() for w in words for c in w):
        return words, "number in the subtitle"
    if not words:
        return words, "no words in the subtitle"
    if any(w not in vocabulary for w in words):
        return words, "word not in the dictionary"
    return words, None


def _order(who: dict[str, str]) -> list[str]:
    """Entry names taking each speaker in turn, each speaker's lines in a fixed pseudo-random order
    (by hash of the name: spread over rooms and scenes, unlike name order)."""
    by_speaker: dict[str, list[str]] = defaultdict(list)
    for name in sorted(who, key=lambda n: hashlib.sha1(n.encode()).digest()):
        by_speaker[who[name]].append(name)
    return take_turns([by_speaker[s] for s in sorted(by_speaker)])


def _sound_seconds(samples: np.ndarray) -> float:
    """Seconds of 10 ms frames above SPEECH_DBFS."""
    hop = SR // 100
    frames = samples[: len(samples) // hop * hop].reshape(-1, hop)
    rms = np.sqrt(np.mean(frames.astype(np.float64) ** 2, axis=1))
    return float(np.sum(rms > 10 ** (SPEECH_DBFS / 20))) / 100


def _label(samples: np.ndarray, said: str) -> dict:
    """Force-align the words `said`; the failure reason instead where that fails."""
    try:
        phones, words = align_pocketsphinx(samples, said)
    except RuntimeError:
        return {"error": "alignment failed"}
    if all(p == "pau" for _, _, p in phones):
        return {"error": "only pauses aligned"}
    return {"phones": phones, "words": words}


def _cached_label(cache: Path, name: str, samples: np.ndarray, said: str) -> tuple[dict, float | None]:
    """The label of entry `name` (saying the words `said`) from cache or, made now and cached, with
    its CPU seconds. A cached label of other words or by another labeller is made again."""
    path = cache / f"{name}.json"
    if path.is_file():
        doc = json.loads(path.read_text())
        if doc.get("labeller") == LABELLER and doc.get("said") == said:
            return doc, None
    t = time.process_time()
    doc = {"labeller": LABELLER, "said": said, **_label(samples, said)}
    cpu = time.process_time() - t
    write_atomic(path, json.dumps(doc).encode())
    return doc, cpu


def labelled_clips(
    cache: Path, minutes: float, log: Callable[[str], None] = print, path: Path = QUEEN_1C,
    keep: Callable[[str], bool] | None = None,
) -> list[RealClip]:
    """Clips of voiced lines with known speakers, `minutes` of audio (or all there is), phone-labelled
    from their subtitles; a clip's text is its subtitle.

    Speakers are taken in turn, so every character is in even at small sizes; lines whose subtitle
    cannot be aligned (see `dictionary_words`), lines under MIN_S or over MAX_S, near-silent ones and
    ones pocketsphinx fails to align are skipped and counted. `keep`, if given, picks the speakers
    (e.g. the held-out ones, for evaluation): the others' lines are not considered at all, neither
    decoded nor counted. The same cache, minutes and speakers give the same clips.
    """
    cache.mkdir(parents=True, exist_ok=True)
    entries = read_table(path)
    by_name = {e.name: e for e in entries}
    who = speakers(path, entries)
    text = subtitles(path, entries)
    skipped: Counter[str] = Counter()
    clips: list[RealClip] = []
    total = labelled_s = label_cpu = decode_cpu = decoded_s = 0.0
    for name in (n for n in _order(who) if keep is None or keep(who[n])):
        if total >= minutes * 60:
            break
        if name not in text:
            skipped["no subtitle"] += 1
            continue
        words, problem = dictionary_words(text[name])
        if problem:
            skipped[problem] += 1
            continue
        t = time.process_time()
        try:
            samples = decode_sb(read_entry(path, by_name[name]), f"queen:{name}")
        except audio.AudioError:
            skipped["undecodable or silent"] += 1
            continue
        decode_cpu += time.process_time() - t
        dur = len(samples) / SR
        decoded_s += dur
        if not MIN_S <= dur <= MAX_S:
            skipped[f"under {MIN_S} s or over {MAX_S} s"] += 1
            continue
        if _sound_seconds(samples) < MIN_SOUND_S:
            skipped["near-silent"] += 1
            continue
        doc, cpu = _cached_label(cache, name, samples, " ".join(words))
        if cpu is not None:
            label_cpu += cpu
            labelled_s += dur
        if "error" in doc:
            skipped[doc["error"]] += 1
            continue
        segments = [(float(s), float(e), str(p)) for s, e, p in doc["phones"]]
        clips.append(RealClip(f"queen-{name[:-3].lower()}", who[name], "en", f"queen:{name}", samples,
                              segments, text[name]))
        total += dur
    rtf = f"{label_cpu / labelled_s:.2f}" if labelled_s else "n/a"
    log(f"queen: {total / 60:.1f} min in {len(clips)} clips from {len({c.speaker for c in clips})} speakers; "
        f"skipped {sum(skipped.values())}: " + (", ".join(f"{n} {r}" for r, n in skipped.most_common()) or "none"))
    log(f"queen: labelled {labelled_s / 60:.1f} min now ({label_cpu:.0f} CPU s: {rtf} CPU s per audio s), "
        f"the rest from {cache}; decoding {decode_cpu / max(decoded_s, 1e-9):.4f} CPU s per audio s")
    return clips


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True, help="folder for the per-line label JSON files")
    ap.add_argument("--minutes", type=float, required=True, help="minutes of labelled audio to gather")
    ap.add_argument("--data", type=Path, default=QUEEN_1C, help="queen.1c")
    args = ap.parse_args(argv)
    clips = labelled_clips(args.cache, args.minutes, path=args.data)
    per_speaker = Counter(c.speaker for c in clips)
    print(f"{sum(len(c.samples) for c in clips) / SR / 60:.1f} min, {len(clips)} clips, {len(per_speaker)} speakers: "
          + ", ".join(f"{s} {n}" for s, n in sorted(per_speaker.items())))


if __name__ == "__main__":
    main()
