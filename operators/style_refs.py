"""Reference performances -> latent optimization clips, and scene style presets (the bpy side).

A reference is an Action (the artist's corrected take), its audio (a sound strip or a file) and a
scene frame range. Its F-Curves are evaluated (no depsgraph) at the scene times of the model's
30 fps frames inside the range, turned into template rig values (by the head's channel mapping,
else by channel name), and handed to core.latent, which runs them through the rig function.
Everything is checked before the scene is touched.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass

import bpy
import numpy as np

from ..core.head import channels
from ..core.runtime import audio
from ..core.runtime.style import Clip, RigCorrection, clip_from_rig
from ..weights_io.presets import Preset
from . import sound, targets
from .settings import unique_name

_KEY_PATH = re.compile(r'^key_blocks\["((?:[^"\\]|\\.)*)"\]\.value$')
_JAW_PATH = f'pose.bones["{channels.JAW_BONE}"].rotation_euler'


@dataclass
class ReferenceClip:
    clip: Clip
    label: str
    n_frames: int
    channels_found: int
    filled: list[str]  # face channels the Action lacks, filled from the neutral generation
    samples: np.ndarray | None = None  # the reference's 16 kHz audio
    first_frame: int = 0               # model frame (30 fps) of values[0]
    values: np.ndarray | None = None   # (n_frames, P) template face rig values read from the Action


def action_channelbags(action: bpy.types.Action):
    for layer in action.layers:
        for strip in layer.strips:
            yield from strip.channelbags


def _head_mapping(settings, context) -> dict[tuple[str, str, int], tuple[str, float]]:
    """(slot id type, data path, index) -> (face channel, scale) from the head's targets, when there is a head."""
    try:
        character = targets.character_from(settings, context)
    except LookupError:
        return {}
    chans, _ = targets.resolve_targets(character)
    return {(t.idb.id_type if hasattr(t.idb, "id_type") else "OBJECT", t.data_path, t.index): (t.channel, t.scale)
            for t in chans if t.channel in channels.FACE_CHANNELS}


def face_fcurves(action: bpy.types.Action, mapping: dict) -> dict[str, tuple[bpy.types.FCurve, float]]:
    """Face channel -> (F-Curve, scale) of the Action: the head's mapping first, then template names."""
    found: dict[str, tuple[bpy.types.FCurve, float]] = {}
    for cb in action_channelbags(action):
        id_type = cb.slot.target_id_type if cb.slot is not None else "UNSPECIFIED"
        for fc in cb.fcurves:
            hit = mapping.get((id_type, fc.data_path, fc.array_index))
            if hit is None:
                m = _KEY_PATH.match(fc.data_path)
                if m and fc.array_index == 0:
                    name = m.group(1).replace('\\"', '"').replace("\\\\", "\\")
                    if name in channels.FACE_CHANNELS:
                        hit = (name, 1.0)
                elif fc.data_path == _JAW_PATH and fc.array_index == 0:
                    hit = (channels.JAW_CHANNEL, channels.JAW_MAX_ANGLE)
            if hit is not None and hit[0] not in found and len(fc.keyframe_points):
                found[hit[0]] = (fc, hit[1])
    return found


def _reference_audio(scene, ref, label: str) -> tuple[np.ndarray, float, float]:
    """Samples, and (frame, seconds) such that audio time at scene frame f is (f - frame) / fps + seconds."""
    if ref.audio_source == "STRIP":
        se = scene.sequence_editor
        strip = se.strips_all.get(ref.strip) if se and ref.strip else None
        if strip is None:
            raise LookupError(f"{label}: no sound strip named '{ref.strip}' in scene '{scene.name}'"
                              if ref.strip else f"{label}: choose its sound strip (or a file)")
        if strip.type != "SOUND":
            raise LookupError(f"{label}: strip '{strip.name}' is not a sound strip")
        return sound.strip_samples(strip), float(strip.frame_start), float(strip.sound_offset)
    if not ref.filepath:
        raise LookupError(f"{label}: choose its audio file (or a sound strip)")
    return audio.load_audio(bpy.path.abspath(ref.filepath)), float(ref.audio_frame), 0.0


def reference_clip(context, ref, model, index: int = 0, neutral_z: np.ndarray | None = None) -> ReferenceClip:
    """Read one reference into a Clip; LookupError/AudioError say what is wrong (nothing is changed)."""
    scene, settings = context.scene, context.scene.voice2face
    act = ref.action
    label = f"Reference {index + 1}" + (f" ('{act.name}')" if act is not None else "")
    if act is None:
        raise LookupError(f"{label}: choose its Action")
    curves = face_fcurves(act, _head_mapping(settings, context))
    if not curves:
        raise LookupError(f"{label}: Action '{act.name}' has none of the model's face channels (shape keys "
                          f"{', '.join(channels.FACE_SHAPE_KEYS[:3])}…, or the '{channels.JAW_BONE}' bone rotation)")
    if ref.frame_end <= ref.frame_start:
        raise LookupError(f"{label}: the frame range {ref.frame_start}-{ref.frame_end} is empty")
    keys = [fc.keyframe_points for fc, _ in curves.values()]
    lo = min(k[0].co[0] for k in keys)
    hi = max(k[-1].co[0] for k in keys)
    if ref.frame_start < lo - 1e-3 or ref.frame_end > hi + 1e-3:
        raise LookupError(f"{label}: frames {ref.frame_start}-{ref.frame_end} are outside the Action, which is "
                          f"keyed over frames {lo:g}-{hi:g}")
    samples, audio_frame, audio_offset = _reference_audio(scene, ref, label)
    fps = sound.scene_fps(scene)
    t_start = (ref.frame_start - audio_frame) / fps + audio_offset
    t_end = (ref.frame_end - audio_frame) / fps + audio_offset
    duration = len(samples) / audio.SAMPLE_RATE
    if t_start < -1e-6 or t_end > duration + 1e-6:
        raise LookupError(f"{label}: the audio is shorter than the range: frames {ref.frame_start}-{ref.frame_end} "
                          f"need audio from {t_start:.2f} s to {t_end:.2f} s, the audio has {duration:.2f} s")
    n_audio = int(math.floor(duration * channels.FPS))  # model frames with audio under them (conservative)
    t0 = max(0, int(math.ceil(t_start * channels.FPS - 1e-6)))
    t1 = min(n_audio - 1, int(math.floor(t_end * channels.FPS + 1e-6)))
    if t1 - t0 + 1 < 3:
        raise LookupError(f"{label}: the range {ref.frame_start}-{ref.frame_end} is too short (under 3 model frames)")
    model_t = np.arange(t0, t1 + 1) / channels.FPS
    scene_f = (model_t - audio_offset) * fps + audio_frame
    values = np.zeros((len(scene_f), len(channels.FACE_CHANNELS)), np.float32)
    filled = [c for c in channels.FACE_CHANNELS if c not in curves]
    if filled:
        from ..core.runtime.inference import generate
        z = neutral_z if neutral_z is not None else model.presets.get("neutral")
        gen = generate(model, samples, z).face
        values[:] = gen[t0:t1 + 1]
    for name, (fc, scale) in curves.items():
        i = channels.FACE_CHANNELS.index(name)
        values[:, i] = [fc.evaluate(float(f)) / scale for f in scene_f]
    values = np.clip(values, 0.0, 1.0)
    clip = clip_from_rig(samples, model, values, t0)
    return ReferenceClip(clip, label, len(values), len(curves), filled, samples, t0, values)


def selected_clips(context, model) -> list[ReferenceClip]:
    settings = context.scene.voice2face
    chosen = [(i, r) for i, r in enumerate(settings.references) if r.use]
    if not chosen:
        raise LookupError("No reference selected: add reference clips (Action + audio + range) in the Style "
                          "References list and tick the ones to optimize on")
    return [reference_clip(context, r, model, i) for i, r in chosen]


# ---------------------------------------------------------------------------- scene presets
def _correction(p) -> RigCorrection | None:
    if len(p.gain) != len(channels.FACE_CHANNELS) or len(p.bias) != len(channels.FACE_CHANNELS):
        return None
    return RigCorrection(np.array([f.value for f in p.gain], np.float32), np.array([f.value for f in p.bias], np.float32))


def scene_preset_map(settings) -> dict[str, Preset]:
    return {p.name: Preset(p.name, np.array([f.value for f in p.z], np.float32), p.model, correction=_correction(p))
            for p in settings.scene_presets}


def store_preset(settings, preset: Preset, info: str = "", mse: tuple[float, float] = (-1.0, -1.0)) -> str:
    """Add the preset to the scene (a new unique name if taken, bundled names included); returns its name."""
    from ..weights_io.presets import available_presets
    taken = set(available_presets(settings.bundle_dir)) | {p.name for p in settings.scene_presets}
    name = unique_name(preset.name.strip() or "style", taken)
    item = settings.scene_presets.add()
    item.name = name
    item.prev_name = name
    item.model = preset.model
    item.info = info
    item.mse_zero, item.mse_after = mse
    for x in np.asarray(preset.z, np.float32):
        item.z.add().value = float(x)
    if preset.correction is not None and not preset.correction.is_identity():
        for coll, arr in ((item.gain, preset.correction.gain), (item.bias, preset.correction.bias)):
            for x in np.asarray(arr, np.float32):
                coll.add().value = float(x)
    settings.active_preset = len(settings.scene_presets) - 1
    return name


# ---------------------------------------------------------------------------- one-click reference
def head_action(settings, context) -> bpy.types.Action | None:
    """The Action animating the head's face (shape keys), else its armature's."""
    character = targets.character_from(settings, context)
    keys = character.head.data.shape_keys
    for idb in (keys, character.rig, character.head):
        ad = getattr(idb, "animation_data", None) if idb is not None else None
        if ad is not None and ad.action is not None:
            return ad.action
    return None


def strip_under(scene, frame: int):
    """The sound strip under the frame (the active one first), else the active sound strip."""
    se = scene.sequence_editor
    if se is None:
        return None
    active = se.active_strip
    sounds = [s for s in se.strips_all if s.type == "SOUND" and not s.mute]
    under = [s for s in sounds if s.frame_final_start <= frame < s.frame_final_end]
    if active in under:
        return active
    if under:
        return under[0]
    return active if active is not None and active.type == "SOUND" else (sounds[0] if sounds else None)
