"""Headless batch over thousands of dialogue lines: the bpy-free half (see `operators/batch.py`).

Inputs are a folder of audio files or a CSV manifest; each line becomes a curve file (below)
and, in Blender, an Action. This module holds what needs no Blender: manifest parsing, sharding,
the resume ledger, curve files, progress and the summary.

Curve file (`<out>/curves/<line id>.json`, one per line; see docs/curve_format.md)::

    {"format": "voice2face-curves", "version": 1, "line": "<line id>", "fps": 30,
     "frame_count": n, "channels": ["jawOpen", ...], "values": [[v_ch0, v_ch1, ...], ...],
     "audio": {"path": "<as given>", "seconds": s}, "model": "<bundle sha1>", "preset": "<name>",
     "lip_seals": "none" | "english_words" ("phones" in older files), "transcript": "<the line's text, or empty>"}

`values[t][c]` is channel `channels[c]` at time t / fps seconds from the start of the audio,
rounded to 6 decimals (rig values are in [0, 1]; jawOpen 1 = the jaw bone at JAW_MAX_ANGLE).
The file is a pure function of the audio, the model, the preset, the lip seals and the transcript: the same
line gives the same bytes whatever the number of workers or shards.

Transcripts: a line's English text, from the manifest's `text` column or, for a folder, the `.txt` file beside
its audio file (same name). A line with one is sealed on the text's force-aligned p, b, m instead of a
recognizer's (`lip_seals.seal_weights`); a text that cannot be used fails that line with the reason.

Resume ledger: `<out>/ledger/<shard>.jsonl`, one JSON object per finished line, appended by the
process that made it (so concurrent workers and cluster jobs never write the same file). A line
is skipped when an entry has the same audio (size and mtime, or else sha1), model, preset, lip
seals and transcript, and the curve file is still there with the sha1 the entry recorded (a
damaged or edited one is made again). `claim_lines` keeps a second run off the same lines.
"""
from __future__ import annotations

import csv
import hashlib
import json
import math
import os
import platform
import re
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence
from urllib.parse import quote

import numpy as np

from .files import (
    FileFormatError,
    FileLock,
    hold_lock,
    lock_info,
    read_json_file,
    try_lock,
    write_atomic,
)
from .lip_seals import DEFAULT_LIP_SEALS
from .progress import bar, format_seconds

FORMAT = "voice2face-curves"
VERSION = 1
DECIMALS = 6
AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".oga", ".mp3", ".aif", ".aiff", ".m4a", ".opus")
MAX_ACTION_NAME = 63  # bytes: Blender's ID name limit; Actions are named "V2F_<line id>"
ACTION_PREFIX = "V2F_"
MANIFEST_COLUMNS = ("line_id", "audio", "target", "preset", "text")
TRANSCRIPT_SUFFIX = ".txt"  # a folder's transcripts: <audio file name without suffix>.txt beside the audio


@dataclass(frozen=True)
class Line:
    """One dialogue line to animate."""

    id: str
    audio: Path                 # absolute
    target: str = ""            # object name in the scene ("" = the default head)
    preset: str = ""            # style preset ("" = the run's --preset)
    source: str = ""            # where it came from, for messages ("manifest.csv:12")
    text: str = ""              # the line's transcript ("" = seal from the audio alone)


@dataclass(frozen=True)
class Problem:
    """A line (or manifest row) that failed; reported in the summary, never fatal to the run."""

    line: str
    where: str
    message: str


# ---------------------------------------------------------------------------------------------
# Inputs

def check_line_id(line_id: str) -> str | None:
    """None if `line_id` is usable, else why not."""
    if not line_id:
        return "empty line id"
    if line_id != line_id.strip():
        return f"line id '{line_id}' has leading or trailing spaces"
    if any(ord(c) < 32 for c in line_id):
        return f"line id {line_id!r} has control characters"
    if len((ACTION_PREFIX + line_id).encode()) > MAX_ACTION_NAME:
        return (f"line id '{line_id}' is too long: the Action name '{ACTION_PREFIX}{line_id}' would exceed "
                f"Blender's {MAX_ACTION_NAME}-byte limit")
    return None


def parse_manifest(path: str | os.PathLike) -> tuple[list[Line], list[Problem]]:
    """Lines of a CSV manifest and the problems of its bad rows (which are left out).

    Columns: line_id, audio, target (optional), preset (optional), text (optional: the line's
    transcript). A header row naming them is optional (without one, that column order is
    assumed). Relative audio paths are relative to the manifest's folder. Blank lines and lines
    starting with '#' are ignored. Each row is one line of the file: a malformed row (a stray
    quote) is reported with its line number and the rows after it are still read, where csv's
    multi-line fields would swallow every row up to the next quote.
    """
    path = Path(path)
    base = path.resolve().parent
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        return [], [Problem("", str(path), f"cannot read the manifest: byte {e.start} is not UTF-8 text; save it "
                            "as UTF-8 CSV")]
    except OSError as e:
        return [], [Problem("", str(path), f"cannot read the manifest: {e.strerror or e}")]
    lines: list[Line] = []
    problems: list[Problem] = []
    seen: dict[str, str] = {}
    columns = list(MANIFEST_COLUMNS)
    header_checked = False
    for i, raw in enumerate(text.splitlines()):
        where = f"{path.name}:{i + 1}"
        if not raw.strip() or raw.lstrip().startswith("#"):
            continue
        try:
            row = [c.strip() for c in next(csv.reader([raw], strict=True))]
        except csv.Error as e:
            problems.append(Problem(_row_id(raw), where, f"malformed CSV row ({e}): {raw[:80]!r}. Each row is one "
                                    "line 'line_id,audio[,target[,preset[,text]]]'; quote a whole field, and "
                                    "double a quote inside one"))
            continue
        if not header_checked:
            header_checked = True
            if row[0].lower() in ("line_id", "id", "line"):
                named = [MANIFEST_ALIASES.get(c.lower(), c.lower()) for c in row]
                unknown = [c for c in named if c not in MANIFEST_COLUMNS]
                if "audio" not in named or unknown or len(set(named)) < len(named):
                    return [], problems + [Problem("", where, f"bad header {row}: columns are "
                                                   f"{', '.join(MANIFEST_COLUMNS)} (target, preset and text "
                                                   "optional), each once")]
                columns = named
                continue
        line, bad = _manifest_line(row, columns, base, where)
        if bad is None and line.id in seen:
            bad = f"duplicate line id '{line.id}' (first at {seen[line.id]})"
        if bad is not None:
            problems.append(Problem(row[0] if row else "", where, bad))
            continue
        seen[line.id] = where
        lines.append(line)
    return lines, problems


MANIFEST_ALIASES = {"id": "line_id", "line": "line_id", "path": "audio", "file": "audio", "style": "preset",
                    "object": "target", "transcript": "text"}


def _row_id(raw: str) -> str:
    """The line id of a row csv cannot parse: what comes before the first comma, if it looks like one."""
    head = raw.split(",", 1)[0].strip()
    ok = check_line_id(head) is None and '"' not in head and head.lower() not in ("line_id", "id", "line")
    return head if ok else ""


def _manifest_line(row: list[str], columns: list[str], base: Path, where: str) -> tuple[Line | None, str | None]:
    """One parsed row as a Line, or (None, why not)."""
    if len(row) > len(columns):
        return None, f"{len(row)} columns, expected at most {len(columns)} ({', '.join(columns)})"
    rec = dict(zip(columns, row))
    line_id, audio = rec.get("line_id", ""), rec.get("audio", "")
    bad = check_line_id(line_id)
    if bad is None and not audio:
        bad = "no audio path"
    for col in ("audio", "target", "preset"):
        if bad is None and any(ord(c) < 32 for c in rec.get(col, "")):
            bad = f"the {col} column has control characters"
    if bad is not None:
        return None, bad
    p = Path(os.path.expanduser(audio))
    text = " ".join(rec.get("text", "").split())
    return Line(line_id, p if p.is_absolute() else base / p, rec.get("target", ""), rec.get("preset", ""),
                where, text), None


def scan_folder(folder: str | os.PathLike) -> tuple[list[Line], list[Problem]]:
    """Every audio file under `folder` (recursively), line id = its path without suffix, '/'-separated; its
    transcript, the TRANSCRIPT_SUFFIX file of the same name beside it, if there is one."""
    folder = Path(folder)
    if not folder.is_dir():
        return [], [Problem("", str(folder), "not a folder")]
    found: dict[str, list[Path]] = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.suffix.lower() in AUDIO_SUFFIXES and not any(s.startswith(".") for s in p.parts):
            found.setdefault(p.relative_to(folder).with_suffix("").as_posix(), []).append(p)
    lines, problems = [], []
    for line_id, paths in found.items():
        bad = check_line_id(line_id)
        if bad is None and len(paths) > 1:
            bad = f"several files for line '{line_id}': {', '.join(p.name for p in paths)}"
        text = ""
        if bad is None:
            text, bad = _sidecar_text(paths[0])
        if bad is not None:
            problems.append(Problem(line_id, str(paths[0]), bad))
        else:
            lines.append(Line(line_id, paths[0].resolve(), source=str(paths[0]), text=text))
    return lines, problems


def _sidecar_text(audio: Path) -> tuple[str, str | None]:
    """(transcript beside `audio` or "", None) or ("", why it cannot be read)."""
    path = audio.with_suffix(TRANSCRIPT_SUFFIX)
    if not path.is_file():
        return "", None
    try:
        return " ".join(path.read_text(encoding="utf-8-sig").split()), None
    except (OSError, UnicodeDecodeError) as e:
        return "", f"cannot read the transcript {path.name}: {e}"


def read_inputs(source: str | os.PathLike) -> tuple[list[Line], list[Problem]]:
    """A folder of audio files or a CSV manifest."""
    p = Path(source)
    if p.is_dir():
        return scan_folder(p)
    if not p.is_file():
        return [], [Problem("", str(p), "no such folder or manifest file")]
    return parse_manifest(p)


def parse_shard(spec: str) -> tuple[int, int]:
    """'i/N' (0 <= i < N) -> (i, N); ValueError with the rule otherwise."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", spec or "")
    if not m or not 0 <= int(m.group(1)) < int(m.group(2)):
        raise ValueError(f"--shard '{spec}': expected i/N with 0 <= i < N, e.g. 0/4 … 3/4")
    return int(m.group(1)), int(m.group(2))


def shard(lines: Sequence[Line], index: int, count: int) -> list[Line]:
    """Lines of shard `index` of `count`: every count-th line of the input's order, from `index`.

    The shards of one input are disjoint and cover it; the split depends only on the input's
    order, so every job of a cluster array computes the same split from the same manifest.
    """
    return list(lines[index::count])


def shard_name(index: int, count: int) -> str:
    return f"shard-{index}-of-{count}"


# ---------------------------------------------------------------------------------------------
# Curve files

def curve_filename(line_id: str) -> str:
    """File name of a line's curve file: the id, percent-encoded where not [A-Za-z0-9._-] ('/' too)."""
    name = quote(line_id, safe="-_.")
    return ("%2E" + name[1:] if name.startswith(".") else name) + ".json"


def curve_document(line: str, fps: float, channels: Sequence[str], values: np.ndarray, audio_path: str,
                   seconds: float, model: str, preset: str, lip_seals: str = DEFAULT_LIP_SEALS, transcript: str = "") -> dict:
    values = np.asarray(values, np.float64)
    if values.shape[1:] != (len(channels),):
        raise ValueError(f"values {values.shape} do not match {len(channels)} channels")
    rows = np.round(values, DECIMALS) + 0.0  # + 0.0 turns -0.0 into 0.0
    return {"format": FORMAT, "version": VERSION, "line": line, "fps": fps, "frame_count": int(len(values)),
            "channels": list(channels), "values": rows.tolist(),
            "audio": {"path": audio_path, "seconds": round(float(seconds), 6)}, "model": model, "preset": preset,
            "lip_seals": lip_seals, "transcript": transcript}


def dumps_curves(doc: dict) -> bytes:
    """Deterministic bytes: fixed key order, one frame per line (diff- and grep-friendly)."""
    head = {k: v for k, v in doc.items() if k != "values"}
    text = json.dumps(head, ensure_ascii=False)[:-1]
    frames = ",\n".join(json.dumps(row) for row in doc["values"])
    return (text + ', "values": [\n' + frames + "\n]}\n").encode()


def write_curves(path: Path, doc: dict) -> bytes:
    """Write atomically (temp file + rename); returns the bytes written."""
    data = dumps_curves(doc)
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, data)
    return data


class CurveFileError(FileFormatError):
    """A curve file that cannot be used (damaged, foreign, another version); names the file and the field."""


def read_curves(path: str | os.PathLike) -> dict:
    """A curve file, validated (every field `curve_document` writes); CurveFileError names the file and field."""
    doc = read_json_file(path, FORMAT, VERSION, "Voice2Face curve file", CurveFileError,
                         hint="delete it (and rerun the batch) to make it again")
    names = doc.strings("channels")
    n = doc.integer("frame_count", lo=0)
    values = doc.matrix("values", n, len(names))
    fps = doc.number("fps", lo=1.0, hi=1000.0)
    audio = doc.object("audio")
    audio.string("path")
    audio.number("seconds", lo=0.0)
    for key in ("line", "model", "preset"):
        doc.string(key)
    doc.string("lip_seals", "phones")  # files from before the choice existed were phones
    doc.string("transcript", "")
    out = dict(doc.data)
    out["values"], out["fps"] = values.tolist(), int(fps) if fps.is_integer() else fps
    return out


# ---------------------------------------------------------------------------------------------
# Resume ledger

def file_sha1(path: str | os.PathLike, block: int = 1 << 20) -> str:
    h = hashlib.sha1()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def audio_stamp(path: Path, sha1: str | None = None) -> dict:
    st = path.stat()
    return {"path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns, "sha1": sha1 or file_sha1(path)}


def bundle_fingerprint(folder: str | os.PathLike) -> str:
    """sha1 (first 16 hex) over the bundle's manifest and tensors: changes with any retraining."""
    h = hashlib.sha1()
    for name in ("manifest.json", "model.safetensors"):
        h.update(name.encode())
        h.update(bytes.fromhex(file_sha1(Path(folder) / name)))
    return h.hexdigest()[:16]


def style_fingerprint(style) -> str:
    """Hash of what a preset does to the output (its z and rig correction): a changed preset reruns."""
    sha = hashlib.sha1(np.asarray(style.z, np.float32).tobytes())
    if style.correction is not None:
        sha.update(np.asarray(style.correction.gain, np.float32).tobytes())
        sha.update(np.asarray(style.correction.bias, np.float32).tobytes())
    return sha.hexdigest()[:16]


def _number(x) -> float:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) else 0.0


class Ledger:
    """Finished lines of an output folder, read from all `ledger/*.jsonl`; appends to this process's file."""

    def __init__(self, out: Path, name: str):
        self.out = Path(out)
        self.dir = self.out / "ledger"
        self.path = self.dir / f"{name}.jsonl"
        self.entries: dict[str, dict] = {}
        self.reload()

    def reload(self) -> None:
        self.entries.clear()
        for p in sorted(self.dir.glob("*.jsonl")) if self.dir.is_dir() else []:
            try:
                text = p.read_text(encoding="utf-8", errors="replace")
            except OSError:
                continue  # unreadable: its lines are redone
            for row in text.splitlines():
                try:
                    e = json.loads(row)
                except ValueError:
                    continue  # a line cut short by a crash: that line is simply redone
                if isinstance(e, dict) and isinstance(e.get("line"), str) and isinstance(e.get("curves"), str):
                    prev = self.entries.get(e["line"])
                    if prev is None or _number(e.get("time")) >= _number(prev.get("time")):
                        self.entries[e["line"]] = e

    def is_done(self, line: Line, model: str, preset: str, preset_z: str, lip_seals: str = DEFAULT_LIP_SEALS) -> bool:
        """True if the line's curve file is there, intact (its sha1 is the ledger's), and was made from
        the same audio, model, preset, lip seals and transcript. Anything else is redone."""
        e = self.entries.get(line.id)
        if e is None or e.get("model") != model or e.get("preset") != preset or e.get("preset_z") != preset_z:
            return False
        if e.get("lip_seals", "phones") != lip_seals:  # entries from before the choice existed were phones
            return False
        if e.get("transcript", "") != line.text:
            return False
        curves = curve_path(self.out, line.id)
        if e.get("curves") != curves.relative_to(self.out).as_posix():
            return False
        try:
            if file_sha1(curves) != e.get("curves_sha1"):
                return False  # damaged, edited or cut short since: made again
            st = line.audio.stat()
        except (OSError, ValueError):
            return False
        a = e.get("audio") if isinstance(e.get("audio"), dict) else {}
        if a.get("path") != str(line.audio) or a.get("size") != st.st_size:
            return False
        return a.get("mtime_ns") == st.st_mtime_ns or a.get("sha1") == file_sha1(line.audio)

    def add(self, entry: dict) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        entry = dict(entry, time=time.time())
        with open(self.path, "a+b") as f:
            f.seek(0, os.SEEK_END)
            cut = False
            if f.tell() > 0:  # a crash may have cut the last entry short: never glue this one onto it
                f.seek(-1, os.SEEK_END)
                cut = f.read(1) != b"\n"
            f.write((("\n" if cut else "") + json.dumps(entry, ensure_ascii=False) + "\n").encode())
            f.flush()
            os.fsync(f.fileno())
        self.entries[entry["line"]] = entry


# ---------------------------------------------------------------------------------------------
# One run per set of lines

class BatchBusy(RuntimeError):
    """Another live run is working on some of the same lines in the same output folder."""


def claim_lines(out: Path, index: int = 0, count: int = 1) -> FileLock:
    """Lock shard `index` of `count` of `out` for this process; BatchBusy names the run holding
    any of its lines.

    Two runs on the same lines would both redo them (and race on the ledger), so a second one is
    refused. Cluster jobs of one array (i/N, j/N) share no line and run side by side; shards of
    different splits i/N and j/M share lines exactly when i = j (mod gcd(N, M)). The locks are
    flocks (`files.try_lock`): a killed run leaves no stale lock.
    """
    folder = Path(out) / "locks"
    folder.mkdir(parents=True, exist_ok=True)
    guard = hold_lock(folder / "guard")
    try:
        for p in sorted(folder.glob("shard-*.lock")):
            m = re.fullmatch(r"shard-(\d+)-of-(\d+)\.lock", p.name)
            if not m or (index - int(m.group(1))) % math.gcd(count, int(m.group(2))):
                continue
            probe = try_lock(p)
            if probe is None:
                who = lock_info(p)
                raise BatchBusy(f"another batch run is already working on these lines in {out} "
                                f"(pid {who.get('pid', '?')} on {who.get('host', '?')}, started "
                                f"{who.get('started', '?')}, {p.stem}). Wait for it to finish, or give this run "
                                "another --out; for more cores use --workers N, for cluster jobs --shard i/N")
            probe.release()
        mine = try_lock(folder / f"{shard_name(index, count)}.lock",
                        {"pid": os.getpid(), "host": platform.node(),
                         "started": time.strftime("%Y-%m-%d %H:%M:%S")})
        assert mine is not None, "checked above, under the guard"
        return mine
    finally:
        guard.release()


# ---------------------------------------------------------------------------------------------
# Progress and summary

class BatchProgress:
    """Lines done, failed, throughput and time left: redrawn in place on a terminal, a log line
    every `every_s` seconds otherwise (cluster logs). While a line is being worked on, a heartbeat
    says which and for how long, so a 20-minute line never looks like a hang."""

    def __init__(self, total: int, stream=None, every_s: float = 10.0, tty: bool | None = None):
        self.total, self.stream = total, stream or sys.stderr
        self.tty = self.stream.isatty() if tty is None else tty
        self.every_s = 0.2 if self.tty else every_s
        self.heartbeat_s = 1.0 if self.tty else every_s
        self.done = self.failed = self.skipped = 0
        self.audio_s = 0.0
        self.t0 = self.last = time.monotonic()
        self.working_on: dict[str, tuple[float, float]] = {}  # line -> (audio seconds, start)
        self._lock = threading.Lock()
        self._beat: threading.Thread | None = None

    def working(self, line: str, audio_s: float) -> None:
        """`line` (of `audio_s` seconds) is being generated now; starts the heartbeat."""
        with self._lock:
            self.working_on[line] = (audio_s, time.monotonic())
        if self._beat is None:
            self._beat = threading.Thread(target=self._heartbeat, daemon=True)
            self._beat.start()

    def update(self, status: str, audio_s: float = 0.0, force: bool = False, line: str = "") -> None:
        with self._lock:
            self.working_on.pop(line, None)
        if status == "ok":
            self.done += 1
            self.audio_s += audio_s
        elif status == "failed":
            self.failed += 1
        elif status == "skipped":
            self.skipped += 1
        self.draw(force)

    def line(self) -> str:
        elapsed = max(time.monotonic() - self.t0, 1e-9)
        finished = self.done + self.failed + self.skipped
        worked = self.done + self.failed
        rate = worked / elapsed
        left = (self.total - finished) / rate if rate > 0 else float("inf")
        return (f"{bar(finished, self.total, 24)} {finished}/{self.total} lines "
                f"({self.done} done, {self.skipped} skipped, {self.failed} failed) | {rate:.2f} lines/s, "
                f"{self.audio_s / elapsed:.1f} audio-s/s | elapsed {format_seconds(elapsed)} left {format_seconds(left)}")

    def current(self) -> str:
        """The longest-running line in progress, with its audio length and time on it ("" if none)."""
        with self._lock:
            if not self.working_on:
                return ""
            line, (audio_s, start) = min(self.working_on.items(), key=lambda kv: kv[1][1])
        busy = time.monotonic() - start
        speed = self.audio_s / max(start - self.t0, 1e-9) if self.done else 0.0  # audio-s/s before this line
        guess = f", about {format_seconds(audio_s / speed - busy)} left at this run's speed" if speed > 0 else ""
        return f"working on '{line}' ({audio_s / 60:.1f} min of audio) for {format_seconds(busy)}{guess}"

    def draw(self, force: bool = False) -> None:
        now = time.monotonic()
        finished = self.done + self.failed + self.skipped
        if not force and now - self.last < self.every_s and finished < self.total:
            return
        self._write(self.line(), finished >= self.total)

    def _write(self, text: str, final: bool = False) -> None:
        with self._lock:
            self.last = time.monotonic()
            if self.tty:
                self.stream.write("\r" + text + "\x1b[K" + ("\n" if final else ""))
            else:
                self.stream.write(text + "\n")
            self.stream.flush()

    def _heartbeat(self) -> None:
        while True:
            time.sleep(self.heartbeat_s)
            now = time.monotonic()
            with self._lock:
                starts = [t for _, t in self.working_on.values()]
                quiet = now - self.last
            if starts and now - min(starts) >= self.heartbeat_s and quiet >= self.heartbeat_s:
                self._write(self.line() + " | " + self.current())


@dataclass
class Summary:
    """What a run did. Every input line or row is counted once: generated, skipped or failed
    (`total` is their sum); `errors` are the run's own problems (a .blend or summary not saved)."""

    total: int = 0
    done: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    problems: list[Problem] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    audio_seconds: float = 0.0
    wall_seconds: float = 0.0
    outputs: dict[str, str] = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return not self.problems and not self.errors

    def fail(self, problem: Problem) -> None:
        """A line that failed a later step (its Action) counts as failed, no longer as generated or skipped."""
        if problem.line in self.done:
            self.done.remove(problem.line)
        elif problem.line in self.skipped:
            self.skipped.remove(problem.line)
        self.problems.append(problem)

    def text(self) -> str:
        rate = self.audio_seconds / self.wall_seconds if self.wall_seconds > 0 else 0.0
        out = [f"Voice2Face batch: {self.total} lines: {len(self.done)} generated, {len(self.skipped)} skipped "
               f"(unchanged since the last run), {len(self.problems)} failed",
               f"  {self.audio_seconds:.1f} s of audio in {self.wall_seconds:.1f} s wall ({rate:.1f}x real time)"]
        for k, v in self.outputs.items():
            out.append(f"  {k}: {v}")
        if self.problems:
            out.append("  FAILED:")
            for p in self.problems:
                out.append(f"    {p.line or '-'} ({p.where}): {p.message}")
        for e in self.errors:
            out.append(f"  ERROR: {e}")
        return "\n".join(out)

    def to_dict(self) -> dict:
        return {"total": self.total, "done": self.done, "skipped": self.skipped,
                "failed": [p.__dict__ for p in self.problems], "errors": self.errors,
                "audio_seconds": self.audio_seconds, "wall_seconds": self.wall_seconds, "outputs": self.outputs}


# ---------------------------------------------------------------------------------------------
# Events between worker processes and their parent (one JSON object per stdout line)

EVENT_PREFIX = "@@voice2face-batch "


def emit_event(stream, **event) -> None:
    stream.write(EVENT_PREFIX + json.dumps(event, ensure_ascii=False) + "\n")
    stream.flush()


def parse_event(text: str) -> dict | None:
    if not text.startswith(EVENT_PREFIX):
        return None
    try:
        return json.loads(text[len(EVENT_PREFIX):])
    except json.JSONDecodeError:
        return None


def iter_pending(lines: Iterable[Line], is_done: Callable[[Line], bool]) -> tuple[list[Line], list[Line]]:
    """(to do, already done) in input order."""
    todo, done = [], []
    for ln in lines:
        (done if is_done(ln) else todo).append(ln)
    return todo, done


# ---------------------------------------------------------------------------------------------
# One line

MAX_LINE_SECONDS = 4 * 3600.0  # inference is chunked, so long lines are fine (the UI's limit is 30 min)


def curve_path(out: Path, line_id: str) -> Path:
    return Path(out) / "curves" / curve_filename(line_id)


def generate_line(line: Line, model, style, preset: str, model_fp: str, out: Path, ledger: Ledger,
                  max_seconds: float = MAX_LINE_SECONDS, lip_seals: str = DEFAULT_LIP_SEALS,
                  on_start: Callable[[str, float], None] | None = None) -> tuple[float, Problem | None]:
    """Audio -> curve file + ledger entry. Returns (audio seconds, None) or (0, the problem).

    `on_start(line id, audio seconds)` is called once the audio is decoded (progress of long lines).
    Any error is caught and returned: a bad file never stops the batch.
    """
    from ..head import channels
    from .audio import SAMPLE_RATE, AudioError, load_audio
    from .lines import LINE_CHANNELS, line_curves
    from .transcript import TranscriptError
    from .whisper_words import RecognizerError

    where = line.source or str(line.audio)
    try:
        samples = load_audio(line.audio, max_seconds=max_seconds)
        if on_start is not None:
            on_start(line.id, len(samples) / SAMPLE_RATE)
        stamp = audio_stamp(line.audio)
        values = line_curves(model, samples, style, lip_seals, line.text or None)
        seconds = len(samples) / SAMPLE_RATE
        fps = int(channels.FPS) if float(channels.FPS).is_integer() else channels.FPS
        doc = curve_document(line.id, fps, LINE_CHANNELS, values, str(line.audio), seconds, model_fp, preset,
                             lip_seals, line.text)
        path = curve_path(out, line.id)
        data = write_curves(path, doc)
        ledger.add({"line": line.id, "audio": stamp, "model": model_fp, "preset": preset, "lip_seals": lip_seals,
                    "transcript": line.text,
                    "preset_z": style_fingerprint(style), "curves": path.relative_to(out).as_posix(),
                    "curves_sha1": hashlib.sha1(data).hexdigest(), "seconds": seconds})
        return seconds, None
    except (AudioError, TranscriptError, RecognizerError) as e:
        return 0.0, Problem(line.id, where, str(e))
    except MemoryError:
        return 0.0, Problem(line.id, where, "out of memory")
    except OSError as e:
        return 0.0, Problem(line.id, where, f"cannot write its files in {out}: {e.strerror or e}")
    except Exception as e:  # noqa: BLE001 - one bad line must not end a 100k-line batch
        return 0.0, Problem(line.id, where, f"{type(e).__name__}: {e}")
