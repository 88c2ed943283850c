"""Which of a character's shape keys and bones receive which template rig channel.

Template channels carry ARKit names, so a head with ARKit shape keys is matched by name. The
jaw goes to the armature's `jaw` bone when there is one (rotation X, value 1 = JAW_MAX_ANGLE),
otherwise to a `jawOpen` shape key. Tongue channels go to the tongue mesh's shape keys (or the
head's, for heads that carry the tongue in one mesh). Unmatched channels are reported, never guessed.
"""
from __future__ import annotations

from dataclasses import dataclass

import bpy

from ..core.head import channels
from ..core.runtime.files import article
from .keying import ChannelTarget


@dataclass
class Character:
    head: bpy.types.Object
    tongue: bpy.types.Object | None
    rig: bpy.types.Object | None


def find_rig(head: bpy.types.Object) -> bpy.types.Object | None:
    """The armature deforming the head (its Armature modifier), or its armature parent."""
    for mod in head.modifiers:
        if mod.type == "ARMATURE" and mod.object is not None:
            return mod.object
    parent = head.parent
    return parent if parent is not None and parent.type == "ARMATURE" else None


def find_tongue(head: bpy.types.Object, rig: bpy.types.Object | None) -> bpy.types.Object | None:
    """Another mesh with tongue shape keys that the head's armature deforms (or parents)."""
    if rig is None:
        return None
    for obj in bpy.data.objects:
        keys = obj.data.shape_keys if obj.type == "MESH" and obj is not head else None
        if keys is not None and any(n in keys.key_blocks for n in channels.TONGUE_CHANNELS) \
                and (obj.parent == rig or find_rig(obj) == rig):
            return obj
    return None


def character_from(settings, context) -> Character:
    """The head from the panel (or the active object), its tongue and armature (set, or found)."""
    head = settings.head or context.active_object
    if head is None or head.type != "MESH":
        what = "nothing is selected" if head is None else f"'{head.name}' is {article(head.type.lower())}"
        raise LookupError(f"No head to animate: {what}. Select the character's head mesh "
                          "(or add one with Add Template Head) and set it in the Voice2Face panel")
    rig = settings.rig or find_rig(head)
    return Character(head, settings.tongue or find_tongue(head, rig), rig)


def _shape_key_targets(obj: bpy.types.Object | None, names: tuple[str, ...]) -> list[ChannelTarget]:
    keys = obj.data.shape_keys if obj is not None and obj.type == "MESH" else None
    if keys is None:
        return []
    esc = bpy.utils.escape_identifier
    return [ChannelTarget(n, keys, f'key_blocks["{esc(n)}"].value') for n in names if n in keys.key_blocks]


def resolve_targets(ch: Character) -> tuple[list[ChannelTarget], list[str]]:
    """Targets for every channel the character has, and the names of the channels it lacks."""
    face_keys = tuple(n for n in channels.FACE_CHANNELS if n != channels.JAW_CHANNEL)
    targets = _shape_key_targets(ch.head, face_keys)
    if ch.rig is not None and channels.JAW_BONE in ch.rig.pose.bones:
        esc = bpy.utils.escape_identifier(channels.JAW_BONE)
        targets.append(ChannelTarget(channels.JAW_CHANNEL, ch.rig, f'pose.bones["{esc}"].rotation_euler', 0,
                                     channels.JAW_MAX_ANGLE, channels.JAW_BONE))
    else:
        targets += _shape_key_targets(ch.head, (channels.JAW_CHANNEL,))
    tongue_targets = _shape_key_targets(ch.tongue, channels.TONGUE_CHANNELS)
    if not tongue_targets:
        tongue_targets = _shape_key_targets(ch.head, channels.TONGUE_CHANNELS)
    targets += tongue_targets
    have = {t.channel for t in targets}
    missing = [c for c in channels.FACE_CHANNELS + channels.TONGUE_CHANNELS if c not in have]
    return targets, missing


def use_euler_jaw(targets: list[ChannelTarget]) -> None:
    """Keyed rotation_euler only drives a bone in an Euler mode (the default is quaternion)."""
    for t in targets:
        if t.channel == channels.JAW_CHANNEL and isinstance(t.idb, bpy.types.Object):
            t.idb.pose.bones[channels.JAW_BONE].rotation_mode = "XYZ"
