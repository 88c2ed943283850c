"""A real extension: the zip carries its wheels, installs into a clean Blender with no network, and works.

The offline-install test builds the linux-x64 zip (wheels cached in build/wheels/; a first run downloads
about 370 MB from PyPI, the CPU torch from pip's find-links), then runs a *separate* Python with `-I -S`
whose sys.path is the standard library plus a folder holding only bpy and the packages bpy itself
depends on (what Blender's own Python has): none of the dev environment's torch, soundfile, Whisper …
is visible. Sockets raise in that process, so any download attempt fails the test.
"""
import importlib.util
import json
import os
import subprocess
import sys
import tomllib
from importlib import metadata
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"


def load_package_script():
    spec = importlib.util.spec_from_file_location("v2f_package", ROOT / "scripts" / "package.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


package = load_package_script()


# ------------------------------------------------------------------------------- features without librosa
def librosa_features(samples):
    """The feature front end as it was, on librosa 0.11 (the reference the numpy version must equal)."""
    import librosa
    from voice2face.core.runtime import features as F
    bands = librosa.filters.mel(sr=16000, n_fft=F.N_FFT, n_mels=F.N_MELS, norm=None).astype(np.float64)
    freqs = librosa.fft_frequencies(sr=16000, n_fft=F.N_FFT)
    centres = bands @ freqs / bands.sum(axis=1)
    energy = float(np.sum(librosa.filters.get_window("hann", F.WIN, fftbins=True) ** 2))
    seg = np.pad(samples, F.N_FFT // 2)
    spec = librosa.stft(seg, n_fft=F.N_FFT, hop_length=F.HOP, win_length=F.WIN, window="hann", center=False)
    power = (np.abs(spec) ** 2).astype(np.float64) / energy
    power = power[:, :1 + len(samples) // F.HOP]
    band = bands @ power
    log_mel = 10.0 * np.log10(np.maximum(band, F.POWER_FLOOR))
    mfcc = librosa.feature.mfcc(S=log_mel, n_mfcc=F.N_MFCC)
    ssc = (bands @ (freqs[:, None] * power) + F.POWER_FLOOR * centres[:, None]) / (band + F.POWER_FLOOR) / 1000
    return np.concatenate([mfcc, ssc], 0).T.astype(np.float32)


def test_numpy_features_equal_librosas_on_speech_noise_and_resampled_audio():
    import librosa
    from voice2face.core.runtime import audio
    from voice2face.core.runtime import features as F
    rng = np.random.default_rng(0)
    speech = audio.load_audio(SAMPLE)
    for x in (speech, rng.normal(0, 0.2, 20011).astype(np.float32), np.zeros(5000, np.float32)):
        want, got = librosa_features(x), F.bin_features(x)
        assert got.shape == want.shape
        assert np.abs(got - want).max() < 1e-4, np.abs(got - want).max()  # float32 rounding of ~1e2 values
    y = rng.normal(0, 0.1, 44100 * 2 + 7).astype(np.float32)
    want = librosa.resample(y, orig_sr=44100, target_sr=16000, res_type="soxr_hq")
    assert np.array_equal(audio.resample(y, 44100), want)


# ---------------------------------------------------------------------------------------------- manifest
def test_the_zip_ships_no_code_that_downloads_or_calls_pip():
    files = package.shipped_files()
    assert "operators/dependencies.py" not in files
    assert not any(f.startswith(("core/corpus/", "core/training/", "tests/", "scripts/")) for f in files)
    imports = set()
    import ast
    for rel in files:
        if rel.endswith(".py"):
            for node in ast.walk(ast.parse((ROOT / rel).read_text())):
                if isinstance(node, ast.Import):
                    imports.update(a.name for a in node.names)
                elif isinstance(node, ast.ImportFrom) and node.module:
                    imports.add(node.module)
    assert not imports & {"subprocess", "socket", "urllib.request", "http.client", "requests", "pip", "ensurepip"}
    text = " ".join((ROOT / f).read_text() for f in files if f.endswith(".py"))
    assert "pip install --" not in text and "install_dependencies" not in text


def test_manifest_declares_platforms_python_range_and_only_the_files_permission():
    m = tomllib.loads((ROOT / "blender_manifest.toml").read_text())
    assert m["platforms"] == list(package.PLATFORMS)
    assert m["blender_version_min"] == "4.2.0" and m["blender_version_max"] == "5.1.0"  # CPython 3.11 only
    assert set(m["permissions"]) == {"files"}  # no network: nothing is fetched
    assert all(w.startswith("./wheels/") and w.endswith(".whl") for w in m["wheels"])
    linux_torch = [w for w in m["wheels"] if "/torch-" in w and "linux" in w]
    assert linux_torch and all("+cpu" in w for w in linux_torch)
    assert not any("nvidia" in w or "cuda" in w for w in m["wheels"])


def test_manifest_text_replaces_only_the_generated_lists():
    text = (ROOT / "blender_manifest.toml").read_text()
    new = package.manifest_text(text, ["linux-x64"], ["./wheels/a-1-py3-none-any.whl"])
    before, after = tomllib.loads(text), tomllib.loads(new)
    assert after["wheels"] == ["./wheels/a-1-py3-none-any.whl"] and after["platforms"] == ["linux-x64"]
    for key in ("permissions", "build", "id", "blender_version_max"):
        assert after[key] == before[key]


def test_excluded_follows_blenders_patterns():
    pats = tomllib.loads((ROOT / "blender_manifest.toml").read_text())["build"]["paths_exclude_pattern"]
    assert package.excluded("core/training/cli.py", pats) and package.excluded("tests/x.py", pats)
    assert package.excluded("core/runtime/__pycache__/a.pyc", pats) and package.excluded("dev", pats)
    assert not package.excluded("core/runtime/features.py", pats) and not package.excluded("weights_io/bundled/model.safetensors", pats)


# --------------------------------------------------------------------------------- offline clean install
def blender_only_site(folder: Path) -> Path:
    """A site folder with bpy and its own dependencies only (links into this environment)."""
    from packaging.requirements import Requirement
    folder.mkdir()
    todo, seen = ["bpy"], set()
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        dist = metadata.distribution(name)
        for req in dist.requires or []:
            r = Requirement(req)
            if r.marker is None or r.marker.evaluate({"extra": ""}):
                todo.append(r.name)
        tops = {Path(str(f)).parts[0] for f in dist.files or [] if not str(f).startswith("..")}
        for top in tops:
            src = Path(dist.locate_file(top))
            if src.exists() and not (folder / top).exists() and top != "bin":
                (folder / top).symlink_to(src)
    return folder


CLEAN_RUN = r"""
import socket, sys, json, time
def no_network(*a, **k):
    raise OSError("network access attempted in the offline install test")
socket.socket.connect = socket.socket.connect_ex = no_network
socket.getaddrinfo = socket.create_connection = no_network
sys.path.append(sys.argv[1])
import bpy
try:
    bpy.context.preferences.system.use_online_access = False
except AttributeError:
    pass
for mod in ("torch", "soundfile", "pocketsphinx", "faster_whisper"):
    try:
        __import__(mod)
        raise SystemExit(f"{mod} importable before the install: the test Python is not clean")
    except ImportError:
        pass
t = time.perf_counter()
print(bpy.ops.extensions.package_install_files(filepath=sys.argv[2], repo="user_default", enable_on_install=True))
install_s = time.perf_counter() - t
import torch, importlib
out = {"install_s": install_s, "addons": list(bpy.context.preferences.addons.keys()), "torch": torch.__file__,
       "torch_version": torch.__version__, "cuda": torch.backends.cuda.is_built()}
for o in list(bpy.data.objects):  # the startup cube, camera, light (factory settings would disable add-ons)
    bpy.data.objects.remove(o)
bpy.ops.voice2face.add_template_head()
head = bpy.context.view_layer.objects.active
se = bpy.context.scene.sequence_editor_create()
s1 = se.strips.new_sound("line", sys.argv[3], 1, 1)
s2 = se.strips.new_sound("words", sys.argv[3], 2, 200)
s2.voice2face_transcript = sys.argv[4]
results = []
with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
    t = time.perf_counter()
    results.append(list(bpy.ops.voice2face.generate_lipsync(strip="line")))
    out["first_line_s"] = time.perf_counter() - t
    results.append(list(bpy.ops.voice2face.generate_lipsync(strip="words")))
    bpy.context.scene.voice2face.lip_seals = "ENGLISH_WORDS"
    results.append(list(bpy.ops.voice2face.generate_lipsync(strip="line")))
out["results"] = results
out["actions"] = sorted(a.name for a in bpy.data.actions)
out["modules"] = sorted({m.split(".")[0] for m in sys.modules if m.split(".")[0] in
                         ("librosa", "numba", "scipy", "sklearn", "onnxruntime", "sympy")})
print("RESULT " + json.dumps(out))
"""


def test_linux_zip_installs_offline_into_a_clean_blender_and_generates(tmp_path):
    import tempfile
    zips = package.build(tmp_path / "dist", ["linux-x64"], log=lambda m: None)
    assert [z.name for z in zips] == ["voice2face-0.1.0-linux_x64.zip"]
    import zipfile
    names = zipfile.ZipFile(zips[0]).namelist()
    assert "weights_io/bundled/model.safetensors" in names and not any(n.startswith("core/training/") for n in names)
    assert not any(n.endswith(("win_amd64.whl", "arm64.whl")) for n in names)
    site = blender_only_site(tmp_path / "blender_site")
    assert not any((site / p).exists() for p in ("torch", "soundfile", "faster_whisper", "librosa"))
    text = json.loads(SAMPLE.with_suffix(".json").read_text())["text"]
    env = {"BLENDER_USER_RESOURCES": str(tmp_path / "blender_user"), "HOME": str(tmp_path),
           "PATH": os.environ.get("PATH", ""), "TMPDIR": tempfile.gettempdir()}
    proc = subprocess.run([sys.executable, "-I", "-S", "-c", CLEAN_RUN, str(site), str(zips[0]), str(SAMPLE), text],
                          env=env, capture_output=True, text=True, timeout=900, cwd=tmp_path)
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("RESULT ")]
    assert proc.returncode == 0 and lines, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = json.loads(lines[-1][7:])
    print(f"offline install: {out['install_s']:.1f} s; first line {out['first_line_s']:.2f} s; torch "
          f"{out['torch_version']} from {out['torch']}")
    assert "bl_ext.user_default.voice2face" in out["addons"]
    assert str(tmp_path / "blender_user") in out["torch"] and "+cpu" in out["torch_version"] and not out["cuda"]
    assert out["results"] == [["FINISHED"]] * 3
    assert {"V2F_line", "V2F_words"} <= set(out["actions"])
    assert out["modules"] == []  # librosa, numba, scipy … are neither bundled nor imported
