"""Fuzz the loaders that read user files, for a bounded time (a bench command, not CI).

    .venv/bin/python bench/fuzz_loaders.py [--seconds 60] [--targets audio,bundle,...] [--out DIR]

Property-based (hypothesis): each target mutates valid seed files (structured JSON edits: a key
dropped, a value replaced by any JSON value or by a type-confused one; byte edits: flips,
truncations, insertions, header fields set to extreme integers) and asserts the loader's
contract: it returns a valid result, or raises its own typed error (AudioError, BundleError,
PresetError, CurveFileError) whose message names the file. Anything else (a KeyError, a
TypeError, a numpy or torch error, a hang) is a finding: hypothesis shrinks it, and the smallest
input is written to --out (default data/fuzz_findings/) for a regression test.

Targets: audio (decode_bytes: soundfile, as the batch CLI and Generate read first), bundle
(manifest.json + the safetensors header), preset (load_preset), curves (read_curves), csv
(parse_manifest), ledger (Ledger.reload / is_done). Blender's own `aud` fallback is not fuzzed
here: it only runs inside Blender, where an unreadable file can abort the process itself.
Prints executions, time and findings per target.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
import traceback
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "tests"))

from hypothesis import HealthCheck, Phase, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import conftest  # noqa: E402,F401  (imports the checkout as package voice2face)
from voice2face.core.runtime import audio, batch  # noqa: E402
from voice2face.weights_io import bundle as wbundle  # noqa: E402
from voice2face.weights_io import presets as wpresets  # noqa: E402

SR = 16000

# ---------------------------------------------------------------------------------------------
# Mutations

JSON_LEAF = (st.none() | st.booleans() | st.integers(min_value=-(2 ** 70), max_value=2 ** 70)
             | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=12)
             | st.sampled_from(["", "1", "NaN", "neutral", "jawOpen", "voice2face-bundle", "voice2face-preset",
                                "voice2face-curves"]))
JSON_ANY = st.recursive(JSON_LEAF, lambda c: st.lists(c, max_size=4) | st.dictionaries(st.text(max_size=8), c,
                                                                                        max_size=4), max_leaves=8)


def _paths(doc, prefix=()):
    """Every (path to a value) in a JSON document."""
    yield prefix
    if isinstance(doc, dict):
        for k, v in doc.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(doc, list):
        for i, v in enumerate(doc[:6]):  # a long list's first items stand for the rest
            yield from _paths(v, prefix + (i,))


def _set(doc, path, op, value):
    if not path:
        return value if op != "delete" else {}
    parent = doc
    for k in path[:-1]:
        parent = parent[k]
    k = path[-1]
    if op == "delete":
        del parent[k]
    elif op == "wrap":
        parent[k] = [parent[k]]
    elif op == "stringify":
        parent[k] = json.dumps(parent[k])
    else:
        parent[k] = value
    return doc


@st.composite
def mutated_json(draw, seed: dict, n_max: int = 3) -> bytes:
    doc = json.loads(json.dumps(seed))
    for _ in range(draw(st.integers(1, n_max))):
        paths = list(_paths(doc))
        path = draw(st.sampled_from(paths))
        op = draw(st.sampled_from(["delete", "replace", "wrap", "stringify"]))
        doc = _set(doc, path, op, draw(JSON_ANY))
    text = json.dumps(doc, allow_nan=True).encode()
    return draw(mutated_bytes(text, n_max=1)) if draw(st.integers(0, 9)) == 0 else text


@st.composite
def mutated_bytes(draw, seed: bytes, n_max: int = 4, head: int | None = None) -> bytes:
    """Byte edits of `seed`, within its first `head` bytes if given (a header)."""
    data = bytearray(seed)
    limit = min(len(data), head or len(data))
    for _ in range(draw(st.integers(1, n_max))):
        op = draw(st.sampled_from(["flip", "set", "truncate", "insert", "int32", "int64"]))
        pos = draw(st.integers(0, max(0, limit - 1)))
        if op == "flip" and data:
            data[pos] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[pos] = draw(st.integers(0, 255))
        elif op == "truncate":
            del data[pos:]
            limit = min(limit, len(data))
        elif op == "insert":
            data[pos:pos] = draw(st.binary(min_size=1, max_size=16))
        elif op in ("int32", "int64"):
            n = 4 if op == "int32" else 8
            v = draw(st.sampled_from([0, 1, 2 ** 31 - 1, 2 ** 31, 2 ** 32 - 1, 2 ** 63 - 1, 2 ** 64 - 1, 7, 8]))
            data[pos:pos + n] = (v % 2 ** (8 * n)).to_bytes(n, "little")
    return bytes(data)


# ---------------------------------------------------------------------------------------------
# Seeds

class Seeds:
    """Valid files of every format, made once in a temporary folder."""

    def __init__(self, tmp: Path):
        import soundfile as sf
        from voice2face.weights_io.bundle import save_bundle

        self.tmp = tmp
        speech = audio.load_audio(ROOT / "samples" / "sample_line.wav")[: SR // 2]
        self.audio = []
        for fmt, subtype in (("WAV", "PCM_16"), ("WAV", "FLOAT"), ("WAV", "PCM_24"), ("FLAC", None),
                             ("OGG", "VORBIS"), ("MP3", "MPEG_LAYER_III")):
            p = tmp / f"seed.{fmt.lower()}"
            sf.write(p, np.stack([speech, speech * 0.5], 1) if fmt == "FLAC" else speech, SR, subtype=subtype,
                     format=fmt)
            self.audio.append(p.read_bytes())
        self.model = conftest.make_tiny_model()
        self.bundle = save_bundle(self.model, tmp / "seed_bundle")
        self.manifest = json.loads((self.bundle / "manifest.json").read_text())
        self.tensors = (self.bundle / "model.safetensors").read_bytes()
        fp = wbundle.model_fingerprint(self.model)
        self.preset = json.loads(wpresets.preset_to_json(wpresets.Preset(
            "calm", np.linspace(-1, 1, 4).astype(np.float32), fp,
            correction=__import__("voice2face.core.runtime.style", fromlist=["RigCorrection"]).RigCorrection(
                np.full(23, 1.1, np.float32), np.zeros(23, np.float32)))))
        names = ["jawOpen", "mouthClose", "tongueOut"]
        self.curves = batch.curve_document("l1", 30, names, np.full((4, 3), 0.25), "/a.wav", 0.13, "m", "neutral")
        self.csv = ("line_id,audio,target,preset,text\n# comment\nintro_01,a.wav,,,\"Bob, a map.\"\n"
                    "intro_02,sub/b.wav,Head,calm,\nq3,\"c.wav\n")
        self.ledger = [json.dumps({"line": "l1", "audio": {"path": "/x.wav", "size": 3, "mtime_ns": 1, "sha1": "ab"},
                                   "model": "m", "preset": "neutral", "preset_z": "z", "curves": "curves/l1.json",
                                   "curves_sha1": "00", "time": 1.0})]


# ---------------------------------------------------------------------------------------------
# Targets: each takes the drawn input and raises AssertionError / any unexpected exception on a finding

def target_audio(seeds: Seeds):
    @st.composite
    def inputs(draw):
        seed = draw(st.sampled_from(seeds.audio))
        return draw(mutated_bytes(seed, n_max=4, head=draw(st.sampled_from([64, 512, None]))))

    def check(data: bytes):
        try:
            x = audio.decode_bytes(data, source="fuzz.wav", max_seconds=60.0)
        except audio.AudioError as e:
            assert "fuzz.wav" in str(e), str(e)
            return
        assert x.dtype == np.float32 and x.ndim == 1 and np.all(np.isfinite(x)) and np.abs(x).max() <= 1.0
    return inputs(), check


def target_bundle(seeds: Seeds):
    folder = seeds.tmp / "fuzz_bundle"

    @st.composite
    def inputs(draw):
        which = draw(st.sampled_from(["manifest", "header", "both"]))
        manifest = draw(mutated_json(seeds.manifest)) if which != "header" else json.dumps(seeds.manifest).encode()
        tensors = seeds.tensors
        if which != "manifest":
            n = int.from_bytes(tensors[:8], "little")
            if draw(st.booleans()):  # edit the header's JSON (names, dtypes, shapes, offsets)
                head = json.loads(tensors[8:8 + n])
                new = draw(mutated_json(head, n_max=2))
                tensors = len(new).to_bytes(8, "little") + new + tensors[8 + n:]
            else:
                tensors = draw(mutated_bytes(tensors, n_max=3, head=8 + n))
        return manifest, tensors

    def check(data):
        manifest, tensors = data
        folder.mkdir(exist_ok=True)
        (folder / "manifest.json").write_bytes(manifest)
        (folder / "model.safetensors").write_bytes(tensors)
        try:
            wbundle.load_bundle(folder)
        except wbundle.BundleError as e:
            assert str(folder) in str(e), str(e)
    return inputs(), check


def target_preset(seeds: Seeds):
    path = seeds.tmp / "fuzz_preset.json"

    def check(data: bytes):
        path.write_bytes(data)
        try:
            p = wpresets.load_preset(path, seeds.model)
        except wpresets.PresetError as e:
            assert path.name in str(e), str(e)
            return
        assert p.z.shape == (4,) and np.all(np.isfinite(p.z)) and isinstance(p.name, str)
    return mutated_json(seeds.preset), check


def target_curves(seeds: Seeds):
    path = seeds.tmp / "fuzz_curves.json"

    def check(data: bytes):
        path.write_bytes(data)
        try:
            doc = batch.read_curves(path)
        except batch.CurveFileError as e:
            assert path.name in str(e), str(e)
            return
        values = np.asarray(doc["values"], np.float32).reshape(doc["frame_count"], len(doc["channels"]))
        assert np.all(np.isfinite(values)) and doc["fps"] > 0 and doc["audio"]["seconds"] >= 0
    return mutated_json(seeds.curves), check


def target_csv(seeds: Seeds):
    path = seeds.tmp / "fuzz.csv"
    alphabet = st.sampled_from(list(',"\n\r#\t \x00\x01\ufeffaé台/.') + ["line_id", "audio", "text", "a.wav"])

    @st.composite
    def inputs(draw):
        if draw(st.booleans()):
            return draw(mutated_bytes(seeds.csv.encode(), n_max=4))
        return "".join(draw(st.lists(alphabet, max_size=60))).encode("utf-8")

    def check(data: bytes):
        path.write_bytes(data)
        lines, problems = batch.parse_manifest(path)
        assert all(isinstance(p, batch.Problem) and p.message for p in problems)
        ids = [ln.id for ln in lines]
        assert len(ids) == len(set(ids)) and all(batch.check_line_id(i) is None for i in ids)
        try:
            text = data.decode("utf-8-sig")
        except UnicodeDecodeError:
            assert not lines and len(problems) == 1
            return
        rows = [r for r in text.splitlines() if r.strip() and not r.lstrip().startswith("#")]
        header = 1 if rows and _parses(rows[0]) and rows[0].split(",")[0].strip().lower() in ("line_id", "id",
                                                                                              "line") else 0
        if not (problems and "bad header" in problems[-1].message):
            assert len(lines) + len(problems) == len(rows) - header, (len(lines), len(problems), rows)
    return inputs(), check


def _parses(row: str) -> bool:
    import csv
    try:
        next(csv.reader([row], strict=True))
        return True
    except csv.Error:
        return False  # a malformed first row is a reported problem, not the header


def target_ledger(seeds: Seeds):
    out = seeds.tmp / "fuzz_ledger"

    @st.composite
    def inputs(draw):
        rows = [draw(mutated_json(json.loads(seeds.ledger[0])))
                if draw(st.booleans()) else draw(mutated_bytes(seeds.ledger[0].encode())) for _ in range(2)]
        return b"\n".join(rows)

    def check(data: bytes):
        (out / "ledger").mkdir(parents=True, exist_ok=True)
        (out / "ledger" / "a.jsonl").write_bytes(data)
        led = batch.Ledger(out, "fuzz")
        led.is_done(batch.Line("l1", Path("/x.wav")), "m", "neutral", "z")
    return inputs(), check


TARGETS = {"audio": target_audio, "bundle": target_bundle, "preset": target_preset, "curves": target_curves,
           "csv": target_csv, "ledger": target_ledger}


# ---------------------------------------------------------------------------------------------
# Driver

def fuzz(name: str, seeds: Seeds, seconds: float, out: Path) -> dict:
    strategy, check = TARGETS[name](seeds)
    count = {"n": 0}
    last: dict = {}

    def run(data):
        count["n"] += 1
        try:
            check(data)
        except Exception:
            last["input"] = data
            raise

    findings = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < seconds:
        test = settings(max_examples=200, deadline=None, database=None, phases=[Phase.generate, Phase.shrink],
                        suppress_health_check=list(HealthCheck), report_multiple_bugs=False)(given(strategy)(run))
        try:
            test()
        except Exception as e:  # a finding: hypothesis has shrunk it; `last` is the smallest input
            kind = f"{type(e).__name__}: {str(e).splitlines()[0][:200] if str(e) else ''}"
            path = out / f"{name}-{len(findings)}.bin"
            data = last.get("input")
            path.write_bytes(data if isinstance(data, bytes) else repr(data).encode())
            findings.append({"error": kind, "input": str(path),
                             "where": traceback.format_exception(e)[-2].strip()[:300]})
            print(f"  {name}: FINDING {kind} (input {path})", flush=True)
            if len(findings) >= 5:
                break
    return {"target": name, "executions": count["n"], "seconds": round(time.monotonic() - t0, 1),
            "findings": findings}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="time per target (default 60)")
    ap.add_argument("--targets", default=",".join(TARGETS), help=f"comma-separated, of {', '.join(TARGETS)}")
    ap.add_argument("--out", type=Path, default=ROOT / "data" / "fuzz_findings", help="where findings are written")
    args = ap.parse_args(argv)
    names = [t.strip() for t in args.targets.split(",") if t.strip()]
    unknown = [t for t in names if t not in TARGETS]
    if unknown:
        ap.error(f"unknown targets {unknown}; they are {', '.join(TARGETS)}")
    args.out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="v2f-fuzz-"))
    try:
        seeds = Seeds(tmp)
        results = []
        for name in names:
            print(f"fuzzing {name} for {args.seconds:.0f} s ...", flush=True)
            results.append(fuzz(name, seeds, args.seconds, args.out))
            r = results[-1]
            print(f"  {name}: {r['executions']} executions in {r['seconds']} s "
                  f"({r['executions'] / max(r['seconds'], 1e-9):.0f}/s), {len(r['findings'])} findings", flush=True)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps(results, indent=1))
    return 1 if any(r["findings"] for r in results) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
