"""Style latent presets: the named z vectors a generation uses (bpy-free).

Two kinds: *bundled* presets live in the model bundle's manifest ("presets"); *scene* presets are
made by the user (Optimize Style), stored in the .blend, and carry the fingerprint of the model
they were optimized for (`bundle.model_fingerprint`). A preset travels as a small JSON file:

    {"format": "voice2face-preset", "version": 1, "name": "...", "z": [...], "model": "<fingerprint>",
     "rig_gain": [...], "rig_bias": [...]}          (the last two optional: a RigCorrection per face channel)

A z only means something to the decoder it was optimized with, so a preset for another model is
refused, on import and on use, naming the file (or preset) and both fingerprints.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

import numpy as np

from ..core.head.channels import FACE_CHANNELS
from ..core.runtime.files import VERSION_KEY, read_json_file, write_atomic
from ..core.runtime.style import (
    MAX_INTENSITY,
    RigCorrection,
    StyleChoice,
    blend_corrections,
    style_latent,
)
from .bundle import BUNDLED, cached_bundle, model_fingerprint

FORMAT = "voice2face-preset"
VERSION = 1


class PresetError(LookupError):
    """A style preset that cannot be used; the message says which one and why."""


@dataclass
class Preset:
    name: str
    z: np.ndarray
    model: str                  # fingerprint of the model it was optimized for
    info: dict = field(default_factory=dict)  # e.g. reconstruction errors, references used
    correction: RigCorrection | None = None   # rig-space gain/offset fitted after z (None = identity)


def available_presets(bundle_dir: str = "") -> list[str]:
    """Preset names of a bundle, [] when it cannot be loaded (the UI must still draw)."""
    try:
        return sorted(cached_bundle(bundle_dir or BUNDLED).presets)
    except (ValueError, OSError, ImportError):
        return []


def check_preset(model, preset: Preset, where: str = "") -> None:
    """Refuse a preset made for another model (or with the wrong latent size)."""
    what = where or f"style preset '{preset.name}'"
    fp = model_fingerprint(model)
    if preset.model != fp:
        raise PresetError(f"{what} was optimized for another model (fingerprint {preset.model!r}); the current "
                          f"model's is {fp!r}. Optimize the style again with this model")
    if preset.z.shape != (model.face.cfg.z_dim,):
        raise PresetError(f"{what} has {preset.z.size} latent values, the model needs {model.face.cfg.z_dim}")


def lookup(model, name: str, scene_presets: Mapping[str, Preset] | None = None) -> np.ndarray:
    """z of a scene preset (checked against the model) or else of a bundled preset."""
    return lookup_preset(model, name, scene_presets).z


def lookup_preset(model, name: str, scene_presets: Mapping[str, Preset] | None = None) -> Preset:
    """A scene preset (checked against the model) or else a bundled one, with its rig correction."""
    scene_presets = scene_presets or {}
    if name in scene_presets:
        p = scene_presets[name]
        check_preset(model, p)
        return p
    if name in model.presets:
        return Preset(name, model.presets[name], model_fingerprint(model),
                      correction=model.preset_corrections.get(name))
    if name == "neutral":  # a bundle without presets: Generate's old default
        return Preset(name, np.zeros(model.face.cfg.z_dim, np.float32), model_fingerprint(model))
    have = sorted(model.presets) + sorted(scene_presets)
    raise PresetError(f"Style preset '{name}' does not exist (available: {', '.join(have)})")


def choose_style(model, preset: str, scene_presets: Mapping[str, Preset] | None = None, blend_with: str = "",
                 blend: float = 0.0, intensity: float = 1.0) -> StyleChoice:
    """What Generate uses: z = (1 - blend) z(preset) + blend z(blend_with), and the output intensity.

    blend 0 (or no second preset) is exactly the first preset; blend 1 exactly the second.
    intensity scales the rig output around rest (core.runtime.style.apply_intensity).
    """
    p1 = lookup_preset(model, preset, scene_presets)
    label, n = preset, len(FACE_CHANNELS)
    if blend_with and blend > 0.0:
        p2 = lookup_preset(model, blend_with, scene_presets)
        z = style_latent(p1.z, p2.z, blend)
        corr = blend_corrections(p1.correction, p2.correction, blend, n)
        label = f"{preset}·{blend_with} {blend:.2f}" if blend < 1.0 else blend_with
    else:
        z = style_latent(p1.z)
        corr = p1.correction or RigCorrection.identity(n)
    k = float(intensity)
    if not math.isfinite(k) or not 0.0 <= k <= MAX_INTENSITY:
        raise PresetError(f"Intensity {intensity} is outside [0, {MAX_INTENSITY:g}]")
    if k != 1.0:
        label += f" ×{k:.2f}"
    return StyleChoice(z, k, label, None if corr.is_identity() else corr)


# ---------------------------------------------------------------------------- JSON files
def preset_to_json(preset: Preset) -> str:
    data = {"format": FORMAT, VERSION_KEY: VERSION, "name": preset.name,
            "z": [float(x) for x in np.asarray(preset.z, np.float32)], "model": preset.model}
    if preset.correction is not None and not preset.correction.is_identity():
        data["face_channels"] = list(FACE_CHANNELS)
        data["rig_gain"] = [float(x) for x in preset.correction.gain]
        data["rig_bias"] = [float(x) for x in preset.correction.bias]
    if preset.info:
        data["info"] = preset.info
    return json.dumps(data, indent=1)


def save_preset(preset: Preset, path: str | Path) -> Path:
    path = Path(path)
    if path.suffix.lower() != ".json":
        path = path.with_suffix(".json")
    path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, preset_to_json(preset).encode())
    return path


def load_preset(path: str | Path, model=None) -> Preset:
    """Read a preset file; with `model`, also refuse one made for another model. PresetError names
    the file and the field."""
    data = read_json_file(path, FORMAT, VERSION, "Voice2Face style preset", PresetError,
                          hint="export the preset again")
    name = data.string("name", nonempty=True)
    fp = data.string("model")
    z = data.numbers("z")
    if not z.size:
        raise data.fail("z", "is empty")
    correction = None
    if "rig_gain" in data or "rig_bias" in data:
        if data.strings("face_channels") != list(FACE_CHANNELS):
            raise data.fail("face_channels", "differs from this add-on's template rig")
        n = len(FACE_CHANNELS)
        correction = RigCorrection(data.numbers("rig_gain", n), data.numbers("rig_bias", n))
    info = data.get("info")
    preset = Preset(name.strip(), z, fp, info if isinstance(info, dict) else {}, correction)
    if model is not None:
        check_preset(model, preset, where=str(path))
    return preset
