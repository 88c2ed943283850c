"""Voice2Face headless batch: a folder of audio files or a CSV manifest -> curve files + Actions.

    python scripts/batch.py INPUT --out OUT [--scene scene.blend] [options]
    blender --background [scene.blend] --python scripts/batch.py -- INPUT --out OUT [options]

INPUT is a folder (every audio file under it; line id = path without suffix; a .txt file of the
same name beside it is the line's transcript) or a CSV manifest with columns
line_id,audio[,target[,preset[,text]]] (header optional; relative paths are relative to the
manifest; text = the line's transcript). A line with an English transcript is sealed on its
force-aligned p, b, m instead of --lip-seals' recognizer. Per line it writes
OUT/curves/<line id>.json (docs/curve_format.md) and keys an Action 'V2F_<line id>' (fake user)
on the target; the Actions are saved in OUT/lines.blend (with --shard i/N:
OUT/blend/shard-i-of-N.blend). A rerun skips lines whose audio, model, preset, lip seals and
transcript are unchanged and whose curve file is intact (a damaged one is made again). A bad line
or manifest row is reported (with its line number) and the others still run; the exit status is 1
if any failed, 2 if nothing could start (bad --out, model, or another run on the same lines: one
run at a time per output folder and shard, see core/runtime/batch.claim_lines).

  --workers N    N processes on this machine (results identical to 1 process)
  --shard i/N    only every N-th line from the i-th (0-based): one job of a cluster array.
                 Afterwards, run the same command without --shard to collect every job's
                 lines into OUT/lines.blend (finished lines are skipped, nothing is recomputed).
"""
from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IN_BLENDER = "bpy" in sys.modules and bool(getattr(sys.modules["bpy"].app, "binary_path", ""))


sys.path.insert(0, str(Path(__file__).resolve().parent))  # scripts/ itself, also under `blender --python`
from checkout import import_checkout  # noqa: E402

import_checkout()


def parse_args(argv: list[str]) -> argparse.Namespace:
    from voice2face.core.runtime.lip_seals import DEFAULT_LIP_SEALS, LIP_SEALS
    ap = argparse.ArgumentParser(prog="scripts/batch.py", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("input", help="folder of audio files (+ .txt transcripts), or CSV manifest "
                    "(line_id,audio[,target[,preset[,text]]])")
    ap.add_argument("--out", required=True, type=Path, help="output folder (curves/, ledger/, lines.blend)")
    ap.add_argument("--scene", default="", help=".blend with the character (default: the file Blender opened, "
                    "else an empty scene with the template head)")
    ap.add_argument("--target", default="", help="head mesh object for lines without a target "
                    "(default: the scene's head; the template head is added if there is none)")
    ap.add_argument("--preset", default="neutral", help="style preset for lines without one (default neutral)")
    ap.add_argument("--lip-seals", default=DEFAULT_LIP_SEALS, choices=LIP_SEALS,
                    help="whose p, b, m seal the lips: none (the model alone, any language; default), or the words "
                         "Whisper tiny.en hears, aligned (better closures on English, several times the CPU time)")
    ap.add_argument("--model", default="", help="model bundle folder (default: the bundled model)")
    ap.add_argument("--workers", type=int, default=1, help="processes on this machine (default 1)")
    ap.add_argument("--shard", default="", help="i/N: process only shard i of N (0-based), for cluster arrays")
    ap.add_argument("--threads", type=int, default=1, help="torch threads per process (default 1; use --workers "
                    "for more cores). Keep it fixed across runs: results are bit-identical for a fixed value")
    ap.add_argument("--no-blend", action="store_true", help="curve files only (no bpy needed)")
    ap.add_argument("--live-link-csv", action="store_true", help="also write <line id>.csv beside each curve file: "
                    "the Live Link Face CSV layout (ARKit blendshapes), for Unreal, Maya and MotionBuilder")
    ap.add_argument("--max-minutes", type=float, default=240.0, help="longest line accepted (default 240)")
    ap.add_argument("--quiet", action="store_true", help="no progress bar")
    ap.add_argument("--worker", default="", help=argparse.SUPPRESS)  # j/W: internal, set by --workers
    args = ap.parse_args(argv)
    if args.workers < 1 or args.threads < 1:
        ap.error("--workers and --threads must be at least 1")
    return args


def worker_command(args: argparse.Namespace, argv: list[str], j: int, n: int) -> list[str]:
    """The command line of worker j of n: this script, same arguments, curve files only."""
    own = [a for a in argv]
    for flag in ("--workers",):
        while flag in own:
            i = own.index(flag)
            del own[i:i + 2]
        own = [a for a in own if not a.startswith(flag + "=")]
    own += ["--workers", "1", "--no-blend", "--quiet", "--worker", f"{j}/{n}"]
    script = str(Path(__file__).resolve())
    if IN_BLENDER:
        import bpy
        return [bpy.app.binary_path, "--background", "--python", script, "--"] + own
    return [sys.executable, script] + own


def run_workers(args, argv, lines, todo, progress, summary, batch) -> None:
    """Spawn the workers, follow their events on stdout, account for lines a crashed worker left."""
    n = min(args.workers, len(lines))
    events: queue.Queue = queue.Queue()
    procs = []
    env = dict(os.environ, OMP_NUM_THREADS=str(args.threads), MKL_NUM_THREADS=str(args.threads))
    for j in range(n):
        p = subprocess.Popen(worker_command(args, argv, j, n), stdout=subprocess.PIPE, text=True, env=env,
                             encoding="utf-8", errors="replace")
        procs.append(p)

        def pump(p=p, j=j):
            for text in p.stdout:
                ev = batch.parse_event(text)
                if ev is not None:
                    events.put((j, ev))
            events.put((j, None))
        threading.Thread(target=pump, daemon=True).start()
    seen: set[str] = set()
    running = n
    while running:
        j, ev = events.get()
        if ev is None:
            running -= 1
            continue
        if not isinstance(ev.get("line"), str):
            continue
        if ev.get("status") in ("ok", "failed"):
            seen.add(ev["line"])
        account(ev, progress, summary, batch)
    for j, p in enumerate(procs):
        rc = p.wait()
        if rc != 0:
            todo_ids = {ln.id for ln in todo}
            for ln in batch.shard(lines, j, n):
                if ln.id in todo_ids and ln.id not in seen:
                    summary.problems.append(batch.Problem(ln.id, ln.source or str(ln.audio),
                                                          f"worker {j} ended with exit status {rc} first"))
                    progress.update("failed", line=ln.id)


def account(ev: dict, progress, summary, batch) -> None:
    """One worker event: a line started (for the heartbeat), generated or failed."""
    status = ev.get("status")
    if status == "working":
        progress.working(ev["line"], ev.get("seconds", 0.0))
        return
    if status == "ok":
        summary.done.append(ev["line"])
        summary.audio_seconds += ev.get("seconds", 0.0)
    elif status == "failed":
        summary.problems.append(batch.Problem(ev["line"], ev.get("where", ""), ev.get("message", "")))
    progress.update(status, ev.get("seconds", 0.0), line=ev["line"])


def prepare_out(out: Path) -> str | None:
    """Make the output folder; None, or why it cannot be used (checked before any work is done)."""
    if out.exists() and not out.is_dir():
        return f"--out {out} is a file, not a folder: choose a folder for the curve files, ledger and .blend"
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        return (f"cannot write to the output folder {out} ({e.strerror or e}): choose a folder you can write "
                "to with --out")
    return None


def main(argv: list[str]) -> int:
    t0 = time.monotonic()
    args = parse_args(argv)
    if args.scene and not Path(args.scene).is_file():
        print(f"error: --scene {args.scene}: no such .blend file", file=sys.stderr)
        return 2
    bad_out = prepare_out(args.out)  # before the slow imports: a bad --out fails at once
    if bad_out:
        print(f"error: {bad_out}", file=sys.stderr)
        return 2
    try:
        import torch
    except ImportError as e:
        print(f"error: {e}. Voice2Face needs torch, librosa, soundfile, safetensors and pocketsphinx in this Python "
              "(in Blender: install the Voice2Face extension zip for this platform, which bundles them; "
              "elsewhere: pip install -r requirements.txt or put them on PYTHONPATH)", file=sys.stderr)
        return 2
    torch.set_num_threads(args.threads)
    from voice2face.core.runtime import batch
    from voice2face.weights_io.bundle import BUNDLED, BundleError, cached_bundle

    try:
        shard_i, shard_n = batch.parse_shard(args.shard) if args.shard else (0, 1)
        worker = batch.parse_shard(args.worker) if args.worker else None
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    claim = None
    if worker is None:  # workers run under their parent's claim
        try:
            claim = batch.claim_lines(args.out, shard_i, shard_n)
        except (batch.BatchBusy, OSError) as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    bundle_dir = Path(args.model or BUNDLED)
    try:
        model = cached_bundle(bundle_dir)
        model_fp = batch.bundle_fingerprint(bundle_dir)
    except (BundleError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        return run(args, argv, batch, model, model_fp, shard_i, shard_n, worker, t0)
    finally:
        if claim is not None:
            claim.release()


def run(args, argv, batch, model, model_fp: str, shard_i: int, shard_n: int, worker, t0: float) -> int:
    """The lines of this run, generated (in workers or here), keyed into the .blend, summarized."""
    all_lines, input_problems = batch.read_inputs(args.input)
    lines = batch.shard(all_lines, shard_i, shard_n)
    name = batch.shard_name(shard_i, shard_n)
    if worker is not None:
        lines = batch.shard(lines, *worker)
        name += f".worker-{worker[0]}-of-{worker[1]}"
        input_problems = []  # the parent reports those
    elif shard_n > 1:
        input_problems = batch.shard(input_problems, shard_i, shard_n)  # each job reports its share of them
    ledger = batch.Ledger(args.out, name)

    styles: dict[str, object] = {}
    summary = batch.Summary(total=len(lines) + len(input_problems), problems=list(input_problems))

    def style_of(preset: str):
        if preset not in styles:
            styles[preset] = preset_style(model, preset)
        return styles[preset]

    todo = []
    for ln in lines:
        preset = ln.preset or args.preset
        style = style_of(preset)
        if isinstance(style, LookupError):
            summary.problems.append(batch.Problem(ln.id, ln.source or str(ln.audio), str(style)))
        elif ledger.is_done(ln, model_fp, preset, batch.style_fingerprint(style), args.lip_seals):
            summary.skipped.append(ln.id)
        else:
            todo.append(ln)
    events = sys.stdout if worker is not None else None
    progress = batch.BatchProgress(len(todo), stream=open(os.devnull, "w") if args.quiet else sys.stderr)
    if not args.quiet and summary.skipped:
        print(f"resuming: {len(summary.skipped)} lines already done and unchanged, {len(todo)} to do",
              file=sys.stderr)
    if args.workers > 1 and len(todo) > 1:
        run_workers(args, argv, lines, todo, progress, summary, batch)
    else:
        def started(line_id: str, seconds: float) -> None:
            if events is not None:
                batch.emit_event(events, line=line_id, status="working", seconds=seconds)
            progress.working(line_id, seconds)

        for ln in todo:
            preset = ln.preset or args.preset
            seconds, problem = batch.generate_line(ln, model, style_of(preset), preset, model_fp, args.out, ledger,
                                                   args.max_minutes * 60, args.lip_seals, started)
            ev = {"line": ln.id, "status": "ok", "seconds": seconds} if problem is None else \
                {"line": ln.id, "status": "failed", "where": problem.where, "message": problem.message}
            if events is not None:
                batch.emit_event(events, **ev)
            account(ev, progress, summary, batch)

    if worker is None and args.live_link_csv:  # from the curve files, so resumed lines get theirs too
        from voice2face.core.runtime.live_link import curves_csv
        ledger.reload()
        for ln in (ln for ln in lines if ln.id in ledger.entries):
            doc = batch.read_curves(args.out / ledger.entries[ln.id]["curves"])
            curves_csv((args.out / ledger.entries[ln.id]["curves"]).with_suffix(".csv"), doc["values"],
                       doc["channels"], doc["fps"])
        summary.outputs["Live Link Face CSV"] = str(args.out / "curves" / "*.csv")
    if worker is None and not args.no_blend:
        ledger.reload()
        failed = {p.line for p in summary.problems[len(input_problems):]}  # a duplicate row's id is the first's
        finished = [ln for ln in lines if ln.id in ledger.entries and ln.id not in failed]
        items = [(ln, batch.curve_path(args.out, ln.id)) for ln in finished]
        out_blend = args.out / ("lines.blend" if not args.shard else f"blend/{name}.blend")
        keyed, problems, error = blend_step(items, out_blend, args)
        for p in problems:
            summary.fail(p)
        if error:
            summary.errors.append(error)
        else:
            summary.outputs[".blend"] = f"{out_blend} ({keyed} Actions)"
    summary.outputs["curve files"] = str(args.out / "curves")
    summary.wall_seconds = time.monotonic() - t0
    if worker is None:
        report = args.out / (f"summary-{name}.json" if args.shard else "summary.json")
        try:
            batch.write_atomic(report, json.dumps(summary.to_dict(), indent=1, ensure_ascii=False).encode())
        except OSError as e:
            summary.errors.append(f"cannot write {report}: {e.strerror or e}")
        print(summary.text())
    return 0 if summary.ok else 1


def preset_style(model, preset: str):
    """The preset as Generate uses it (z and rig correction), or the LookupError saying why not."""
    from voice2face.weights_io.presets import choose_style
    try:
        return choose_style(model, preset)
    except LookupError as e:
        return e


def blend_step(items, out_blend: Path, args) -> tuple[int, list, str]:
    """Key the finished lines into the scene and save it: (Actions keyed, line problems, run error or "")."""
    os.environ.setdefault("BLENDER_USER_RESOURCES", tempfile.mkdtemp(prefix="v2f-batch-blender-"))
    try:
        import bpy  # noqa: F401
    except ImportError as e:
        return 0, [], (f"no .blend: this Python has no bpy ({e}); run the batch in Blender, pip install bpy, "
                       "or pass --no-blend for curve files only")
    from voice2face.operators import batch as bpy_batch
    return bpy_batch.build_blend(items, out_blend, args.scene or None, args.target,
                                 log=lambda m: print(m, file=sys.stderr))


if __name__ == "__main__":
    argv = sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else sys.argv[1:]
    sys.exit(main(argv))
