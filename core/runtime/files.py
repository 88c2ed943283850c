"""Files a user hands us or that a killed process may leave half-written.

- `write_atomic`: a killed process never leaves half of a file: the resumable stages (corpus,
  labels, batch curves, eval cache) treat a file that exists as finished.
- `read_json_file` + `JsonObject`: THE read-and-validate path for our JSON formats (model bundle
  manifests, style presets, curve files). Every problem, from an unreadable file to a number
  where a list was expected, becomes one typed error that names the file and the field, so no
  user file can surface as a bare `KeyError: 'face_offset_scale'` or a traceback.
- `try_lock`: an advisory lock on a file, so two batch runs never work on the same lines.
"""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, BinaryIO, Callable, Iterator

import numpy as np

VERSION_KEY = "version"                 # what every format writes
LEGACY_VERSION_KEYS = ("format_version",)  # also read: bundles written before the formats agreed on one key
MAX_JSON_BYTES = 256 * 1024 * 1024      # no format of ours comes near; a larger file is not one of ours


def write_atomic(path: Path, data: bytes | Callable[[BinaryIO], None]) -> None:
    """Write `data` (bytes, or a function writing to the open file) to a temporary name beside
    `path`, then rename it over `path`."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "wb") as f:
            if callable(data):
                data(f)
            else:
                f.write(data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# ---------------------------------------------------------------------------------------------
# JSON documents

class FileFormatError(ValueError):
    """A user's file that cannot be used. `path` and `field` (dotted, "" for the whole file) say where."""

    path: str = ""
    field: str = ""


_MISSING: Any = object()
_KINDS = {"object": dict, "list": list, "string": str, "boolean": bool}


def _finite(x: float) -> bool:
    """math.isfinite, also for integers too large for a float (JSON allows 1e999 and 10**4000)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def article(word: str) -> str:
    """'a' or 'an' before `word`, for messages ("an empty", "a mesh")."""
    return ("an " if word[:1].lower() in "aeiou" else "a ") + word


def json_kind(value: Any) -> str:
    """The JSON name of a value's type, for messages ("a list", "a string", "null")."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    for name, t in _KINDS.items():
        if isinstance(value, t):
            return article(name)
    return type(value).__name__


class JsonObject:
    """A JSON object read from `path`, with typed getters that raise `error` naming the file and the field."""

    def __init__(self, data: dict, path: str | os.PathLike, error: type[Exception] = FileFormatError,
                 prefix: str = "", hint: str = ""):
        self.data, self.path, self.error, self.prefix, self.hint = data, str(path), error, prefix, hint

    def fail(self, key: str | None, problem: str) -> Exception:
        """The error to raise for `key` (None: the object itself)."""
        field = self.prefix if key is None else f"{self.prefix}.{key}" if self.prefix else key
        where = f"{self.path}: field '{field}'" if field else self.path
        e = self.error(f"{where} {problem}" + (f"; {self.hint}" if self.hint else ""))
        e.path, e.field = self.path, field
        return e

    def __contains__(self, key: str) -> bool:
        return key in self.data

    def keys(self) -> list[str]:
        return list(self.data)

    def get(self, key: str, default: Any = None) -> Any:
        """The raw value, unchecked (for free-form fields such as `info`)."""
        return self.data.get(key, default)

    def _value(self, key: str, default: Any) -> Any:
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self.fail(key, "is missing")
        return default

    def _typed(self, key: str, kind: str, default: Any) -> Any:
        v = self._value(key, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, _KINDS[kind]):
            raise self.fail(key, f"should be {article(kind)}, not {json_kind(v)}")
        return v

    def string(self, key: str, default: Any = _MISSING, nonempty: bool = False) -> str:
        v = self._typed(key, "string", default)
        if nonempty and isinstance(v, str) and not v.strip():
            raise self.fail(key, "is empty")
        return v

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        return self._typed(key, "boolean", default)

    def number(self, key: str, default: Any = _MISSING, lo: float | None = None, hi: float | None = None) -> float:
        """A finite number in [lo, hi] (JSON has no NaN, but Python's json reads one)."""
        v = self._value(key, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise self.fail(key, f"should be a number, not {json_kind(v)}")
        if not _finite(v) or (lo is not None and v < lo) or (hi is not None and v > hi):
            span = f" in [{lo if lo is not None else '-inf'}, {hi if hi is not None else 'inf'}]"
            raise self.fail(key, f"is {v!r}; it should be a finite number" + (span if lo is not None or hi is not None
                                                                               else ""))
        return float(v)

    def integer(self, key: str, default: Any = _MISSING, lo: int | None = None, hi: int | None = None) -> int:
        v = self._value(key, default)
        if v is default and default is not _MISSING:
            return v
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.fail(key, f"should be a whole number, not {json_kind(v)} ({v!r:.40})")
        if (lo is not None and v < lo) or (hi is not None and v > hi):
            raise self.fail(key, f"is {v}; it should be in [{lo if lo is not None else ''}, "
                                 f"{hi if hi is not None else ''}]")
        return v

    def numbers(self, key: str, length: int | None = None, default: Any = _MISSING) -> np.ndarray:
        """A list of finite numbers (float32), `length` long if given."""
        v = self._value(key, default)
        if v is default and default is not _MISSING:
            return v
        return self.as_numbers(key, v, length)

    def as_numbers(self, key: str, v: Any, length: int | None = None) -> np.ndarray:
        if not isinstance(v, list):
            raise self.fail(key, f"should be a list of numbers, not {json_kind(v)}")
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, (int, float)):
                raise self.fail(key, f"should be a list of numbers; item {i} is {json_kind(x)}")
        if not all(_finite(x) for x in v):
            raise self.fail(key, "holds non-finite values")
        arr = np.asarray(v, np.float64)
        if arr.size and np.abs(arr).max() > np.finfo(np.float32).max:
            raise self.fail(key, "holds non-finite values")
        if length is not None and arr.size != length:
            raise self.fail(key, f"has {arr.size} values, expected {length}")
        return arr.astype(np.float32)

    def matrix(self, key: str, rows: int, cols: int) -> np.ndarray:
        """A list of `rows` lists of `cols` finite numbers each (float64)."""
        v = self._value(key, _MISSING)
        if not isinstance(v, list) or len(v) != rows:
            got = f"{len(v)} rows" if isinstance(v, list) else json_kind(v)
            raise self.fail(key, f"should be a list of {rows} rows, not {got}")
        for i, row in enumerate(v):
            if not isinstance(row, list) or len(row) != cols:
                got = f"{len(row)} values" if isinstance(row, list) else json_kind(row)
                raise self.fail(key, f"row {i} should hold {cols} numbers, not {got}")
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) and _finite(x) for x in row):
                raise self.fail(key, f"row {i} holds something other than finite numbers")
        return np.asarray(v, np.float64).reshape(rows, cols)

    def strings(self, key: str, default: Any = _MISSING) -> list[str]:
        v = self._value(key, default)
        if v is default and default is not _MISSING:
            return v
        if not isinstance(v, list) or not all(isinstance(x, str) for x in v):
            raise self.fail(key, f"should be a list of names, not {json_kind(v)}")
        return list(v)

    def object(self, key: str, default: Any = _MISSING) -> JsonObject:
        v = self._typed(key, "object", {} if default is not _MISSING and default is not None else default)
        if v is None:
            return JsonObject({}, self.path, self.error, self._child(key), self.hint)
        return JsonObject(v, self.path, self.error, self._child(key), self.hint)

    def objects(self) -> Iterator[tuple[str, JsonObject]]:
        """(key, value) for an object whose every value must itself be an object."""
        for k, v in self.data.items():
            if not isinstance(v, dict):
                raise self.fail(k, f"should be an object, not {json_kind(v)}")
            yield k, JsonObject(v, self.path, self.error, self._child(k), self.hint)

    def _child(self, key: str) -> str:
        return f"{self.prefix}.{key}" if self.prefix else key


def read_json_file(path: str | os.PathLike, fmt: str, versions: int | tuple[int, ...], what: str,
                   error: type[Exception] = FileFormatError, hint: str = "") -> JsonObject:
    """Read the JSON file `path` of format `fmt` (its "format" field) and a supported version.

    `what` names the format for people ("style preset"); `hint` says what to do about a damaged
    file ("re-export it"). The version is read from "version", or else from a legacy key
    (`LEGACY_VERSION_KEYS`), so files written before the formats agreed on one key still load.
    Raises `error` naming the file (and the field) on any problem.
    """
    path = Path(path)
    versions = (versions,) if isinstance(versions, int) else tuple(versions)
    top = JsonObject({}, path, error, hint=hint)
    try:
        size = path.stat().st_size
        if not path.is_file():
            raise top.fail(None, f"is not a file; choose the {what} file itself")
        if size > MAX_JSON_BYTES:
            raise top.fail(None, f"is {size / 2 ** 20:.0f} MB, too large for a {what}")
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise top.fail(None, f"does not exist (a {what} was expected there)") from None
    except OSError as e:
        raise top.fail(None, f"cannot be read ({e.strerror or e})") from e
    try:
        data = json.loads(raw.decode("utf-8-sig"))
    except UnicodeDecodeError as e:
        raise top.fail(None, f"is not text (byte {e.start} is not UTF-8): not a {what}") from e
    except json.JSONDecodeError as e:
        raise top.fail(None, f"is not valid JSON ({e.msg} at line {e.lineno} column {e.colno}): "
                             f"the file is damaged or not a {what}") from e
    except ValueError as e:  # e.g. an integer of more than 4300 digits
        raise top.fail(None, f"is not valid JSON ({e}): the file is damaged or not a {what}") from e
    except RecursionError as e:
        raise top.fail(None, f"nests too deeply to be a {what}") from e
    if not isinstance(data, dict):
        raise top.fail(None, f"holds {json_kind(data)}, not a {what} (a JSON object)")
    doc = JsonObject(data, path, error, hint=hint)
    if data.get("format") != fmt:
        raise top.fail(None, f"is not a {what}: its \"format\" is {data.get('format')!r:.60}, "
                             f"expected {fmt!r}")
    key = next((k for k in (VERSION_KEY,) + LEGACY_VERSION_KEYS if k in data), VERSION_KEY)
    version = data.get(key)
    if isinstance(version, bool) or version not in versions:
        want = ", ".join(map(str, versions))
        raise doc.fail(key, f"is {version!r:.40}: this add-on reads {what} version {want}; "
                            "update the add-on, or re-export the file with this one")
    return doc


# ---------------------------------------------------------------------------------------------
# Locks

class FileLock:
    """An exclusive advisory lock held on an open file until `release` (or the process ends: a
    killed process never leaves a stale lock behind, as a pid file would)."""

    def __init__(self, path: Path, handle):
        self.path, self.handle = path, handle

    def release(self) -> None:
        if self.handle is not None:
            _unlock(self.handle)
            self.handle.close()
            self.handle = None


def try_lock(path: str | os.PathLike, info: dict | None = None) -> FileLock | None:
    """Lock `path` (created if needed) without waiting; None if another process holds it.

    `info` (who holds it) is written into the file for `lock_info`. Raises OSError if the file
    cannot be created.
    """
    path = Path(path)
    f = open(path, "a+b")
    if not _lock(f, wait=False):
        f.close()
        return None
    if info is not None:
        f.seek(0)
        f.truncate()
        f.write(b"\n" + json.dumps(info).encode())  # byte 0 stays free of data: Windows locks it
        f.flush()
    return FileLock(path, f)


def hold_lock(path: str | os.PathLike) -> FileLock:
    """Lock `path`, waiting for it (for short critical sections, such as checking other locks)."""
    f = open(path, "a+b")
    _lock(f, wait=True)
    return FileLock(Path(path), f)


def lock_info(path: str | os.PathLike) -> dict:
    """What the holder of a lock wrote into it ({} if unreadable)."""
    try:
        with open(path, "rb") as f:
            f.seek(1)
            data = json.loads(f.read().decode() or "{}")
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


try:
    import fcntl

    def _lock(f, wait: bool) -> bool:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
            return True
        except BlockingIOError:
            return False

    def _unlock(f) -> None:
        fcntl.flock(f.fileno(), fcntl.LOCK_UN)
except ImportError:  # Windows: lock the first byte (not tested on the project's Linux machines)
    import msvcrt

    def _lock(f, wait: bool) -> bool:
        f.seek(0)
        while True:
            try:
                msvcrt.locking(f.fileno(), msvcrt.LK_NBLCK, 1)
                return True
            except OSError:
                if not wait:
                    return False
                import time
                time.sleep(0.05)

    def _unlock(f) -> None:
        f.seek(0)
        msvcrt.locking(f.fileno(), msvcrt.LK_UNLCK, 1)
