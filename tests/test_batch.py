"""Headless batch (scripts/batch.py, core/batch.py, operators/batch.py) and the fast inference path."""
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from voice2face.core.runtime import audio, batch, features, inference

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"


# --- inputs -----------------------------------------------------------------------------------

def test_manifest_parsing_reports_bad_rows(tmp_path):
    (tmp_path / "a.wav").write_bytes(b"")
    m = tmp_path / "lines.csv"
    m.write_text("\n".join([
        "line_id,audio,target,preset",
        "# a comment",
        "intro_01,a.wav,,",
        "intro_02,/abs/b.wav,Hero,angry",
        ",c.wav",                  # no id
        "intro_03,",               # no audio
        "intro_01,d.wav",          # duplicate
        "x" * 70 + ",e.wav",       # Action name too long
        "intro_04,f.wav,,,extra",  # too many columns
        "",
        "intro 05,sub/g.wav"]) + "\n")
    lines, problems = batch.parse_manifest(m)
    assert [ln.id for ln in lines] == ["intro_01", "intro_02", "intro 05"]
    assert lines[0].audio == tmp_path / "a.wav" and lines[2].audio == tmp_path / "sub" / "g.wav"
    assert (lines[1].target, lines[1].preset, str(lines[1].audio)) == ("Hero", "angry", "/abs/b.wav")
    assert [p.where for p in problems] == [f"lines.csv:{i}" for i in (5, 6, 7, 8, 9)]
    msgs = " | ".join(p.message for p in problems)
    for word in ("empty line id", "no audio path", "duplicate", "63-byte", "columns"):
        assert word in msgs
    headerless = tmp_path / "plain.csv"
    headerless.write_text("l1,a.wav\nl2,a.wav,Head\n")
    lines, problems = batch.parse_manifest(headerless)
    assert [(ln.id, ln.target) for ln in lines] == [("l1", ""), ("l2", "Head")] and not problems


def test_a_malformed_row_is_reported_and_the_rows_after_it_still_count(tmp_path):
    m = tmp_path / "lines.csv"
    # the fuzzer's find (bench/fuzz_loaders.py csv): a first row that looks like a header but is malformed
    m.write_bytes(b'line_id,audio,target,preset,t\x00\x00# \x00intro_01,a.wav,,,"\nq1,a.wav\nq2,"b.wav\nq3,c.wav\n')
    lines, problems = batch.parse_manifest(m)
    assert [ln.id for ln in lines] == ["q1", "q3"]
    assert [(p.where, p.line) for p in problems] == [("lines.csv:1", ""), ("lines.csv:3", "q2")]
    assert all("malformed CSV row" in p.message for p in problems)


def test_each_line_is_counted_once_and_a_cut_ledger_row_loses_nothing(tmp_path):
    s = batch.Summary(total=3, done=["a", "b"], skipped=["c"])
    s.fail(batch.Problem("b", "x", "not keyed"))
    s.fail(batch.Problem("c", "y", "not keyed"))
    assert (s.done, s.skipped, len(s.problems)) == (["a"], [], 2) and "1 generated, 0 skipped" in s.text()
    ledger = batch.Ledger(tmp_path, "one")
    ledger.dir.mkdir()
    ledger.path.write_text('{"line": "a", "curves": "curves/a.json"}\n{"line": "cut sh')
    ledger.add({"line": "b", "curves": "curves/b.json"})
    assert set(batch.Ledger(tmp_path, "two").entries) == {"a", "b"}


def test_read_curves_names_the_file_and_the_field(tmp_path):
    doc = batch.curve_document("l1", 30, ["jawOpen", "mouthClose"], np.full((3, 2), 0.5), "/a.wav", 0.1, "m", "neutral")
    path = tmp_path / "l1.json"
    for edit, words in ((lambda d: d.pop("frame_count"), "field 'frame_count' is missing"),
                        (lambda d: d.update(values=[[0.5, 0.5]] * 2), "field 'values' should be a list of 3 rows"),
                        (lambda d: d.update(values=[[0.5, "x"]] * 3), "field 'values' row 0"),
                        (lambda d: d.update(fps="30"), "field 'fps' should be a number"),
                        (lambda d: d.update(version=2), "field 'version' is 2")):
        bad = json.loads(batch.dumps_curves(doc))
        edit(bad)
        path.write_text(json.dumps(bad))
        with pytest.raises(batch.CurveFileError, match=words) as err:
            batch.read_curves(path)
        assert str(path) in str(err.value)
    path.write_bytes(batch.dumps_curves(doc))
    assert batch.read_curves(path)["values"] == [[0.5, 0.5]] * 3


def test_shards_cover_every_line_once():
    lines = [batch.Line(f"l{i}", Path(f"/a/{i}.wav")) for i in range(103)]
    for n in (1, 2, 7, 200):
        parts = [batch.shard(lines, i, n) for i in range(n)]
        ids = [ln.id for p in parts for ln in p]
        assert sorted(ids) == sorted(ln.id for ln in lines) and len(ids) == len(set(ids))
        assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert batch.parse_shard("2/4") == (2, 4)
    for bad in ("4/4", "1", "-1/3", "a/b"):
        with pytest.raises(ValueError):
            batch.parse_shard(bad)


def test_curve_file_names_are_unique_and_safe():
    names = {batch.curve_filename(i) for i in ("a/b", "a_b", "a b", "a%2Fb", "..", "ü")}
    assert len(names) == 6 and all("/" not in n and not n.startswith(".") for n in names)


# --- fast inference -----------------------------------------------------------------------------

@pytest.fixture
def speech():
    return audio.load_audio(SAMPLE)[: 16000 * 2]


def test_folded_inference_equals_unfolded(tiny_model, speech):
    m = tiny_model
    m.tongue_m2r.lo, m.tongue_m2r.hi = m.tongue_m2r.lo - 1e3, m.tongue_m2r.hi + 1e3  # no clip hides errors
    z = np.linspace(-1, 1, m.face.cfg.z_dim).astype(np.float32)
    ref, fast = inference.generate_unfolded(m, speech, z), inference.rig_curves(m, speech, z)
    assert fast.face.shape == ref.face.shape and fast.tongue.shape == ref.tongue.shape
    np.testing.assert_allclose(fast.face, ref.face, atol=1e-5, rtol=0)
    np.testing.assert_allclose(fast.tongue, ref.tongue, atol=1e-5, rtol=0)
    assert np.ptp(fast.face) > 1e-3 and np.ptp(fast.tongue) > 1e-3
    # the cached fold follows weight changes
    with pytest.MonkeyPatch.context():
        import torch
        with torch.no_grad():
            m.face_m2r.first.bias += 0.5
        np.testing.assert_allclose(inference.rig_curves(m, speech, z).face,
                                   inference.generate_unfolded(m, speech, z).face, atol=1e-5, rtol=0)


def test_chunked_inference_equals_unchunked(tiny_model, speech):
    whole = inference.rig_curves(tiny_model, speech, frame_chunk=10 ** 6)
    chunked = inference.rig_curves(tiny_model, speech, frame_chunk=7)
    np.testing.assert_allclose(chunked.face, whole.face, atol=1e-6, rtol=0)
    np.testing.assert_allclose(chunked.tongue, whole.tongue, atol=1e-6, rtol=0)
    a, off_a = features.padded_bin_features(speech)
    b, off_b = features.padded_bin_features(speech, chunk=33)
    assert off_a == off_b  # and the same features, up to float64 rounding (numpy's FFT sums per chunk)
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)


# --- the command ----------------------------------------------------------------------------------

def run_batch(*args, cwd=ROOT):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "batch.py"), *map(str, args)], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.fixture
def job(tmp_path, tiny_model):
    """A folder of 3 short lines (one corrupt, one in a subfolder) and a small model bundle."""
    from voice2face.weights_io.bundle import save_bundle
    save_bundle(tiny_model, tmp_path / "bundle")
    x = audio.load_audio(SAMPLE)
    (tmp_path / "in" / "act1").mkdir(parents=True)
    sf.write(tmp_path / "in" / "act1" / "hello.wav", x[:16000], 16000)
    sf.write(tmp_path / "in" / "bye.wav", x[16000:40000], 16000)
    (tmp_path / "in" / "broken.wav").write_bytes(b"RIFF\x00\x00garbage" * 50)
    return tmp_path


def curve_files(out):
    return {p.name: p.read_bytes() for p in sorted((out / "curves").glob("*.json"))}


def test_folder_with_a_bad_file_then_resume(job):
    out = job / "out"
    r = run_batch(job / "in", "--out", out, "--model", job / "bundle")
    assert r.returncode == 1, r.stdout + r.stderr
    assert "2 generated, 0 skipped" in r.stdout and "1 failed" in r.stdout
    assert "broken" in r.stdout.split("FAILED:")[1] and "broken.wav" in r.stdout
    assert "lines/s" in r.stderr and "left" in r.stderr  # the progress bar
    files = curve_files(out)
    assert sorted(files) == ["act1%2Fhello.json", "bye.json"]
    doc = batch.read_curves(out / "curves" / "bye.json")
    assert doc["line"] == "bye" and doc["fps"] == 30 and doc["frame_count"] == 45
    assert doc["channels"][0] == "jawOpen" and abs(doc["audio"]["seconds"] - 1.5) < 1e-6 and doc["lip_seals"] == "none"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["failed"][0]["line"] == "broken" and sorted(summary["done"]) == ["act1/hello", "bye"]
    check_blend(out / "lines.blend", {"V2F_act1/hello": 30, "V2F_bye": 45})

    r2 = run_batch(job / "in", "--out", out, "--model", job / "bundle", "--no-blend")
    assert r2.returncode == 1 and "0 generated, 2 skipped" in r2.stdout, r2.stdout + r2.stderr
    assert curve_files(out) == files
    (job / "in" / "broken.wav").unlink()
    os.utime(job / "in" / "bye.wav", ns=(1, 1))  # touched, same bytes: still skipped (sha1)
    r3 = run_batch(job / "in", "--out", out, "--model", job / "bundle", "--no-blend")
    assert r3.returncode == 0 and "0 generated, 2 skipped" in r3.stdout and " 0 failed" in r3.stdout, r3.stdout + r3.stderr
    r4 = run_batch(job / "in", "--out", out, "--model", job / "bundle", "--no-blend", "--lip-seals", "english_words")
    assert r4.returncode == 0 and "2 generated, 0 skipped" in r4.stdout, r4.stdout + r4.stderr  # other seals: redone
    assert batch.read_curves(out / "curves" / "bye.json")["lip_seals"] == "english_words"



def test_transcripts_beside_the_audio_seal_their_lines_and_a_bad_one_fails_its_line(job):
    text = json.loads((ROOT / "samples" / "sample_line.json").read_text())["text"]
    folder = job / "spoken"
    folder.mkdir()
    for name, words in (("line", text), ("odd", "Zorblax maps")):
        sf.write(folder / f"{name}.wav", audio.load_audio(SAMPLE), 16000)
        (folder / f"{name}.txt").write_text(words + "\n")
    out = job / "out_text"
    r = run_batch(folder, "--out", out, "--model", job / "bundle", "--no-blend")
    assert r.returncode == 1 and "1 generated" in r.stdout and "1 failed" in r.stdout, r.stdout + r.stderr
    assert "zorblax" in r.stdout.split("FAILED:")[1]
    doc = batch.read_curves(out / "curves" / "line.json")
    assert doc["transcript"] == text
    (folder / "odd.txt").unlink()
    r2 = run_batch(folder, "--out", out, "--model", job / "bundle", "--no-blend")
    assert r2.returncode == 0 and "1 generated, 1 skipped" in r2.stdout, r2.stdout + r2.stderr
    assert batch.read_curves(out / "curves" / "odd.json")["transcript"] == ""
    (folder / "line.txt").write_text("Bob brought a map of Peru.")
    r3 = run_batch(folder, "--out", out, "--model", job / "bundle", "--no-blend")
    assert "1 generated, 1 skipped" in r3.stdout, r3.stdout + r3.stderr  # the changed text: redone
    sealed_with = batch.read_curves(out / "curves" / "line.json")
    assert sealed_with["transcript"] == "Bob brought a map of Peru." and sealed_with["values"] != doc["values"]


def test_a_manifest_text_column_is_the_lines_transcript(tmp_path):
    m = tmp_path / "lines.csv"
    m.write_text('line_id,audio,text\nintro_01,a.wav,"Bob, a map."\nintro_02,b.wav,\n')
    lines, problems = batch.parse_manifest(m)
    assert [(ln.id, ln.text) for ln in lines] == [("intro_01", "Bob, a map."), ("intro_02", "")] and not problems

def check_blend(path, want_frames):
    """Actions of the saved .blend (in a fresh process, as a user would open it)."""
    code = ("import bpy, json, sys; bpy.ops.wm.open_mainfile(filepath=sys.argv[1]); from bpy_extras import anim_utils; "
            "print(json.dumps({a.name: [a.use_fake_user, max(len(fc.keyframe_points) for s in a.slots "
            "for fc in anim_utils.action_get_channelbag_for_slot(a, s).fcurves)] for a in bpy.data.actions}))")
    r = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, timeout=120)
    acts = json.loads(r.stdout.strip().splitlines()[-1])
    fps = 24  # an empty scene's frame rate
    assert {k: v[1] for k, v in acts.items()} == {k: int(np.ceil(n / 30 * fps)) for k, n in want_frames.items()}
    assert all(v[0] for v in acts.values())


def test_two_workers_and_shards_equal_one_process(job):
    r1 = run_batch(job / "in", "--out", job / "one", "--model", job / "bundle", "--no-blend")
    r2 = run_batch(job / "in", "--out", job / "two", "--model", job / "bundle", "--no-blend", "--workers", "2")
    assert r1.returncode == r2.returncode == 1, r2.stdout + r2.stderr
    assert "broken" in r2.stdout.split("FAILED:")[1]
    assert curve_files(job / "one") == curve_files(job / "two") and len(curve_files(job / "one")) == 2
    assert all(".worker-" in p.name for p in (job / "two" / "ledger").glob("*.jsonl"))
    for i in (0, 1):  # two jobs of a cluster array writing into one folder
        r = run_batch(job / "in", "--out", job / "sharded", "--model", job / "bundle", "--no-blend", "--shard", f"{i}/2")
        assert r.returncode == (1 if i == 1 else 0), r.stdout + r.stderr  # 'broken' is the 2nd line: shard 1
    assert curve_files(job / "sharded") == curve_files(job / "one")
