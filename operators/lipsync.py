"""Generate lip sync for one sound strip: the bpy glue between a strip, the model and the keys.

Everything that can fail (strip, head, channels, audio, model) is checked before the scene is
touched, so a refused input leaves the scene as it was. Three steps, so that the modal operator can
run the middle one off Blender's UI thread: `gather` (reads the scene, checks), `compute` (bpy-free:
the core use case `line_curves`), `key` (writes the Action). `generate_for_strip` runs them in order.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import bpy
import numpy as np

from ..core.runtime.files import article
from ..core.runtime.lines import LINE_CHANNELS, line_curves
from ..core.runtime.lip_seals import DEFAULT_LIP_SEALS
from ..core.runtime.retime import curves_at_times
from ..weights_io.bundle import BUNDLED, cached_bundle
from ..weights_io.presets import choose_style
from . import character as character_fit
from . import keying, sound, targets


@dataclass
class LipSyncResult:
    action: bpy.types.Action
    n_frames: int
    n_channels: int
    missing: list[str]
    kept: list[str]
    seconds: float
    style: str = ""
    plan: targets.KeyPlan | None = None
    muted: str = ""  # the strip's name when it is muted: keyed all the same, and said

    def details(self) -> list[str]:
        """The full report: every channel keyed, mapped or missing, and where (for the Info log)."""
        return self.plan.report_lines() if self.plan is not None else []

    def summary(self) -> str:
        head = f" of '{self.plan.character.head.name}'" if self.plan is not None else ""
        msg = (f"Keyed {self.n_frames} frames x {self.n_channels} channels{head} into '{self.action.name}' "
               f"in {self.seconds:.2f} s" + (f", style {self.style}" if self.style else ""))
        if self.missing:
            msg += f"; {len(self.missing)} channels missing (listed in the Info log)"
        if self.muted:
            msg += f"; strip '{self.muted}' is muted (keyed all the same: unmute it to hear the line)"
        if self.kept:
            msg += f"; kept previous action(s) {', '.join(self.kept)} with a fake user"
        return msg


def sound_strip(scene, name: str = ""):
    """The named sound strip, or the active one; LookupError says what to do."""
    se = scene.sequence_editor
    if name:
        strip = se.strips_all.get(name) if se else None
        if strip is None:
            raise LookupError(f"No strip named '{name}' in scene '{scene.name}'")
    else:
        strip = se.active_strip if se else None
        if strip is None:
            raise LookupError("No sound strip: add the dialogue line to the Video Sequencer and make it the "
                              "active strip (or name it in the operator's Strip field)")
    if strip.type != "SOUND":
        raise LookupError(f"Strip '{strip.name}' is {article(strip.type.lower())} strip, not a sound strip")
    return strip


@dataclass
class LineJob:
    """One strip's line, gathered from the scene and checked: all `compute` and `key` need."""

    strip_name: str
    plan: targets.KeyPlan   # which controls of which meshes receive which channel (and the report)
    muted: bool
    samples: np.ndarray
    model: object
    style: object
    lip_seals: str
    transcript: str | None
    frames: np.ndarray
    times: np.ndarray


def gather(context, strip_name: str = "") -> LineJob:
    """Read and check the strip, the character and the model; raises (LookupError, AudioError, ...) with
    what to do, before anything in the scene changes."""
    scene, settings = context.scene, context.scene.voice2face
    strip = sound_strip(scene, strip_name)
    character = targets.character_from(settings, context)
    plan = character_fit.plan_keys(context, character)  # by name (or its Name Map) unless the head is fitted
    samples = sound.strip_samples(strip)
    model = cached_bundle(settings.bundle_dir or BUNDLED)
    style = scene_style(settings, model)
    transcript = strip.voice2face_transcript.strip() or None
    frames, times = sound.strip_frames(strip, scene)
    lip_seals = settings.lip_seals.lower() or DEFAULT_LIP_SEALS  # "": a .blend saved with a removed choice
    return LineJob(strip.name, plan, strip.mute, samples, model, style, lip_seals, transcript, frames, times)


def compute(job: LineJob, timings: dict | None = None, on_window=None) -> np.ndarray:
    """The line's rig curves at the model's rate (bpy-free: safe off the UI thread); `timings` and
    `on_window` as `line_curves` takes them."""
    return line_curves(job.model, job.samples, job.style, job.lip_seals, job.transcript, timings, on_window)


def key(job: LineJob, curves: np.ndarray, seconds: float) -> LipSyncResult:
    """Retime the curves to the strip's frames and key them into the line's Action."""
    by_name = dict(zip(LINE_CHANNELS, curves_at_times(curves, job.times).T))
    plan = job.plan
    targets.use_euler_jaw(plan.targets)
    action, kept = keying.key_line(job.strip_name, plan.targets, job.frames, plan.values(by_name),
                                   owner=plan.character.head.name)
    return LipSyncResult(action, len(job.frames), plan.n_channels, plan.missing, kept, seconds, job.style.label,
                         plan, job.strip_name if job.muted else "")


def generate_for_strip(context, strip_name: str = "") -> LipSyncResult:
    t0 = time.perf_counter()
    job = gather(context, strip_name)
    return key(job, compute(job), time.perf_counter() - t0)


def scene_style(settings, model):
    """The scene's style choice (preset, blend, intensity) as a z and an intensity; PresetError if unusable."""
    from .style_refs import scene_preset_map
    return choose_style(model, settings.style_name, scene_preset_map(settings), settings.style_blend_name,
                        settings.style_blend, settings.intensity)
