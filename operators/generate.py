"""Operator: Generate Lip Sync on a sound strip.

`execute` (headless, scripts, tests) runs the line synchronously and prints each stage with its CPU
time. From the UI, a line longer than MODAL_MIN_SECONDS runs modally: the scene is read and checked
first (`lipsync.gather`), the bpy-free `lipsync.compute` runs on a worker thread, and a timer shows
its progress in the status bar and the panel, window by window of the speech encoder; Esc (or right
click) cancels with the scene untouched (nothing is keyed before the end) and stops the worker at its
next window or stage. Modal handlers never fire headless, so `invoke` falls back to `execute` there, as
Optimize Style does.
"""
from __future__ import annotations

import math
import threading
import time

import bpy
from bpy.props import StringProperty

from . import modal

MODAL_MIN_SECONDS = 3.0  # shorter lines finish before a progress bar would be seen

_ERRORS: tuple = ()


def errors() -> tuple:
    """The exceptions that mean 'bad input, say why' (their modules load torch: imported on first use)."""
    global _ERRORS
    if not _ERRORS:
        from ..core.runtime.audio import AudioError
        from ..core.runtime.transcript import TranscriptError
        from ..core.runtime.whisper_words import RecognizerError
        from ..weights_io.bundle import BundleError
        _ERRORS = (LookupError, AudioError, BundleError, TranscriptError, RecognizerError)
    return _ERRORS


def log(msg: str) -> None:
    print(f"Voice2Face: {msg}", flush=True)


def start_loading(context) -> None:
    """Before a click's own work imports torch: the speech encoder starts loading on another thread
    (a no-op once the panel has started it). The operator calls `finish_loading` before it ends."""
    from ..weights_io.warm_up import warm_up
    warm_up(context.scene.voice2face.bundle_dir)


def finish_loading() -> None:
    """Wait for the threads `start_loading` started: Blender crashes on Python threads that outlive
    the operator that started them (`warm_up.wait`)."""
    from ..weights_io.warm_up import wait
    wait()


class LineCancelled(Exception):
    """Esc was pressed: the worker stops at its next encoder window or stage, and nothing is keyed."""


WINDOW_WEIGHT = 4  # an encoder window (<= 10 s of speech) costs about four network chunks' updates


class StageClock(dict):
    """The `timings` dict that `line_curves` fills (CPU s per stage), counting its updates as progress,
    and its `window` callback (one per speech-encoder window); both stop the line once `cancelled`.

    rig_curves laps "features" and "phones" once, "network" and "mesh2rig" once per frame chunk, and
    "phones" again for the seal; the encoder reports each window, and its first report (which comes
    before any stage) says how many: `expected` updates in all. Progress is a share of those, capped
    below 1 until the result is in."""

    def __init__(self, n_frames: int, on_stage=None, on_window=None):
        super().__init__()
        from ..core.runtime.inference import FRAME_CHUNK
        self.expected = 3 + 2 * max(1, math.ceil(n_frames / FRAME_CHUNK))
        self.updates = 0
        self.stage = "reading"
        self.on_stage, self.on_window = on_stage, on_window
        self.cancelled = False

    def _check(self) -> None:
        if self.cancelled:
            raise LineCancelled()

    def __setitem__(self, stage, seconds):
        self._check()
        super().__setitem__(stage, seconds)
        self.updates += 1
        self.stage = stage
        if self.on_stage is not None:
            self.on_stage(stage, seconds)

    def window(self, done: int, total: int) -> None:
        self._check()
        if done == 1:
            self.expected += WINDOW_WEIGHT * total
        self.updates += WINDOW_WEIGHT
        self.stage = f"hearing {done}/{total}"
        if self.on_window is not None:
            self.on_window(done, total)

    @property
    def fraction(self) -> float:
        return min(0.99, self.updates / self.expected)

    def split(self) -> str:
        return ", ".join(f"{k} {v:.2f}" for k, v in self.items())


class LineWorker:
    """`lipsync.compute(job)` on a daemon thread; the result or the exception is kept for the UI thread."""

    def __init__(self, job, clock: StageClock):
        from .lipsync import compute
        self.job, self.clock, self.curves, self.error = job, clock, None, None
        self.thread = threading.Thread(target=self._run, args=(compute,), daemon=True, name="voice2face-line")
        self.thread.start()

    def _run(self, compute) -> None:
        try:
            self.curves = compute(self.job, self.clock, self.clock.window)
        except BaseException as err:  # handed to the UI thread, which reports it
            self.error = err
        finally:
            finish_loading()  # the modal operator ends after this thread, this thread after the loading

    def cancel(self) -> None:
        """Stop at the next window or stage; the line's result, if it is already in, is dropped."""
        self.clock.cancelled = True

    @property
    def done(self) -> bool:
        return not self.thread.is_alive()


class VOICE2FACE_OT_generate_lipsync(bpy.types.Operator):
    """Animate the head's face and tongue from the sound strip's speech"""

    bl_idname = "voice2face.generate_lipsync"
    bl_label = "Generate Lip Sync"
    bl_options = {"REGISTER", "UNDO"}

    strip: StringProperty(name="Strip", default="", description="Sound strip to animate; empty = the active strip")

    _timer = None
    _worker = None

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "voice2face")

    # synchronous path ----------------------------------------------------------------------------
    def execute(self, context):
        t0 = time.perf_counter()
        start_loading(context)
        job = self._gather(context)
        return {"CANCELLED"} if job is None else self._run_sync(job, t0)

    def _gather(self, context):
        """The line's job, or None when it is refused (reported; the loading waited for)."""
        from .lipsync import gather
        try:
            return gather(context, self.strip)
        except errors() as err:
            finish_loading()
            self.report({"ERROR"}, str(err))
            return None

    def _run_sync(self, job, t0: float):
        from .lipsync import compute, key
        log(f"'{job.strip_name}': {len(job.samples) / 16000:.1f} s of audio read in {time.perf_counter() - t0:.2f} s")
        last = time.perf_counter()

        def heard(done: int, total: int) -> None:  # a long line: say how far, every few seconds
            nonlocal last
            if total > 1 and (done == total or time.perf_counter() - last > 2.0):
                last = time.perf_counter()
                log(f"  hearing: window {done} of {total}")

        clock = StageClock(len(job.frames), lambda stage, s: log(f"  {stage} done ({s:.2f} CPU s)"), heard)
        try:
            curves = compute(job, clock, clock.window)
        except errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        finally:
            finish_loading()
        result = key(job, curves, time.perf_counter() - t0)
        log(f"  CPU s per stage: {clock.split()}")
        self._report(result)
        return {"FINISHED"}

    # modal path (UI only) ------------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        self._t0 = time.perf_counter()
        start_loading(context)
        job = self._gather(context)
        if job is None:
            return {"CANCELLED"}
        if len(job.samples) / 16000 < MODAL_MIN_SECONDS:
            return self._run_sync(job, self._t0)
        self._worker = LineWorker(job, StageClock(len(job.frames)))
        modal.start(self, context, 100, 0.1)
        self._show(context, 0.0, "reading")
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"}:
            self._worker.cancel()  # the thread stops at its next window or stage; nothing is keyed
            self._end_modal(context)
            self.report({"WARNING"}, f"Generate Lip Sync cancelled on '{self._worker.job.strip_name}'; "
                                     "nothing was keyed")
            return {"CANCELLED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        w = self._worker
        if not w.done:
            self._show(context, w.clock.fraction, w.clock.stage)
            return {"RUNNING_MODAL"}
        self._end_modal(context)
        if w.error is not None:
            if isinstance(w.error, errors()):
                self.report({"ERROR"}, str(w.error))
                return {"CANCELLED"}
            raise w.error
        from .lipsync import key
        try:
            result = key(w.job, w.curves, time.perf_counter() - self._t0)
        except ReferenceError:
            self.report({"ERROR"}, "The character was deleted while its line was generated; nothing was keyed")
            return {"CANCELLED"}
        self._report(result)
        return {"FINISHED"}

    def _report(self, result) -> None:
        for line in result.details():  # the full list goes to the Info log; the status bar shows the summary
            self.report({"INFO"}, line)
        self.report({"WARNING"} if result.muted else {"INFO"}, result.summary())

    def _show(self, context, fraction: float, stage: str) -> None:
        gen = context.scene.voice2face.generation
        gen.progress, gen.status = fraction, f"'{self._worker.job.strip_name}': {stage}"
        modal.show(context, int(100 * fraction),
                   f"Generate Lip Sync: '{self._worker.job.strip_name}' {stage}, {100 * fraction:.0f}% (Esc to cancel)")

    def _end_modal(self, context) -> None:
        modal.end(self, context)
        gen = context.scene.voice2face.generation
        gen.progress, gen.status = -1.0, ""

    def cancel(self, context):
        if self._worker is not None:
            self._worker.cancel()
        self._end_modal(context)
