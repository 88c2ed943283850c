"""Speed of the whole speech -> keys path, against a straightforward per-frame implementation.

    OMP_NUM_THREADS=1 .venv/bin/python bench/speed.py [--threads 1] [--baseline-lines 20] [--skip-hour]
                                               [--lip-seals english_words]

Prints, for a 60 s line and for 200 lines of 2-6 s (espeak-ng speech, 48 kHz WAV files):
CPU seconds (time.process_time, this process, all its threads) per audio second for each stage
(decode, features, network, Mesh2Rig, phones: the recognizer and the lip seal, curve file, keying)
and in total, the same for the per-frame baseline (same weights; each frame's 3 windows built from
the features, the frequency stack run on each window's 64 bins, time stack, LSTM, decoder, full
mesh, Mesh2Rig, one frame at a time; keys with keyframe_insert), the ratio and the largest difference between the two.
Then: peak memory and chunked == unchunked for one hour of audio (fresh processes), and time
to first result in a fresh Blender (import bpy, register, load the model, one line keyed).
The baseline runs on the 60 s line and on the first --baseline-lines short lines (it is slow);
its per-audio-second figures are from those.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
AUDIO_DIR = Path(tempfile.gettempdir()) / "v2f-bench-audio"
WORDS = ("the quick brown fox jumps over a lazy dog while people bake bread maps and pebbles by the "
         "river mother brought paper boats for my small brother we must move before the market opens "
         "please put both bottles back behind the blue cabinet nobody remembers the moment the bells "
         "began to ring above the empty museum every evening").split()
STAGES = ("decode", "features", "network", "mesh2rig", "phones", "curves", "keying")


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# --- audio ---------------------------------------------------------------------------------------

def espeak(text: str, voice: str, speed: int, path: Path) -> np.ndarray:
    import soundfile as sf
    subprocess.run(["espeak-ng", "-v", voice, "-s", str(speed), "-w", str(path), text], check=True,
                   capture_output=True)
    x, rate = sf.read(path, dtype="float32")
    return x, rate


def make_audio(n_short: int = 200, seed: int = 0) -> tuple[Path, list[Path]]:
    """A 60 s line and n_short lines of 2-6 s, as 48 kHz 16-bit WAVs (cached in AUDIO_DIR)."""
    import librosa
    import soundfile as sf
    AUDIO_DIR.mkdir(exist_ok=True)
    long_path = AUDIO_DIR / "long_60s.wav"
    shorts = [AUDIO_DIR / f"short_{i:03d}.wav" for i in range(n_short)]
    if long_path.exists() and all(p.exists() for p in shorts):
        return long_path, shorts
    rng = np.random.default_rng(seed)
    voices = ("en-us", "en", "en-us+f3", "en+m3", "en-us+f2")
    tmp = AUDIO_DIR / "tmp.wav"

    def sentence(seconds: float) -> np.ndarray:
        words = " ".join(rng.choice(WORDS, size=max(3, int(seconds * 2.6))))
        x, rate = espeak(words, str(rng.choice(voices)), int(rng.integers(140, 190)), tmp)
        return librosa.resample(x, orig_sr=rate, target_sr=48000)

    log("bench: synthesizing speech with espeak-ng ...")
    for p in shorts:
        want = rng.uniform(2.0, 6.0)
        x = sentence(want)
        while len(x) < 2.0 * 48000:
            x = np.concatenate([x, sentence(2.0)])
        sf.write(p, x[: int(min(len(x), 6.0 * 48000))], 48000, subtype="PCM_16")
    parts, total = [], 0
    while total < 60 * 48000:
        x = sentence(rng.uniform(3, 8))
        parts += [x, np.zeros(int(rng.uniform(0.1, 0.6) * 48000), np.float32)]
        total += len(x) + len(parts[-1])
    sf.write(long_path, np.concatenate(parts)[: 60 * 48000], 48000, subtype="PCM_16")
    tmp.unlink(missing_ok=True)
    return long_path, shorts


# --- the two implementations ------------------------------------------------------------------------

def per_frame_curves(model, samples: np.ndarray, z: np.ndarray, timings: dict, lip_seals: str):
    """The straightforward implementation: one frame at a time, each window from the features."""
    import torch
    from voice2face.core.runtime.inference import RigCurves, speech_inputs
    from voice2face.core.runtime.lip_seals import sealed

    t = time.process_time()
    feats, windows = speech_inputs(samples, model.stats, model.face.cfg)
    timings["features"] = timings.get("features", 0.0) + time.process_time() - t
    k = model.face.cfg.context
    n_frames = windows.shape[0] - (k - 1)
    face_cond = model.face.condition(torch.as_tensor(z).reshape(1, -1), torch.tensor([0]))
    tongue_cond = model.tongue.condition(torch.zeros(1, model.tongue.cfg.z_dim), torch.tensor([0]))
    face = np.empty((n_frames, model.face_m2r.n_channels), np.float32)
    tongue = np.empty((n_frames, model.tongue_m2r.coef.shape[1]), np.float32)
    net = m2r = 0.0
    with torch.no_grad():
        for f in range(n_frames):
            t0 = time.process_time()
            meshes = []
            for cvae, cond in ((model.face, face_cond), (model.tongue, tongue_cond)):
                codes = torch.stack([cvae.dec_time(cvae.freq(feats[windows[f + j]])[None], cond)[0] for j in range(k)])
                meshes.append(cvae.decode_codes(codes[None]))
            t1 = time.process_time()
            face[f] = model.face_m2r(meshes[0]).clamp(0, 1)[0].numpy()
            tongue[f] = np.clip(model.tongue_m2r(meshes[1].numpy() * model.tongue_scale), 0, 1)[0]
            t2 = time.process_time()
            net, m2r = net + t1 - t0, m2r + t2 - t1
    timings["network"] = timings.get("network", 0.0) + net
    timings["mesh2rig"] = timings.get("mesh2rig", 0.0) + m2r
    t = time.process_time()
    face, seal = sealed(face, samples, lip_seals)
    timings["phones"] = timings.get("phones", 0.0) + time.process_time() - t
    return RigCurves(face, tongue, seal)


class Keyer:
    """The template head in an empty scene at 30 fps, and the two ways to key a line on it."""

    def __init__(self):
        import bpy
        from voice2face.operators import blender_head, targets
        bpy.ops.wm.read_factory_settings(use_empty=True)
        self.bpy, self.scene = bpy, bpy.context.scene
        self.scene.render.fps, self.scene.render.fps_base = 30, 1.0
        head, tongue, rig = blender_head.build_template_head(bpy.context)
        self.plan = targets.plan_keys(targets.Character(head, tongue, rig))
        self.chans = self.plan.channel_targets()
        targets.use_euler_jaw(self.chans)

    def bulk(self, line_id: str, doc: dict) -> None:
        from voice2face.operators import batch as bpy_batch
        bpy_batch.key_curves(line_id, doc, self.plan, self.scene)

    def per_key(self, line_id: str, doc: dict) -> None:
        """keyframe_insert for every channel at every frame (what a first implementation does)."""
        act = self.bpy.data.actions.new(f"base_{line_id}")
        act.use_fake_user = True
        values = np.asarray(doc["values"], np.float32)
        idx = {c: i for i, c in enumerate(doc["channels"])}
        owners = {}
        for t in self.chans:
            owners.setdefault(t.idb.as_pointer(), t.idb)
        for idb in owners.values():
            ad = idb.animation_data or idb.animation_data_create()
            ad.action = act
        for f in range(len(values)):
            for t in self.chans:
                owner = t.idb
                value = float(values[f, idx[t.channel]]) * t.scale
                path = t.data_path
                if path.startswith("pose.bones"):
                    owner.pose.bones["jaw"].rotation_euler[t.index] = value
                else:
                    owner.path_resolve(path.rsplit(".", 1)[0]).value = value
                owner.keyframe_insert(path, index=t.index if path.endswith("rotation_euler") else -1,
                                      frame=self.scene.frame_start + f, group=t.group)


# --- measuring -----------------------------------------------------------------------------------------

def run_set(model, z, paths, keyer, baseline_paths, fp: str, lip_seals: str) -> dict:
    from voice2face.core.head import channels
    from voice2face.core.runtime import audio, batch
    from voice2face.core.runtime.inference import rig_curves
    fast = {s: 0.0 for s in STAGES}
    base = {s: 0.0 for s in STAGES}
    audio_s = base_audio_s = 0.0
    max_diff = 0.0
    names = channels.FACE_CHANNELS + channels.TONGUE_CHANNELS
    for i, p in enumerate(paths):
        t = time.process_time()
        x = audio.load_audio(p)
        dec = time.process_time() - t
        fast["decode"] += dec
        seconds = len(x) / audio.SAMPLE_RATE
        audio_s += seconds
        c = rig_curves(model, x, z, timings=fast, lip_seals=lip_seals)
        t = time.process_time()
        values = np.concatenate([c.face, c.tongue], 1)
        doc = batch.curve_document(p.stem, 30, names, values, str(p), seconds, fp, "neutral", lip_seals)
        batch.dumps_curves(doc)
        fast["curves"] += time.process_time() - t
        t = time.process_time()
        keyer.bulk(p.stem, {"audio": {"seconds": seconds}, "fps": 30, "values": values, "channels": names})
        fast["keying"] += time.process_time() - t
        if p in baseline_paths:
            base["decode"] += dec
            base["curves"] += fast["curves"] / (i + 1)  # same code in both: its running mean
            base_audio_s += seconds
            b = per_frame_curves(model, x, z, base, lip_seals)
            bvals = np.concatenate([b.face, b.tongue], 1)
            max_diff = max(max_diff, float(np.abs(bvals - values).max()))
            t = time.process_time()
            keyer.per_key(p.stem, {"values": bvals, "channels": names})
            base["keying"] += time.process_time() - t
    return {"audio_s": audio_s, "base_audio_s": base_audio_s, "lines": len(paths), "base_lines": len(baseline_paths),
            "fast": {k: v / audio_s for k, v in fast.items()},
            "base": {k: v / max(base_audio_s, 1e-9) for k, v in base.items()}, "max_diff": max_diff}


HOUR_CHILD = r"""
import json, resource, sys, time
import numpy as np, soundfile as sf, torch
torch.set_num_threads(int(sys.argv[3]))
from voice2face.core.runtime import audio, features, inference
from voice2face.weights_io.bundle import cached_bundle
if sys.argv[2] == "unchunked":
    inference.FRAME_CHUNK = 10 ** 9
    features.BIN_CHUNK = 10 ** 9
m = cached_bundle()
t = time.process_time()
x = audio.load_audio(sys.argv[1], max_seconds=2 * 3600)
c = inference.rig_curves(m, x)
cpu = time.process_time() - t
np.save(sys.argv[4], np.concatenate([c.face, c.tongue], 1))
print(json.dumps({"seconds": len(x) / 16000, "cpu": cpu,
                  "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""

FIRST_CHILD = r"""
import sys, time, json
t0 = time.perf_counter()
import bpy
t_bpy = time.perf_counter()
import voice2face
voice2face.register()
t_reg = time.perf_counter()
from voice2face.weights_io.bundle import cached_bundle
from voice2face.core.runtime import audio, inference
from voice2face.core.head import channels
import numpy as np
m = cached_bundle()
t_model = time.perf_counter()
x = audio.load_audio(sys.argv[1])
c = inference.generate(m, x, m.presets.get("neutral"))
from voice2face.operators import blender_head, targets, batch as bb
bpy.ops.wm.read_factory_settings(use_empty=True)
head, tongue, rig = blender_head.build_template_head(bpy.context)
plan = targets.plan_keys(targets.Character(head, tongue, rig))
bb.key_curves("first", {"audio": {"seconds": len(x) / 16000}, "fps": 30,
              "values": np.concatenate([c.face, c.tongue], 1),
              "channels": list(channels.FACE_CHANNELS + channels.TONGUE_CHANNELS)}, plan, bpy.context.scene)
t_line = time.perf_counter()
print(json.dumps({"import_bpy": t_bpy - t0, "register": t_reg - t_bpy, "model_load": t_model - t_reg,
                  "first_line": t_line - t_model}))
"""


def child_env(threads: int) -> dict:
    """A fresh process's environment: the thread count, its own Blender user folder, and `voice2face` found
    where this process found it."""
    import voice2face
    here = str(Path(voice2face.__path__[0]).parent)  # the folder holding the `voice2face` link, not resolved
    path = os.pathsep.join([here] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    return dict(os.environ, OMP_NUM_THREADS=str(threads), PYTHONPATH=path,
                BLENDER_USER_RESOURCES=tempfile.mkdtemp(prefix="v2f-bench-blender-"))


def hour_check(long_path: Path, threads: int) -> dict:
    import soundfile as sf
    from voice2face.core.runtime import audio
    hour = AUDIO_DIR / "hour_16k.wav"
    if not hour.exists():
        x = audio.load_audio(long_path)
        rng = np.random.default_rng(1)
        with sf.SoundFile(hour, "w", 16000, 1, "PCM_16") as f:
            for _ in range(60):  # 60 copies of the minute, each at its own level
                f.write(np.clip(x * rng.uniform(0.5, 1.0), -1, 1))
    out = {}
    for mode in ("chunked", "unchunked"):
        npy = AUDIO_DIR / f"hour_{mode}.npy"
        r = subprocess.run([sys.executable, "-c", HOUR_CHILD, str(hour), mode, str(threads), str(npy)],
                           capture_output=True, text=True, env=child_env(threads), cwd=ROOT)
        if r.returncode != 0:
            raise RuntimeError(r.stderr[-2000:])
        out[mode] = json.loads(r.stdout.strip().splitlines()[-1])
    a, b = np.load(AUDIO_DIR / "hour_chunked.npy"), np.load(AUDIO_DIR / "hour_unchunked.npy")
    out["max_diff"] = float(np.abs(a - b).max())
    return out


def first_result(threads: int) -> dict:
    t = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", FIRST_CHILD, str(ROOT / "samples" / "sample_line.wav")],
                       capture_output=True, text=True, env=child_env(threads), cwd=tempfile.gettempdir())
    wall = time.perf_counter() - t
    if r.returncode != 0:
        raise RuntimeError(r.stderr[-2000:])
    return dict(json.loads(r.stdout.strip().splitlines()[-1]), wall=wall)


def cpu_name() -> str:
    try:
        for text in Path("/proc/cpuinfo").read_text().splitlines():
            if text.startswith("model name"):
                return text.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def print_table(results: dict) -> None:
    cols = STAGES
    head = f"{'':28s}" + "".join(f"{c:>10s}" for c in cols) + f"{'total':>10s}"
    print(head)
    for name, r in results.items():
        for kind in ("fast", "base"):
            row = r[kind]
            label = f"{name} {'batched' if kind == 'fast' else 'per-frame'}"
            print(f"{label:28s}" + "".join(f"{row[c]:10.5f}" for c in cols) + f"{sum(row.values()):10.5f}")
        f, b = r["fast"], r["base"]
        ratio = {c: b[c] / f[c] if f[c] > 0 else float("nan") for c in cols}
        print(f"{name + ' ratio':28s}" + "".join(f"{ratio[c]:9.1f}x" for c in cols) +
              f"{sum(b.values()) / sum(f.values()):9.1f}x")
        print(f"    {r['lines']} lines, {r['audio_s']:.1f} s of audio (baseline: {r['base_lines']} lines, "
              f"{r['base_audio_s']:.1f} s); max |batched - per-frame| = {r['max_diff']:.2e}")


def print_hour(hour: dict) -> None:
    c, u = hour["chunked"], hour["unchunked"]
    print(f"one hour of audio ({c['seconds'] / 3600:.2f} h, file -> curves, fresh process): chunked peak RSS "
          f"{c['peak_mb']:.0f} MB, {c['cpu'] / c['seconds']:.5f} CPU-s/audio-s; unchunked peak RSS "
          f"{u['peak_mb']:.0f} MB; max |chunked - unchunked| = {hour['max_diff']:.2e}")


def main(argv=None) -> int:
    from voice2face.core.runtime.lip_seals import DEFAULT_LIP_SEALS, LIP_SEALS
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1, help="torch threads (CPU time counts all of them)")
    ap.add_argument("--baseline-lines", type=int, default=20, help="short lines the slow baseline runs on")
    ap.add_argument("--short-lines", type=int, default=200)
    ap.add_argument("--skip-hour", action="store_true")
    ap.add_argument("--only-hour", action="store_true", help="only the hour of audio: peak memory and CPU")
    ap.add_argument("--lip-seals", default=DEFAULT_LIP_SEALS, choices=LIP_SEALS, help="whose p, b, m seal the lips")
    args = ap.parse_args(argv)
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-bench-blender-"))
    import torch
    torch.set_num_threads(args.threads)
    import bpy  # noqa: F401
    from voice2face.core.runtime import batch
    from voice2face.weights_io.bundle import BUNDLED, cached_bundle

    long_path, shorts = make_audio(args.short_lines)
    if args.only_hour:
        print_hour(hour_check(long_path, args.threads))
        return 0
    model = cached_bundle()
    fp = batch.bundle_fingerprint(BUNDLED)
    z = model.presets.get("neutral", np.zeros(model.face.cfg.z_dim, np.float32))
    keyer = Keyer()
    # warm-up (first calls allocate and pick kernels), not counted
    run_set(model, z, shorts[:2], keyer, set(), fp, args.lip_seals)
    keyer = Keyer()
    log("bench: 60 s line ...")
    results = {"60 s line": run_set(model, z, [long_path], keyer, {long_path}, fp, args.lip_seals)}
    keyer = Keyer()
    log(f"bench: {len(shorts)} short lines ...")
    results[f"{len(shorts)} lines 2-6 s"] = run_set(model, z, shorts, keyer, set(shorts[: args.baseline_lines]), fp,
                                                    args.lip_seals)
    peak_bench = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    hour = None if args.skip_hour else (log("bench: one hour, chunked and unchunked ...") or hour_check(long_path, args.threads))
    log("bench: fresh Blender ...")
    first = first_result(args.threads)

    print(f"\nVoice2Face speed — model {BUNDLED.relative_to(ROOT)} (sha1 {fp}), lip seals {args.lip_seals}, "
          f"torch threads {args.threads}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS', 'unset')}, {os.cpu_count()} cores ({cpu_name()})")
    print("CPU seconds per audio second (time.process_time):\n")
    print_table(results)
    print(f"\npeak RSS of this bench process (bpy + torch + 200 lines keyed): {peak_bench:.0f} MB")
    if hour:
        print_hour(hour)
    print(f"time to first result in a fresh Blender: {first['wall']:.2f} s wall (import bpy {first['import_bpy']:.2f}, "
          f"register {first['register']:.2f}, model load {first['model_load']:.2f}, first 3.7 s line decoded, "
          f"inferred and keyed {first['first_line']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
