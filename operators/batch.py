"""The Blender half of the headless batch (`scripts/batch.py`): scene, targets, Actions, output .blend.

The curve files written by `core.batch` are the source of truth: the .blend is built from them
(every finished line of the run, including lines finished by earlier runs, other workers or
other cluster jobs), so it always matches the curve files and needs no merging of partial
.blend files.
"""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import bpy
import numpy as np

from ..core.runtime import name_map
from ..core.runtime.batch import Line, Problem, read_curves
from ..core.runtime.files import article
from ..core.runtime.retime import curves_at_times
from . import character as character_fit
from . import keying, sound, targets
from .blender_head import build_template_head


def open_scene(scene_path: str | Path | None) -> bpy.types.Scene:
    """The scene to key into: `scene_path` if given, else the file Blender was started with
    (`blender --background scene.blend …`), else an empty scene."""
    if scene_path:
        bpy.ops.wm.open_mainfile(filepath=str(scene_path))
    elif not bpy.data.filepath:
        bpy.ops.wm.read_factory_settings(use_empty=True)
    return bpy.context.scene


def _face_channel_count(obj: bpy.types.Object) -> int:
    """How many controls of a naming convention (ARKit, _L/_R, visemes...) the mesh's keys have."""
    keys = obj.data.shape_keys if obj.type == "MESH" else None
    return 0 if keys is None else len({r.control for r in name_map.detect(keys.key_blocks.keys())[1]})


def default_head(scene, log: Callable[[str], None] = print) -> bpy.types.Object:
    """The panel's head, else the mesh with the most face controls (the largest of those: an avatar's
    teeth and eyes carry the head's keys too), else a new template head."""
    settings = getattr(scene, "voice2face", None)
    if settings is not None and settings.head is not None:
        return settings.head
    heads = sorted((o for o in scene.objects if _face_channel_count(o)),
                   key=lambda o: (-_face_channel_count(o), -len(o.data.vertices), o.name))
    if heads:
        return heads[0]
    head, _, _ = build_template_head(bpy.context)
    log(f"no head in the scene: added the template head '{head.name}'")
    return head


def character(scene, name: str, log: Callable[[str], None] = print) -> targets.Character:
    """The character whose head mesh is object `name` ("" = `default_head`); LookupError if unusable."""
    if name:
        head = scene.objects.get(name)
        if head is None:
            raise LookupError(f"target object '{name}' is not in scene '{scene.name}'")
        if head.type != "MESH":
            raise LookupError(f"target '{name}' is {article(head.type.lower())}, not the head mesh")
    else:
        head = default_head(scene, log)
    settings = getattr(scene, "voice2face", None)
    rig = targets.find_rig(head)
    tongue = settings.tongue if settings is not None and settings.head in (None, head) else None
    return targets.Character(head, tongue or targets.find_tongue(head, rig), rig)


def key_curves(line_id: str, doc: dict, plan: targets.KeyPlan, scene) -> bpy.types.Action:
    """Key a curve document onto the character's planned targets (its name map, meshes in sync):
    one Action 'V2F_<line>' with a fake user, starting at the scene's first frame, at the scene's
    frame rate."""
    fps = sound.scene_fps(scene)
    n = max(1, math.ceil(doc["audio"]["seconds"] * fps))
    values = curves_at_times(np.asarray(doc["values"], np.float32), np.arange(n) / fps, float(doc["fps"]))
    by_name = dict(zip(doc["channels"], values.T))
    frames = scene.frame_start + np.arange(n, dtype=np.float64)
    values = plan.values(by_name)
    action, _ = keying.key_line(line_id, [t for t in plan.targets if t.channel in values], frames, values,
                                fake_user=True, owner=plan.character.head.name)
    return action


def build_blend(items: list[tuple[Line, Path]], out_blend: Path, scene_path: str | Path | None, default_target: str,
                log: Callable[[str], None] = print) -> tuple[int, list[Problem], str]:
    """Key every (line, curve file) into the scene and save it as `out_blend`.

    Returns (Actions keyed, the lines that could not be keyed, and why the .blend could not be
    opened or saved, or ""). A damaged curve file fails its line, never the run.
    """
    try:
        scene = open_scene(scene_path)
    except RuntimeError as e:
        return 0, [], f"cannot open the scene {scene_path}: {_first_line(e)}"
    problems: list[Problem] = []
    resolved: dict[str, targets.KeyPlan | Exception] = {}
    keyed = 0
    for line, curve_path in items:
        name = line.target or default_target
        if name not in resolved:
            try:
                ch = character(scene, name, log)
                plan = character_fit.plan_keys(bpy.context, ch)  # through its fit if the head has one
                targets.use_euler_jaw(plan.targets)
                for text in plan.report_lines():
                    log(text)
                resolved[name] = plan
            except LookupError as e:
                resolved[name] = e
        r = resolved[name]
        if isinstance(r, Exception):
            problems.append(Problem(line.id, line.source or str(line.audio), str(r)))
            continue
        try:
            key_curves(line.id, read_curves(curve_path), r, scene)
            keyed += 1
        except (ValueError, KeyError) as e:
            problems.append(Problem(line.id, str(curve_path), f"not keyed: {e}"))
    try:
        out_blend.parent.mkdir(parents=True, exist_ok=True)
        bpy.ops.wm.save_as_mainfile(filepath=str(out_blend), copy=True)
    except (OSError, RuntimeError) as e:
        return 0, problems, f"cannot save {out_blend} ({_first_line(e)}); the curve files are complete"
    return keyed, problems, ""


def _first_line(err: Exception) -> str:
    """bpy.ops errors repeat 'Error: ' and end in a newline."""
    text = str(err).strip().splitlines()
    return (text[0] if text else type(err).__name__).removeprefix("Error: ")
