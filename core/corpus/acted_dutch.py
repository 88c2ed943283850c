"""Real Dutch speech for the corpus's silver tier: the Dutch dub of Fish Fillets NG (Debian's
fillets-ng-data-nl), phone-labelled by aligning espeak-ng's reading of the subtitle (DTW).

    python -m voice2face.core.corpus.acted_dutch --cache DIR --minutes M [--check N]

What the package holds (checked against the installed files and the game's level_dialog.lua):

- Sound: sound/<level>/nl/<id>.ogg (22.05 kHz stereo), and the shared jokes in
  sound/share/{borejokes,blackjokes,border}/nl/. 1,616 files, 96 min. The game looks a line's sound
  up as <sound folder>/<lang>/<dialog id>.ogg, so ids are unique per folder only (17 repeat across
  levels: the uid carries the folder).
- Text: script/<level>/dialogs_nl.lua (and demo_dialogs_nl.lua; the shared ones are
  script/share/<kind>_dialogs_nl.lua), each line `dialogId("<id>", "<font>", "<English>")` then its
  `dialogStr("<Dutch>")`. 1,980 ids have Dutch text; one ogg (bar_v_fotka) has none.
- Speaker: the id's middle token is only sometimes a role ("m" small fish, "v" big fish, but "0".."8"
  in random remarks, and some ids have none), while the font is the character's subtitle colour and
  always says who speaks: it is the key (font_small -> "small_fish", font_big -> "big_fish"). Only
  the two fish have Dutch audio; the side characters (parrot, robodog, vikings, ...) have text only.

Labels: espeak-ng reads the Dutch text (voice nl, rate 175) through the corpus's worker
(`corpus.synthesize_espeak`: exact phone starts, stop closures moved onto the stops, pauses around).
The dub has a long underwater echo (RT60 ~1.6-1.9 s from the decay of the clips' tails; wet level
matched to the tails' level), so the synthesis gets a matching echo (`augment.reverb`) over 1 s of
added tail: without it the last phone swallows the recording's echo tail. MFCCs of log-mel spectra
floored 50 dB under each signal's peak (silence, room noise and faint echo then look alike on both
sides) every 10 ms are aligned by `librosa.sequence.dtw`, with a small cost on non-diagonal steps so
that one frame does not absorb a run where two paths cost nearly the same, and each synthetic phone
start is carried through the warping path onto the recording. Those choices were measured with
`check_labeller` (--check N: another espeak-ng voice plays the recording, so the truth is known,
clean or in the dub's conditions) and, on the dub itself, by whether /s z/ centres fall on
high-frequency frames and vowel centres do not. The recordings start on their first sound, so a
clip gets `corpus.ensure_lead`'s leading pause; a line whose labelled speech is under a third or
over three times the synthetic one (audio that does not say the subtitle) is left out.

The Czech dub (fillets-ng-data-cs) is reserved for independent evaluation: nothing here reads it.
"""
from __future__ import annotations

import argparse
import json
import re
import tempfile
import time
import zlib
from collections import Counter, defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf

from ..runtime import audio
from ..runtime.files import write_atomic
from . import augment as aug
from . import build as corpus
from .coarticulation import Style
from .real_clip import RealClip, Segment, take_turns

ROOT = Path("/usr/share/games/fillets-ng")
LANG = "nl"
SR = audio.SAMPLE_RATE
MIN_S, MAX_S = 0.6, 15.0
HOP = SR // 100            # 10 ms
TOP_DB = 50.0              # log-mel floor under the signal's peak
N_MFCC = 13
ECHO = (1.6, -8.0)         # (RT60 s, wet dB) given to the synthesis: the dub's echo, from clip tails
ECHO_TAIL_S = 1.0
STEP_PENALTY = 10.0        # added to each non-diagonal DTW step: ~1/4 of a typical frame distance
SPAN_RATIO = (1 / 3, 3.0)  # labelled speech span / synthetic one outside this: text and audio disagree
REFERENCE = corpus.Speaker("fillets-reference", "nl", 0.0, 0.0, 1.0, Style.neutral(), True, "train", "espeak", LANG)
LABELLER = {"reference": "espeak-ng nl 175", "echo": list(ECHO), "echo_tail_s": ECHO_TAIL_S, "mfcc": N_MFCC,
            "top_db": TOP_DB, "step_penalty": STEP_PENALTY, "span_ratio": list(SPAN_RATIO), "format": 1}  # cache key
SHARE_SOUNDS = {"bore": "borejokes", "black": "blackjokes", "border": "border", "shout": "border", "intro": "intro"}
FONT_SPEAKERS = {"font_small": "small_fish", "font_big": "big_fish"}
MIXED_FONTS = frozenset({"", "font_both"})  # no font, or both fish at once

_CALL = re.compile(r"^\s*dialog(Id|Str)\s*\((.*)\)\s*$")
_STRING = re.compile(r'"((?:[^"\\]|\\.)*)"')
_ESCAPE = re.compile(r"\\(.)")


@dataclass(frozen=True)
class Line:
    """One acted line: its sound file, Dutch subtitle and speaking character."""

    uid: str      # "fillets-<folder>-<id>"
    level: str    # sound folder under sound/: "barrel", "share/borejokes"
    id: str
    speaker: str  # "small_fish", "big_fish"
    text: str
    path: Path


# ---------------------------------------------------------------------------- scripts
def _parse(path: Path) -> dict[str, tuple[str, str]]:
    """{id: (font, Dutch text)} of one dialog script; an id without a following dialogStr gets none."""
    out: dict[str, tuple[str, str]] = {}
    current: tuple[str, str] | None = None
    for line in path.read_text(encoding="utf-8").splitlines():
        m = _CALL.match(line)
        if not m:
            continue
        args = [_ESCAPE.sub(lambda e: "\n" if e[1] == "n" else e[1], s) for s in _STRING.findall(m[2])]
        if m[1] == "Id":
            current = (args[0], args[1]) if len(args) >= 2 else None
        elif current is not None and args:
            out[current[0]] = (current[1], args[0].strip())
            current = None
    return out


def parse_dialogs(path: Path) -> dict[str, str]:
    """A fillets dialogs_nl.lua -> {dialog id: Dutch text} (the dialogStr after each dialogId)."""
    return {k: text for k, (_, text) in _parse(Path(path)).items() if text}


def dialog_scripts(root: Path = ROOT) -> list[tuple[Path, str]]:
    """(Dutch dialog script, the sound folder its ids are looked up in) as the game pairs them."""
    out = []
    for script in sorted((root / "script").glob("*/*dialogs_nl.lua")):
        if script.parent.name != "share":
            out.append((script, script.parent.name))
        elif (kind := script.name.split("_")[0]) in SHARE_SOUNDS:
            out.append((script, f"share/{SHARE_SOUNDS[kind]}"))
    return out


def dialog_lines(root: Path = ROOT) -> tuple[list[Line], Counter]:
    """Every Dutch sound file with a subtitle and one speaker, and the others counted by reason."""
    dialogs: dict[tuple[str, str], tuple[str, str]] = {}
    for script, level in dialog_scripts(root):
        dialogs.update({(level, k): v for k, v in _parse(script).items()})
    lines, skipped = [], Counter()
    for ogg in sorted((root / "sound").glob("**/nl/*.ogg")):
        level = ogg.parent.parent.relative_to(root / "sound").as_posix()
        font, text = dialogs.get((level, ogg.stem), ("", ""))
        if not text:
            skipped["no text"] += 1
        elif font in MIXED_FONTS:
            skipped["no single speaker"] += 1
        else:
            speaker = FONT_SPEAKERS.get(font, font.removeprefix("font_"))
            lines.append(Line(f"fillets-{level.replace('/', '-')}-{ogg.stem}", level, ogg.stem, speaker, text, ogg))
    return lines, skipped


def selection_order(lines: Sequence[Line]) -> list[Line]:
    """Speakers in turn (most lines first), each speaker's lines in a fixed hash order, so any
    prefix mixes speakers and levels and the same lines always come first."""
    by_speaker: dict[str, list[Line]] = defaultdict(list)
    for line in sorted(lines, key=lambda ln: (zlib.crc32(ln.uid.encode()), ln.uid)):
        by_speaker[line.speaker].append(line)
    return take_turns(sorted(by_speaker.values(), key=lambda q: (-len(q), q[0].speaker)))


# ---------------------------------------------------------------------------- DTW labeller
def features(x: np.ndarray) -> np.ndarray:
    """(N_MFCC, frames) MFCCs every 10 ms of the log-mel spectrum floored TOP_DB under its peak:
    the floor makes digital silence, room noise and faint echo equal, so pauses match pauses."""
    import librosa
    mel = librosa.feature.melspectrogram(y=np.asarray(x, np.float32), sr=SR, n_fft=400, hop_length=HOP, n_mels=40)
    return librosa.feature.mfcc(S=librosa.power_to_db(mel, ref=np.max, top_db=TOP_DB), n_mfcc=N_MFCC)


def with_echo(reference: np.ndarray, segments: Sequence[Segment], echo: tuple[float, float]
              ) -> tuple[np.ndarray, list[Segment]]:
    """The reference with ECHO_TAIL_S of silence appended and echo (RT60 s, wet dB) applied, its
    last pause stretched over the tail (the reference always ends in a pause)."""
    x = np.concatenate([np.asarray(reference, np.float32), np.zeros(int(ECHO_TAIL_S * SR), np.float32)])
    wet = aug.reverb(x, SR, echo[0], echo[1], np.random.default_rng(0)).astype(np.float32)
    segs = list(segments)
    segs[-1] = (segs[-1][0], len(wet) / SR, segs[-1][2])
    return wet, segs


def map_times(times: np.ndarray, path: np.ndarray, n_recording: int) -> np.ndarray:
    """Reference times (s) -> recording times through a DTW path [(ref frame, rec frame)], monotone,
    within [0, recording].

    Frame i spans [i - 0.5, i + 0.5] hops (centred frames). The path, as a line through the matched
    cells, crosses the edge between reference frames i - 1 and i half way between the last recording
    frame matched to i - 1 and the first matched to i: a reference frame held over many recording
    frames keeps them all. Times between edges are interpolated linearly."""
    i, j = path[:, 0], path[:, 1]
    n = int(i.max()) + 1
    first = np.full(n, np.iinfo(np.int64).max)
    last = np.full(n, -1)
    np.minimum.at(first, i, j)
    np.maximum.at(last, i, j)
    edges = np.concatenate([[-0.5], (last[:-1] + first[1:]) / 2.0, [last[-1] + 0.5]])
    v = np.interp(np.asarray(times, np.float64) * SR / HOP, np.arange(n + 1) - 0.5, edges)
    return np.clip(np.maximum.accumulate(v) * HOP / SR, 0.0, n_recording / SR)


def carry_starts(recording: np.ndarray, reference: np.ndarray, ref_segments: Sequence[Segment],
                 echo: tuple[float, float] | None = ECHO) -> np.ndarray:
    """Each reference segment's start, carried onto the recording (16 kHz mono, same text); echo is
    the (RT60 s, wet dB) the recording is assumed to have, None for a dry one."""
    import librosa
    if echo is not None:
        reference, ref_segments = with_echo(reference, ref_segments, echo)
    _, wp = librosa.sequence.dtw(X=features(reference), Y=features(recording), metric="euclidean",
                                 step_sizes_sigma=np.array([[1, 1], [0, 1], [1, 0]]),
                                 weights_add=np.array([0.0, STEP_PENALTY, STEP_PENALTY]))
    starts = map_times(np.array([s for s, _, _ in ref_segments]), wp[::-1], len(recording))
    starts[0] = 0.0
    return starts


def dtw_label(recording: np.ndarray, reference: np.ndarray, ref_segments: Sequence[Segment],
              echo: tuple[float, float] | None = ECHO) -> list[Segment]:
    """The reference's phones on the recording: segments covering it, monotone, none empty,
    neighbouring pauses merged."""
    starts = carry_starts(recording, reference, ref_segments, echo)
    bounds = np.append(starts, len(recording) / SR)
    out: list[Segment] = []
    for (_, _, p), s, e in zip(ref_segments, bounds[:-1], bounds[1:]):
        if e <= s:
            continue
        if out and p == "pau" and out[-1][2] == "pau":
            out[-1] = (out[-1][0], float(e), "pau")
        else:
            out.append((float(s), float(e), p))
    return out


def _speech_span(segs: Sequence[Segment]) -> float:
    speech = [(s, e) for s, e, p in segs if p != "pau"]
    return speech[-1][1] - speech[0][0] if speech else 0.0


def label_lines(lines: Sequence[Line], recordings: dict[str, np.ndarray], tmp: Path) -> dict[str, dict]:
    """Label a batch (one espeak-ng process): uid -> {"segments", "text"} or {"error", "text"}."""
    refs = corpus.synthesize_espeak([corpus.Job(ln.uid, REFERENCE, ln.text, False) for ln in lines], tmp)
    out = {}
    for ln in lines:
        doc: dict = {"text": ln.text}
        if ln.uid not in refs:
            doc["error"] = "espeak-ng produced nothing"
        else:
            reference, ref_segs = refs[ln.uid]
            segs = dtw_label(recordings[ln.uid], reference, ref_segs)
            ratio = _speech_span(segs) / max(_speech_span(ref_segs), 1e-9)
            if not SPAN_RATIO[0] <= ratio <= SPAN_RATIO[1]:
                doc["error"] = "speech span disagrees with the text"
            else:
                doc["segments"] = segs
        out[ln.uid] = doc
    return out


# ---------------------------------------------------------------------------- clips
def _cached(cache: Path, line: Line) -> dict | None:
    path = cache / f"{line.uid}.json"
    if path.is_file():
        doc = json.loads(path.read_text())
        if doc.get("labeller") == LABELLER and doc.get("text") == line.text:
            return doc
    return None


def _store(cache: Path, uid: str, doc: dict) -> dict:
    doc = {"labeller": LABELLER, **doc}
    write_atomic(cache / f"{uid}.json", json.dumps(doc).encode())
    return doc


def _clip(line: Line, samples: np.ndarray, doc: dict) -> RealClip:
    """A labelled line as a clip, with `corpus.ensure_lead`'s leading pause (the dub's lines start on
    their first sound; the corpus's utterances open at rest)."""
    samples, segs = corpus.ensure_lead(samples, [(float(s), float(e), str(p)) for s, e, p in doc["segments"]])
    return RealClip(line.uid, line.speaker, LANG, f"fillets:{line.level}/{line.id}.ogg", samples, segs, line.text)


def labelled_clips(cache: Path, minutes: float, log: Callable[[str], None] = print, root: Path = ROOT
                   ) -> list[RealClip]:
    """Phone-labelled Dutch lines, `minutes` of recordings (or all there is), in `selection_order`.

    Lines under MIN_S or over MAX_S, undecodable ones and ones the labeller rejects are skipped and
    counted; each line's label (or failure) is cached in `cache` as <uid>.json, so a rerun only
    decodes. The same cache and minutes give the same clips."""
    cache = Path(cache)
    cache.mkdir(parents=True, exist_ok=True)
    lines, skipped = dialog_lines(root)
    order = selection_order(lines)
    clips: dict[str, RealClip] = {}
    pending: dict[str, tuple[Line, np.ndarray]] = {}
    total = planned = labelled_s = label_wall = 0.0

    def take(line: Line, samples: np.ndarray, doc: dict) -> None:
        nonlocal total
        if "error" in doc:
            skipped[doc["error"]] += 1
        else:
            clips[line.uid] = _clip(line, samples, doc)
            total += len(samples) / SR

    def flush() -> None:
        nonlocal planned, labelled_s, label_wall
        t = time.time()
        with tempfile.TemporaryDirectory(dir=cache) as tmp:
            docs = label_lines([ln for ln, _ in pending.values()], {u: x for u, (_, x) in pending.items()},
                               Path(tmp) / "espeak")
        for uid, (line, samples) in pending.items():
            take(line, samples, _store(cache, uid, docs[uid]))
        label_wall += time.time() - t
        labelled_s += planned
        planned = 0.0
        pending.clear()
        log(f"fillets: {total / 60:.1f}/{minutes:.1f} min")

    for line in order:
        if total + planned >= minutes * 60:
            if not pending:
                break
            flush()
            if total >= minutes * 60:
                break
        info = sf.info(str(line.path))
        if not MIN_S <= info.frames / info.samplerate <= MAX_S:
            skipped[f"under {MIN_S} s or over {MAX_S} s"] += 1
            continue
        try:
            samples = audio.load_audio(line.path)
        except audio.AudioError:
            skipped["undecodable or silent"] += 1
            continue
        if (doc := _cached(cache, line)) is not None:
            take(line, samples, doc)
        else:
            pending[line.uid] = (line, samples)
            planned += len(samples) / SR
            if len(pending) >= corpus.BATCH:
                flush()
    if pending:
        flush()
    out = [clips[ln.uid] for ln in order if ln.uid in clips]
    speed = f"{label_wall / labelled_s:.3f} wall s per audio s" if labelled_s else "n/a"
    log(f"fillets: {total / 60:.1f} min of recordings ({sum(len(c.samples) for c in out) / SR / 60:.1f} with "
        f"leading pauses) in {len(out)} clips from {len({c.speaker for c in out})} speakers; "
        f"skipped {sum(skipped.values())}: " + (", ".join(f"{n} {r}" for r, n in skipped.most_common()) or "none"))
    log(f"fillets: labelled {labelled_s / 60:.1f} min now in {label_wall:.0f} s ({speed}), the rest from {cache}")
    return out


# ---------------------------------------------------------------------------- check
def _echo_recording(x: np.ndarray, segs: list[Segment], seed: int) -> tuple[np.ndarray, list[Segment]]:
    """The dub's conditions on a synthetic recording: no leading pause, the echo over a 0.4-1 s tail,
    faint noise; the segments follow."""
    rng = np.random.default_rng([seed, 9])
    cut = max(0.0, segs[1][0] - 0.01)
    x = np.concatenate([x[int(cut * SR):], np.zeros(int(rng.uniform(0.4, 1.0) * SR), np.float32)])
    moved = [(max(0.0, s - cut), e - cut, p) for s, e, p in segs]
    moved[-1] = (moved[-1][0], len(x) / SR, moved[-1][2])
    params = {"reverb": {"rt60_s": float(rng.uniform(1.6, 2.2)), "wet_db": float(rng.uniform(-12, -6))},
              "noise": {"kind": "pink", "snr_db": float(rng.uniform(40, 55))}}
    return aug.apply(x, SR, params, rng), moved


def check_labeller(texts: Sequence[str], tmp: Path, dub_conditions: bool = False,
                   echo: tuple[float, float] | None = None, voice: str = "nl+m3", rate: int = 150) -> dict:
    """Where the truth is known: espeak-ng `voice` at `rate` plays the recording (its own phone events
    are the truth), labelled against the reference voice. dub_conditions gives the recording the
    dub's echo and cut start (`_echo_recording`); echo is what the labeller assumes. Returns the
    boundary error (median, 90th percentile, ms) and the share of /p b m/ whose labelled centre lies
    inside the true segment, over texts whose two phone sequences agree."""
    speaker = corpus.Speaker("fillets-check", voice, 0.0, 0.0, 1.0, Style.neutral(), True, "train", "espeak",
                             LANG, rate=rate)
    refs = corpus.synthesize_espeak([corpus.Job(f"r{k}", REFERENCE, t, False) for k, t in enumerate(texts)],
                                    tmp / "reference")
    recs = corpus.synthesize_espeak([corpus.Job(f"x{k}", speaker, t, False) for k, t in enumerate(texts)],
                                    tmp / "recording")
    errors, inside, used = [], [], 0
    for k in range(len(texts)):
        if f"r{k}" not in refs or f"x{k}" not in recs:
            continue
        (reference, ref_segs), (rec, truth) = refs[f"r{k}"], recs[f"x{k}"]
        if [p for *_, p in ref_segs] != [p for *_, p in truth]:
            continue
        if dub_conditions:
            rec, truth = _echo_recording(rec, truth, k)
        used += 1
        starts = carry_starts(rec, reference, ref_segs, echo)
        errors += list(np.abs(starts[1:] - np.array([s for s, _, _ in truth[1:]])))
        ends = np.append(starts[1:], len(rec) / SR)
        inside += [s <= (a + b) / 2 < e for (s, e, p), a, b in zip(truth, starts, ends) if p in ("p", "b", "m")]
    ms = np.array(errors) * 1000
    return dict(lines=used, of=len(texts), boundaries=len(ms),
                median_ms=float(np.median(ms)) if len(ms) else float("nan"),
                p90_ms=float(np.percentile(ms, 90)) if len(ms) else float("nan"),
                pbm_inside=float(np.mean(inside)) if inside else float("nan"), pbm=len(inside))


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cache", type=Path, required=True, help="folder for the per-line label JSON files")
    ap.add_argument("--minutes", type=float, required=True, help="minutes of labelled audio to gather")
    ap.add_argument("--root", type=Path, default=ROOT, help="fillets-ng data folder")
    ap.add_argument("--check", type=int, default=0, metavar="N",
                    help="first check the labeller on N subtitles read by another espeak-ng voice")
    args = ap.parse_args(argv)
    lines, no_audio = dialog_lines(args.root)
    per = Counter(ln.speaker for ln in lines)
    secs = defaultdict(float)
    for ln in lines:
        info = sf.info(str(ln.path))
        secs[ln.speaker] += info.frames / info.samplerate
    print(f"available: {len(lines)} lines, {sum(secs.values()) / 60:.1f} min; "
          + ", ".join(f"{s} {per[s]} lines {secs[s] / 60:.1f} min" for s in sorted(per))
          + f"; left out: {dict(no_audio)}")
    if args.check:
        texts = [ln.text for ln in selection_order(lines)[: args.check]]
        with tempfile.TemporaryDirectory() as tmp:
            for dub, echo in ((False, None), (False, ECHO), (True, None), (True, ECHO)):
                r = check_labeller(texts, Path(tmp) / f"{dub}{echo}", dub, echo)
                print(f"check: recording nl+m3@150 {'in dub conditions' if dub else 'clean':17s} labeller echo "
                      f"{echo}: {r['lines']}/{r['of']} lines, {r['boundaries']} boundaries, median "
                      f"{r['median_ms']:.1f} ms, p90 {r['p90_ms']:.1f} ms, /p b m/ centre inside "
                      f"{r['pbm_inside']:.3f} of {r['pbm']}")
    t = time.time()
    clips = labelled_clips(args.cache, args.minutes, root=args.root)
    per_clip = Counter(c.speaker for c in clips)
    print(f"{sum(len(c.samples) for c in clips) / SR / 60:.1f} min, {len(clips)} clips, {len(per_clip)} speakers: "
          + ", ".join(f"{s} {n}" for s, n in sorted(per_clip.items())) + f"; {time.time() - t:.0f} s")


if __name__ == "__main__":
    main()
