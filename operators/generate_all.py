"""Operator: Generate All — every dialogue strip of one character, in one click.

Which strips: the sound strips on the chosen Sequencer channels (`generation.channels`, e.g. "2, 4-5")
whose names match `generation.name_pattern` (wildcards), for the character in the panel. Each strip
goes through the same three steps as Generate Lip Sync (`lipsync.gather` / `compute` / `key`), so the
curves are the ones a single Generate makes. Placement:
- NLA (default): one Action per strip (the same `V2F_<strip>` Action Generate makes), pushed as NLA
  strips on a "Voice2Face" track of each animated datablock at the strip's frames; the active Action the
  user had is put back. glTF exports each NLA track as an animation.
- MERGED: all lines keyed into one Action `V2F_<head> all`, with rest keys between lines.
Bad input follows Generate's rule: every strip is gathered and checked first (audio decoded, model and
character resolved), and any refusal names the strip and leaves the scene unchanged. Resumable: each
line records what it was made from (`SOURCE_PROP`); with Skip Done, lines made from the same audio
and settings are kept, so a run stopped with Esc continues where it stopped. Headless it runs
synchronously and prints progress; in the UI it runs modally, one line at a time on a worker thread.
"""
from __future__ import annotations

import fnmatch
import hashlib
import os
import time

import bpy
import numpy as np

from . import modal
from .generate import LineWorker, StageClock, errors, finish_loading, log, start_loading

SOURCE_PROP = "voice2face_source"  # on a line's Action: what it was generated from (for Skip Done)
NLA_TRACK = "Voice2Face"


def parse_channels(text: str) -> set[int]:
    """'2, 4-5' -> {2, 4, 5}; empty -> empty (any channel). ValueError names the bad part."""
    out: set[int] = set()
    for part in (p.strip() for p in text.replace(";", ",").split(",")):
        if not part:
            continue
        lo, sep, hi = part.partition("-")
        try:
            a, b = int(lo), int(hi) if sep else int(lo)
        except ValueError:
            raise LookupError(f"Channels '{text}': '{part}' is not a channel number or range like 2 or 4-5") from None
        if not 1 <= a <= b <= 128:
            raise LookupError(f"Channels '{text}': '{part}' must be channels 1-128, low to high")
        out.update(range(a, b + 1))
    return out


def chosen_strips(scene, channels_text: str, pattern: str) -> list:
    """The sound strips on the channels, matching the pattern, in time order. LookupError if none."""
    chans = parse_channels(channels_text)
    se = scene.sequence_editor
    strips = [s for s in (se.strips_all if se else []) if s.type == "SOUND"
              and (not chans or s.channel in chans) and (not pattern or fnmatch.fnmatchcase(s.name, pattern))]
    if not strips:
        where = (f"on channel(s) {channels_text}" if chans else "on any channel") + \
                (f" named like '{pattern}'" if pattern else "")
        raise LookupError(f"No sound strip {where} in scene '{scene.name}': check Channels and Name Pattern "
                          "in the Generate All panel")
    return sorted(strips, key=lambda s: (s.frame_final_start, s.channel, s.name))


def source_key(strip, settings, scene) -> str:
    """What a line is made from: audio (path, size, mtime or packed bytes), timing, and the settings
    that change the curves. Equal keys mean Skip Done may keep the line."""
    sound = strip.sound
    parts = [strip.name, strip.frame_start, strip.frame_final_start, strip.frame_final_end, strip.sound_offset,
             scene.render.fps, scene.render.fps_base, settings.bundle_dir, settings.style_name,
             settings.style_blend_name, round(settings.style_blend, 6), round(settings.intensity, 6),
             settings.lip_seals, strip.voice2face_transcript]
    if sound is not None and sound.packed_file is not None:
        parts.append(hashlib.sha1(bytes(sound.packed_file.data)).hexdigest())
    elif sound is not None:
        path = bpy.path.abspath(sound.filepath, library=sound.library)
        st = os.stat(path) if os.path.isfile(path) else None
        parts += [path, st.st_size if st else -1, st.st_mtime_ns if st else -1]
    return hashlib.sha1(repr(parts).encode()).hexdigest()[:16]


class Run:
    """One Generate All: the strips' jobs (gathered and checked) and the lines keyed so far."""

    def __init__(self, context):
        from . import lipsync, targets
        scene, settings = context.scene, context.scene.voice2face
        gen = settings.generation
        self.placement = gen.placement
        self.strips = chosen_strips(scene, gen.channels, gen.name_pattern)
        self.head = targets.character_from(settings, context).head
        self.jobs, self.kept = [], []
        for strip in self.strips:
            key = source_key(strip, settings, scene)
            act = bpy.data.actions.get(f"V2F_{strip.name}")
            if (self.placement == "NLA" and gen.skip_done and act is not None and act.get(SOURCE_PROP) == key
                    and _in_nla(act)):
                self.kept.append(strip.name)
                continue
            try:
                job = lipsync.gather(context, strip.name)
            except errors() as err:
                raise type(err)(f"Strip '{strip.name}': {err}") from err
            self.jobs.append((job, key))
        self.done: list[tuple] = []  # (job, key, curves)
        self.t0 = time.perf_counter()

    @property
    def total(self) -> int:
        return len(self.jobs)

    def place(self, job, key, curves) -> None:
        """Key one line (NLA: its own Action, pushed to the NLA; MERGED: kept for the end)."""
        self.done.append((job, key, curves))
        if self.placement == "NLA":
            from . import lipsync
            saved = _active_actions(job.plan.targets)
            result = lipsync.key(job, curves, 0.0)
            result.action[SOURCE_PROP] = key
            _push_to_nla(result.action, job.strip_name, int(job.frames[0]))
            _restore_actions(saved)

    def finish(self) -> str:
        """Key the merged Action (MERGED) and say what was done."""
        n = len(self.done)
        if self.placement == "MERGED" and self.done:
            _key_merged(self.head.name, self.done)
        msg = (f"Generate All: {n} line(s) " + ("as NLA strips" if self.placement == "NLA" else
                                                f"in one Action 'V2F_{self.head.name} all'") +
               f" in {time.perf_counter() - self.t0:.1f} s")
        if self.kept:
            msg += f"; kept {len(self.kept)} already generated ({', '.join(self.kept[:3])}{'…' if len(self.kept) > 3 else ''})"
        return msg


def _in_nla(action) -> bool:
    return any(s.action == action for o in _animated_ids() for t in o.animation_data.nla_tracks for s in t.strips)


def _animated_ids():
    for coll in (bpy.data.objects, bpy.data.shape_keys):
        for idb in coll:
            if idb.animation_data is not None:
                yield idb


def _active_actions(chans) -> dict:
    """Each target datablock's active Action and slot before keying (the NLA placement puts them back)."""
    out = {}
    for t in chans:
        ad = t.idb.animation_data
        out[t.idb.as_pointer()] = (t.idb, ad.action if ad else None, ad.action_slot if ad and ad.action else None)
    return out


def _restore_actions(saved: dict) -> None:
    from .keying import OWNER_PROP
    for idb, action, slot in saved.values():
        ad = idb.animation_data
        if action is not None and action.get(OWNER_PROP) is None:  # the user's own: back on top of the NLA
            ad.action = action
            if slot is not None:
                ad.action_slot = slot
        else:
            ad.action = None


def _push_to_nla(action, line: str, start: int) -> None:
    """A strip of `action` at `start` on each datablock the Action has a slot for, on a Voice2Face
    track (a new track where this line would overlap another); an older strip of the line goes first."""
    for idb in _animated_ids():
        ad = idb.animation_data
        slot = ad.action_slot if ad.action == action else None
        if slot is None:
            continue
        for track in list(ad.nla_tracks):
            for s in list(track.strips):
                if s.name == line and track.name.startswith(NLA_TRACK):
                    track.strips.remove(s)
        lo, hi = action.frame_range
        track = next((t for t in ad.nla_tracks if t.name.startswith(NLA_TRACK)
                      and all(s.frame_end <= lo or s.frame_start >= hi + 1 for s in t.strips)), None)
        if track is None:
            track = ad.nla_tracks.new()
            track.name = NLA_TRACK
        strip = track.strips.new(line, start, action)
        strip.action_slot = slot
        strip.extrapolation = "NOTHING"  # outside its frames the line leaves the face to others
        ad.action = None


def _key_merged(head_name: str, done: list) -> None:
    """All lines in one Action: each line's keys, and rest keys (0) one frame outside each line where
    the next line does not start right away. A later line wins where lines overlap."""
    from ..core.runtime.lines import LINE_CHANNELS
    from ..core.runtime.retime import curves_at_times
    from . import keying, targets
    rows: dict[int, np.ndarray] = {}
    for job, _, curves in done:
        values = curves_at_times(curves, job.times)
        for f, row in zip(job.frames.astype(int), values):
            rows[f] = row
    for job, _, _ in done:
        for f in (int(job.frames[0]) - 1, int(job.frames[-1]) + 1):
            rows.setdefault(f, np.zeros(len(LINE_CHANNELS), np.float32))
    frames = np.array(sorted(rows), np.float64)
    values = np.stack([rows[int(f)] for f in frames])
    plan = done[0][0].plan
    targets.use_euler_jaw(plan.targets)
    keying.key_line(f"{head_name} all", plan.targets, frames, plan.values(dict(zip(LINE_CHANNELS, values.T))),
                    owner=head_name)


class VOICE2FACE_OT_generate_all(bpy.types.Operator):
    """Generate lip sync for every sound strip on the chosen channels (or matching the name pattern) for this character"""

    bl_idname = "voice2face.generate_all"
    bl_label = "Generate All"
    bl_options = {"REGISTER", "UNDO"}

    _timer = None
    _run = None
    _worker = None

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "voice2face")

    def _start(self, context) -> bool:
        start_loading(context)
        try:
            self._run = Run(context)
        except errors() as err:
            finish_loading()
            self.report({"ERROR"}, str(err))
            return False
        log(f"Generate All: {self._run.total} line(s) to generate, {len(self._run.kept)} kept")
        return True

    def execute(self, context):
        if not self._start(context):
            return {"CANCELLED"}
        try:
            return self._run_sync()
        finally:
            finish_loading()

    def _run_sync(self):
        from .lipsync import compute
        run = self._run
        for i, (job, key) in enumerate(run.jobs):
            try:
                curves = compute(job)
            except errors() as err:  # nothing keyed yet for this line; the ones before stay
                self.report({"ERROR"}, f"Strip '{job.strip_name}': {err}")
                return {"CANCELLED"} if not run.done else {"FINISHED"}
            run.place(job, key, curves)
            log(f"  {i + 1}/{run.total} '{job.strip_name}' ({len(job.samples) / 16000:.1f} s)")
        msg = run.finish()
        self.report({"INFO"}, msg)
        return {"FINISHED"}

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        if not self._start(context):
            return {"CANCELLED"}
        self._next()
        modal.start(self, context, 100, 0.1)
        return {"RUNNING_MODAL"}

    def _next(self) -> None:
        run = self._run
        i = len(run.done)
        self._worker = LineWorker(run.jobs[i][0], StageClock(len(run.jobs[i][0].frames))) if i < run.total else None

    def modal(self, context, event):
        run = self._run
        if event.type in {"ESC", "RIGHTMOUSE"}:
            self._end_modal(context)
            if self._worker is not None:
                self._worker.cancel()  # the line under way stops at its next window; it is not keyed
            n = len(run.done)
            if run.placement == "MERGED" or n == 0:
                self.report({"WARNING"}, "Generate All cancelled; nothing was keyed")
                return {"CANCELLED"}
            self.report({"WARNING"}, f"Generate All stopped after {n} of {run.total} line(s), which are kept: "
                                     "run it again (Skip Done) to go on")
            return {"FINISHED"}
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        w = self._worker
        if w is not None and w.done:
            if w.error is not None:
                self._end_modal(context)
                self.report({"ERROR"}, f"Strip '{w.job.strip_name}': {w.error}")
                return {"FINISHED"} if run.done else {"CANCELLED"}
            run.place(w.job, run.jobs[len(run.done)][1], w.curves)
            self._next()
            w = self._worker
        if w is None:
            self._end_modal(context)
            self.report({"INFO"}, run.finish())
            return {"FINISHED"}
        fraction = (len(run.done) + w.clock.fraction) / run.total
        gen = context.scene.voice2face.generation
        gen.progress, gen.status = fraction, f"line {len(run.done) + 1}/{run.total} '{w.job.strip_name}'"
        modal.show(context, int(100 * fraction), f"Generate All: {gen.status} {w.clock.stage}, "
                   f"{100 * fraction:.0f}% (Esc to stop; finished lines are kept)")
        return {"RUNNING_MODAL"}

    def _end_modal(self, context) -> None:
        finish_loading()  # with no line to generate, no worker waited for it
        modal.end(self, context)
        gen = context.scene.voice2face.generation
        gen.progress, gen.status = -1.0, ""

    def cancel(self, context):
        if self._worker is not None:
            self._worker.cancel()
        self._end_modal(context)
