"""Time to the first result in a fresh Blender, split by where it goes, through the user's path.

    python bench/first_result.py [--seconds 5] [--runs 3] [--threads N] [--panel-open S] [--split]

Each run is a new process (a new Blender session: nothing cached in memory, Blender's user folder
fresh): import bpy, register the add-on, add the template head, add a sound strip of a --seconds line,
click Generate Lip Sync (bpy.ops.voice2face.generate_lipsync) and time it as the user waits. The
click loads torch and the model on its own thread and the speech encoder on another (warm_up.py);
the operator's printout gives the gather (torch, model, strip audio) and the stages (features, seals,
network, mesh2rig, in CPU s). `--split` loads torch, the model and the encoder one after the other
before the click, timing each alone (where the time goes; its click then pays only for the rest).
`--panel-open S`: the sidebar panel was drawn S seconds before the click, which starts loading all of
that in the background (weights_io/warm_up.py). Prints each run and the median; the machine's load average is printed too,
because on a shared machine it moves every figure.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

CHILD = r"""
import sys, time, json, re, io, contextlib
T = {}
t = time.perf_counter()
import bpy
T["import bpy"] = time.perf_counter() - t; t = time.perf_counter()
import voice2face
voice2face.register()
T["register"] = time.perf_counter() - t; t = time.perf_counter()
bpy.ops.voice2face.add_template_head()
head = bpy.context.view_layer.objects.active
se = bpy.context.scene.sequence_editor_create()
se.active_strip = se.strips.new_sound("line", sys.argv[1], 1, 1)
T["template head + strip"] = time.perf_counter() - t
panel_open, split = float(sys.argv[2]), sys.argv[3] == "split"
if panel_open > 0:  # the sidebar panel was drawn this long before the click: it starts the warm-up
    from voice2face.weights_io.warm_up import warm_up
    warm_up()
    time.sleep(panel_open)
t = click = time.perf_counter()
if split:  # what each part costs alone, loaded one after the other as no click does
    import torch
    T["split: import torch"] = time.perf_counter() - t; t = time.perf_counter()
    from voice2face.weights_io.bundle import cached_bundle
    model = cached_bundle()
    T["split: load model"] = time.perf_counter() - t; t = time.perf_counter()
    from voice2face.core.runtime import speech_encoder
    speech_encoder.load_encoder(model.face.cfg.front_end)
    T["split: load speech encoder"] = time.perf_counter() - t; t = time.perf_counter()
buf = io.StringIO()
with contextlib.redirect_stdout(buf), bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
    r = bpy.ops.voice2face.generate_lipsync()
T["click: Generate Lip Sync" + (" (the rest)" if split else "")] = time.perf_counter() - t
read = re.search(r"audio read in ([0-9.]+) s", buf.getvalue())
T["  of which: gather (torch, model, strip audio)"] = float(read.group(1)) if read else float("nan")
T["first result after the click"] = time.perf_counter() - click
stages = dict(re.findall(r"  (\w+) done \(([0-9.]+) CPU s\)", buf.getvalue()))
print("RESULT " + json.dumps({"wall": T, "stages_cpu": stages, "ok": list(r) == ["FINISHED"]}))
"""


def make_line(seconds: float) -> Path:
    """The sample line repeated to `seconds` (speech throughout), as a 16 kHz WAV."""
    import numpy as np
    import soundfile as sf
    x, sr = sf.read(ROOT / "samples" / "sample_line.wav", dtype="float32")
    reps = int(np.ceil(seconds * sr / len(x)))
    y = np.tile(x, reps)[: int(seconds * sr)]
    path = Path(tempfile.gettempdir()) / f"v2f_first_{seconds:g}s.wav"
    sf.write(path, y, sr)
    return path


def run(line: Path, threads: int, panel_open: float, split: bool = False) -> dict:
    import voice2face
    here = str(Path(voice2face.__path__[0]).parent)
    env = dict(os.environ, OMP_NUM_THREADS=str(threads), BLENDER_USER_RESOURCES=tempfile.mkdtemp(prefix="v2f-first-"),
               PYTHONPATH=os.pathsep.join([here] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p]))
    t = time.perf_counter()
    p = subprocess.run([sys.executable, "-c", CHILD, str(line), str(panel_open),
                        "split" if split else "click"], capture_output=True, text=True, env=env,
                       cwd=tempfile.gettempdir())
    wall = time.perf_counter() - t
    res = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")]
    if p.returncode != 0 or not res:
        raise SystemExit(p.stdout[-2000:] + p.stderr[-2000:])
    out = json.loads(res[-1][7:])
    out["process"] = wall
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--panel-open", type=float, default=0.0,
                    help="seconds the Voice2Face panel was shown before the click (it loads the model meanwhile); "
                         "0: the click comes first, and pays for everything")
    ap.add_argument("--split", action="store_true", help="time torch, the model and the encoder alone, in order, "
                                                         "before the click")
    args = ap.parse_args()
    line = make_line(args.seconds)
    runs = [run(line, args.threads, args.panel_open, args.split) for _ in range(args.runs)]
    print(f"first result in a fresh Blender, {args.seconds:g} s line, panel open {args.panel_open:g} s before the "
          f"click, {args.threads} torch thread(s), "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f} ({args.runs} runs, median [min-max]):")
    for key in runs[0]["wall"]:
        v = [r["wall"][key] for r in runs]
        print(f"  {key:58s} {statistics.median(v):6.2f} s  [{min(v):.2f}-{max(v):.2f}]")
    print("  inside generate, CPU s per stage (operator printout): " + ", ".join(
        f"{k} {statistics.median(float(r['stages_cpu'].get(k, 0)) for r in runs):.2f}" for k in runs[0]["stages_cpu"]))
    v = [r["process"] for r in runs]
    print(f"  whole process (start to exit)                              {statistics.median(v):6.2f} s")


if __name__ == "__main__":
    main()
