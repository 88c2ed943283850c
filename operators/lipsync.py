"""Generate lip sync for one sound strip: the bpy glue between a strip, the model and the keys.

Everything that can fail (strip, head, channels, audio, model) is checked before the scene is
touched, so a refused input leaves the scene as it was.
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import bpy

from ..core.head import channels
from ..core.runtime.files import article
from ..core.runtime.lines import LINE_CHANNELS, line_curves
from ..core.runtime.retime import curves_at_times
from ..weights_io.bundle import BUNDLED, cached_bundle
from ..weights_io.presets import choose_style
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

    def summary(self) -> str:
        msg = (f"Keyed {self.n_frames} frames x {self.n_channels} channels into '{self.action.name}' "
               f"in {self.seconds:.2f} s" + (f", style {self.style}" if self.style else ""))
        if self.missing:
            msg += f"; the character lacks {len(self.missing)} channels ({', '.join(self.missing[:4])}…)"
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


def generate_for_strip(context, strip_name: str = "") -> LipSyncResult:
    t0 = time.perf_counter()
    scene, settings = context.scene, context.scene.voice2face
    strip = sound_strip(scene, strip_name)
    character = targets.character_from(settings, context)
    chans, missing = targets.resolve_targets(character)
    if not chans:
        raise LookupError(f"'{character.head.name}' has none of the model's channels: add ARKit-named shape "
                          f"keys (e.g. {', '.join(channels.FACE_CHANNELS[:3])}) or a 'jaw' bone")
    samples = sound.strip_samples(strip)
    model = cached_bundle(settings.bundle_dir or BUNDLED)
    style = scene_style(settings, model)
    transcript = strip.voice2face_transcript.strip() or None
    curves = line_curves(model, samples, style, settings.lip_seals.lower(), transcript)
    frames, times = sound.strip_frames(strip, scene)
    by_name = dict(zip(LINE_CHANNELS, curves_at_times(curves, times).T))
    targets.use_euler_jaw(chans)
    action, kept = keying.key_line(strip.name, chans, frames, by_name)
    return LipSyncResult(action, len(frames), len(chans), missing, kept, time.perf_counter() - t0, style.label)


def scene_style(settings, model):
    """The scene's style choice (preset, blend, intensity) as a z and an intensity; PresetError if unusable."""
    from .style_refs import scene_preset_map
    return choose_style(model, settings.style_name, scene_preset_map(settings), settings.style_blend_name,
                        settings.style_blend, settings.intensity)
