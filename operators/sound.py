"""A sound strip's audio as 16 kHz mono samples, and the audio time of each scene frame."""
from __future__ import annotations

import bpy
import numpy as np

from ..core.runtime import audio


def strip_samples(strip) -> np.ndarray:
    """Decode the strip's sound (packed or on disk; anything Blender plays). Raises AudioError."""
    sound = strip.sound
    if sound is None:
        raise audio.AudioError(f"Sound strip '{strip.name}' has no sound datablock; re-add the audio file")
    if sound.packed_file is not None:
        return audio.decode_bytes(bytes(sound.packed_file.data), source=f"packed sound '{sound.name}'")
    return audio.load_audio(bpy.path.abspath(sound.filepath, library=sound.library))


def scene_fps(scene) -> float:
    """The scene's frame rate in frames per second (29.97 is 30000 / 1001: fps / fps_base)."""
    return scene.render.fps / scene.render.fps_base


def strip_frames(strip, scene) -> tuple[np.ndarray, np.ndarray]:
    """Scene frames the strip covers (trim included) and the audio time in seconds at each."""
    fps = scene_fps(scene)
    frames = np.arange(strip.frame_final_start, strip.frame_final_end, dtype=np.float64)
    return frames, (frames - strip.frame_start) / fps + strip.sound_offset
