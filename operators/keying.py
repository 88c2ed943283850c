"""Writing rig curves into Blender: one layered Action per line, a slot per animated datablock.

Keys are written in bulk (`keyframe_points.add` + `foreach_set`), ~550x faster than
`keyframe_insert` (BLENDER_NOTES.md).
"""
from __future__ import annotations

from dataclasses import dataclass

import bpy
import numpy as np
from bpy_extras import anim_utils

OWNER_PROP = "voice2face_line"  # marks Actions this add-on made, with the line they belong to


@dataclass(frozen=True)
class ChannelTarget:
    """Where one template rig channel is keyed on the user's character."""

    channel: str
    idb: bpy.types.ID  # the Key datablock (shape keys) or the armature Object (bones)
    data_path: str
    index: int = 0
    scale: float = 1.0
    group: str = "Voice2Face"
    bone: str = ""  # the pose bone keyed, for bone targets (its rotation mode must be Euler)


def line_action_name(line: str) -> str:
    return f"V2F_{line}"


def find_line_action(line: str) -> bpy.types.Action | None:
    act = bpy.data.actions.get(line_action_name(line))
    return act if act is not None and act.get(OWNER_PROP) == line else None


def _other_users(act: bpy.types.Action, idbs: list[bpy.types.ID]) -> int:
    """Users of `act` besides its fake user and the active-Action slots of `idbs` (other heads, NLA strips)."""
    mine = sum(1 for idb in idbs if idb.animation_data is not None and idb.animation_data.action == act)
    return act.users - int(act.use_fake_user) - mine


def key_line(line: str, targets: list[ChannelTarget], frames: np.ndarray, values: dict[str, np.ndarray],
             fake_user: bool = False, owner: str = "") -> tuple[bpy.types.Action, list[str]]:
    """Key `values[t.channel] * t.scale` at `frames` on every target, in a new Action for `line`.

    Several targets may share a channel: a head's teeth and beard are keyed in sync with it, in
    the same Action. This add-on's previous Action for the line (by name, or assigned to these
    targets) is replaced, but only where nothing else uses it: an Action that also animates
    another head keyed from the same strip (or sits in an NLA strip) is kept, and the new one is
    named `V2F_<line>_<owner>`. An Action the user had assigned is kept, given a fake user so that
    it survives saving, and its name returned.
    """
    idbs = list({t.idb.as_pointer(): t.idb for t in targets}.values())
    candidates = {a.as_pointer(): a for a in [find_line_action(line)] + [
        idb.animation_data.action for idb in idbs if idb.animation_data is not None]
        if a is not None and a.get(OWNER_PROP) == line}
    for act in candidates.values():
        if _other_users(act, idbs) <= 0:
            bpy.data.actions.remove(act)
    name = line_action_name(line)
    if name in bpy.data.actions and owner:
        name = f"{name}_{owner}"
    act = bpy.data.actions.new(name)
    act[OWNER_PROP] = line
    act.use_fake_user = fake_user
    kept: list[str] = []
    slots: dict[int, tuple[bpy.types.ActionSlot, object]] = {}
    for t in targets:
        key = t.idb.as_pointer()
        if key not in slots:
            kept += _assign(act, t.idb, slots)
        _write_curve(slots[key][1], t, frames, values[t.channel] * t.scale)
    return act, kept


def _assign(act: bpy.types.Action, idb: bpy.types.ID, slots: dict) -> list[str]:
    ad = idb.animation_data or idb.animation_data_create()
    kept = []
    if ad.action is not None and ad.action != act and ad.action.get(OWNER_PROP) is None:
        ad.action.use_fake_user = True
        kept.append(ad.action.name)
    slot = act.slots.new(id_type=idb.id_type, name=idb.name)
    ad.action = act
    ad.action_slot = slot
    slots[idb.as_pointer()] = (slot, anim_utils.action_ensure_channelbag_for_slot(act, slot))
    return kept


def _write_curve(channelbag, t: ChannelTarget, frames: np.ndarray, values: np.ndarray) -> None:
    fc = channelbag.fcurves.ensure(t.data_path, index=t.index, group_name=t.group)
    fc.keyframe_points.add(len(frames))
    co = np.empty(2 * len(frames), np.float32)
    co[0::2], co[1::2] = frames, values
    fc.keyframe_points.foreach_set("co", co)
    interp = bpy.types.Keyframe.bl_rna.properties["interpolation"].enum_items["LINEAR"].value
    fc.keyframe_points.foreach_set("interpolation", np.full(len(frames), interp, np.int32))
    fc.update()


def read_curves(idb: bpy.types.ID, frames: np.ndarray) -> dict[tuple[str, int], np.ndarray]:
    """Evaluate every F-Curve of the datablock's assigned slot at `frames` (no depsgraph)."""
    ad = idb.animation_data
    if ad is None or ad.action is None or ad.action_slot is None:
        return {}
    cb = anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot)
    if cb is None:
        return {}
    return {(fc.data_path, fc.array_index): np.array([fc.evaluate(float(f)) for f in frames], np.float32)
            for fc in cb.fcurves}
