"""Which of a character's shape keys and bones receive the template rig channels, and how.

A character is a head mesh, the meshes that share its shape-key names (teeth, beard, eyes, lashes:
`key_sharing_meshes`), an optional separate tongue mesh and an optional armature. A name map
(`core.runtime.name_map`: the head's own Name Map rows, else the naming convention detected on its
keys) says which control each model channel drives with which gain. Every control is keyed on
every mesh of the character that has a shape key of that name, in sync, in the same Action; on the
meshes other than the head only where that key moves the mesh (a game avatar's eyes carry all 52
ARKit keys, but its mouth keys move none of their vertices). The jaw goes to the armature's `jaw`
bone when there is one (rotation X, value 1 = JAW_MAX_ANGLE). What the character lacks is reported,
never guessed; library data that would not keep its keys is refused.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import bpy
import numpy as np

from ..core.head import channels
from ..core.runtime import name_map
from ..core.runtime.files import article
from ..core.runtime.name_map import MapRow
from .keying import ChannelTarget

REPORT_WIDTH = 900  # characters per report line: Blender truncates a report past about 1 kB
MOVES = 1e-6  # metres: a shape key whose vertices all stay closer than this to its reference moves nothing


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


def _key_names(obj: bpy.types.Object | None) -> set[str]:
    keys = obj.data.shape_keys if obj is not None and obj.type == "MESH" else None
    if keys is None:
        return set()
    return {kb.name for kb in keys.key_blocks if kb != keys.reference_key}


def _same_character(obj: bpy.types.Object, head: bpy.types.Object, rig: bpy.types.Object | None) -> bool:
    """Deformed by the head's armature, or parented to the head."""
    return obj.parent == head or (rig is not None and (obj.parent == rig or find_rig(obj) == rig))


def key_sharing_meshes(head: bpy.types.Object) -> list[bpy.types.Object]:
    """Other meshes of the head's character whose shape keys carry some of the head's key names.

    Teeth, beard, eyes and lashes of a game avatar carry the head's ARKit keys so that one set of
    values drives them all; they must be keyed in sync with the head. "Of the head's character"
    means deformed by the head's armature or parented to the head, so a second character with
    the same key names is never one of them. Sorted by name.
    """
    names = _key_names(head)
    if not names:
        return []
    rig = find_rig(head)
    return sorted((o for o in bpy.data.objects if o.type == "MESH" and o != head and _same_character(o, head, rig)
                   and names & _key_names(o)), key=lambda o: o.name)


def find_tongue(head: bpy.types.Object, rig: bpy.types.Object | None) -> bpy.types.Object | None:
    """A separate tongue mesh of the head's character, only if it really is a tongue.

    A tongue is a mesh of the character that is not one of the key-sharing meshes (an eye or the
    teeth of an ARKit avatar carry `tongueOut` too), is not named like an eye, and has several
    tongue channels or 'tongue' in its name. Without one the tongue channels are keyed where the
    head's meshes carry them.
    """
    sharing = set(key_sharing_meshes(head))
    for obj in sorted(bpy.data.objects, key=lambda o: o.name):
        if obj.type != "MESH" or obj == head or obj in sharing or not _same_character(obj, head, rig):
            continue
        name = obj.name.lower()
        n_tongue = sum(c in _key_names(obj) for c in channels.TONGUE_CHANNELS)
        if "eye" not in name and n_tongue and (n_tongue >= 2 or "tongue" in name):
            return obj
    return None


def _named_or_active(context) -> bpy.types.Object | None:
    settings = getattr(context.scene, "voice2face", None)
    return getattr(settings, "head", None) or context.active_object


def chosen_head(context) -> bpy.types.Object | None:
    """The head the Voice2Face panel names, else the active object; None unless it is a mesh."""
    head = _named_or_active(context)
    return head if head is not None and head.type == "MESH" else None


def require_head(context, to: str, hint: str = "") -> bpy.types.Object:
    """`chosen_head`, or a LookupError that says what is chosen instead and what to do."""
    head = _named_or_active(context)
    if head is None or head.type != "MESH":
        what = "nothing is selected" if head is None else f"'{head.name}' is {article(head.type.lower())}"
        raise LookupError(f"No head to {to}: {what}. Select the character's head mesh{hint}")
    return head


def character_from(settings, context) -> Character:
    """The head from the panel (or the active object), its tongue and armature (set, or found)."""
    head = require_head(context, "animate", " (or add one with Add Template Head) and set it in the Voice2Face panel")
    rig = settings.rig or find_rig(head)
    tongue = settings.tongue if settings.head in (None, head) else None
    return Character(head, tongue or find_tongue(head, rig), rig)


def stored_rows(head: bpy.types.Object) -> list[MapRow]:
    """The head's own Name Map rows (sidebar > Voice2Face > Name Map); rows without a control are off."""
    return [MapRow(r.channel, r.control, r.gain) for r in getattr(head, "voice2face_map", ()) if r.control.strip()]


def _moving_keys(obj: bpy.types.Object) -> set[str]:
    keys = obj.data.shape_keys
    n = len(obj.data.vertices)
    cos = {}

    def co(kb):
        if kb.name not in cos:
            a = np.empty(3 * n, np.float32)
            kb.data.foreach_get("co", a)
            cos[kb.name] = a
        return cos[kb.name]
    return {kb.name for kb in keys.key_blocks if kb != keys.reference_key
            and np.abs(co(kb) - co(kb.relative_key)).max(initial=0.0) > MOVES}


@dataclass
class KeyPlan:
    """What Generate keys on a character: the map used, one target per (control, datablock), the report."""

    character: Character
    source: str                        # where the map came from, for the report
    rows: list[MapRow]                 # the rows that reach a control of the character
    targets: list[ChannelTarget]       # ChannelTarget.channel is the control
    bounds: dict[str, tuple[float, float]]
    missing: list[str]                 # model channels that drive nothing
    meshes: list[bpy.types.Object]     # the meshes keyed, the head first
    approximate: bool = False          # a many-to-one map (visemes): Fit to Character does better
    owners: dict[int, str] = field(default_factory=dict)  # datablock pointer -> object it belongs to

    @property
    def n_channels(self) -> int:
        return len({r.channel for r in self.rows})

    def values(self, by_channel: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Control name -> curve, from model channel -> curve."""
        return name_map.control_values(self.rows, by_channel, self.bounds)

    def channel_targets(self) -> list[ChannelTarget]:
        """Targets named after the model channel they read back as (rows that alone make a control)."""
        by_control: dict[str, list[ChannelTarget]] = {}
        for t in self.targets:
            by_control.setdefault(t.channel, []).append(t)
        return [ChannelTarget(r.channel, t.idb, t.data_path, t.index, t.scale * r.gain, t.group, t.bone)
                for r in name_map.one_to_one(self.rows) for t in by_control.get(r.control, ())]

    def report_lines(self, width: int = REPORT_WIDTH) -> list[str]:
        """Every channel keyed by name, mapped or missing, and on which meshes: nothing left out.
        Lines longer than `width` continue on the next line (Blender cuts a report at 1 kB)."""
        head = self.character.head.name
        lines = [f"Head '{head}': {self.source}; keyed on {', '.join(o.name for o in self.meshes) or 'no mesh'}"
                 + (f" and armature '{self.character.rig.name}'" if any(t.bone for t in self.targets) else "")]
        if self.approximate:
            lines.append("  the visemes are driven by a fixed, approximate map of the model's channels; "
                         "Fit to Character retargets to this head's own shapes")
        by_name = [r for r in self.rows if r.control == r.channel and r.gain == 1.0]
        mapped = [r for r in self.rows if r not in by_name]
        lines.append(f"  keyed by name ({len(by_name)}): " + (", ".join(r.channel for r in by_name) or "none"))
        lines.append(f"  mapped ({len(mapped)}): " + (", ".join(
            f"{r.channel} -> {'bone ' if self._is_bone(r.control) else ''}{r.control}"
            + (f" x{r.gain:g}" if r.gain != 1.0 else "") for r in mapped) or "none"))
        lines.append(f"  missing ({len(self.missing)}): " + (", ".join(self.missing) or "none"))
        where: dict[str, list[str]] = {}
        for t in self.targets:
            where.setdefault(t.channel, []).append(self.owners.get(t.idb.as_pointer(), t.idb.name))
        by_place: dict[tuple[str, ...], list[str]] = {}
        for control, objs in where.items():
            by_place.setdefault(tuple(objs), []).append(control)
        if len(by_place) > 1:
            lines += [f"  on {', '.join(objs)} ({len(cs)}): {', '.join(cs)}" for objs, cs in by_place.items()]
        return [part for line in lines for part in _wrap(line, width)]

    def _is_bone(self, control: str) -> bool:
        return any(t.bone and t.channel == control for t in self.targets)


def _wrap(line: str, width: int) -> list[str]:
    """The line cut after a comma before `width`, continuation lines indented."""
    out = []
    while len(line) > width:
        cut = line.rfind(", ", 0, width) + 1 or width
        out.append(line[:cut])
        line = "    " + line[cut:].lstrip()
    return out + [line]


def plan_keys(ch: Character, check_library: bool = True, use_map: bool = True) -> KeyPlan:
    """How Generate keys the character; LookupError (saying what to do) if it has none of the
    model's channels, its name map is wrong, or (check_library) its data is linked from a library.
    use_map=False ignores the head's Name Map (what the detected convention alone would key)."""
    stored = stored_rows(ch.head) if use_map else []
    sharing = [o for o in key_sharing_meshes(ch.head) if o != ch.tongue]
    meshes = [ch.head] + sharing + ([ch.tongue] if ch.tongue is not None else [])
    names = set().union(*(_key_names(o) for o in meshes))
    has_jaw_bone = ch.rig is not None and channels.JAW_BONE in ch.rig.pose.bones
    if stored:
        try:
            name_map.check_rows(stored)
        except ValueError as e:
            raise LookupError(f"'{ch.head.name}': {e}. Fix the rows in the Voice2Face panel's Name Map") from None
        rows, source, approximate = stored, "the head's Name Map", False
    else:
        conv, rows = name_map.detect(names)
        source, approximate = conv.label, conv.id == "VISEMES"
        if has_jaw_bone and not approximate:
            rows = [r for r in rows if r.channel != channels.JAW_CHANNEL] + [MapRow(channels.JAW_CHANNEL, channels.JAW_BONE)]
    moving = {o.name: _moving_keys(o) for o in meshes[1:] if o.data.shape_keys is not None}
    targets, bounds, owners, unknown = [], {}, {}, []
    esc = bpy.utils.escape_identifier
    for control in dict.fromkeys(r.control for r in rows):
        found = False
        for obj in meshes:
            keys = obj.data.shape_keys
            if keys is None or control not in keys.key_blocks or (obj != ch.head and control not in moving[obj.name]):
                continue
            kb = keys.key_blocks[control]
            targets.append(ChannelTarget(control, keys, f'key_blocks["{esc(control)}"].value'))
            bounds.setdefault(control, (kb.slider_min, kb.slider_max))
            owners[keys.as_pointer()] = obj.name
            found = True
        jaw_rows = [r for r in rows if r.control == control and r.channel == channels.JAW_CHANNEL]
        if not found and jaw_rows and ch.rig is not None and control in ch.rig.pose.bones:
            targets.append(ChannelTarget(control, ch.rig, f'pose.bones["{esc(control)}"].rotation_euler', 0,
                                         channels.JAW_MAX_ANGLE, control, control))
            owners[ch.rig.as_pointer()] = ch.rig.name
            found = True
        if not found:
            unknown.append(control)
    if stored and unknown:
        raise LookupError(f"'{ch.head.name}''s Name Map names controls its meshes lack: {', '.join(unknown)}. "
                          "Fix those rows (a shape key of the head, its teeth or tongue, or the 'jaw' bone for "
                          "jawOpen), or clear their Control to leave the channel out")
    rows = [r for r in rows if r.control not in unknown]
    if not targets:
        raise LookupError(f"'{ch.head.name}' has none of the model's channels: add ARKit-named shape keys "
                          f"(e.g. {', '.join(channels.FACE_CHANNELS[:3])}), visemes (viseme_PP, viseme_aa, ...) "
                          "or a 'jaw' bone, or map its own keys in the Voice2Face panel's Name Map")
    if check_library:
        _refuse_library_data(ch, targets, owners)
    keyed = {r.channel for r in rows}
    idbs = {t.idb.as_pointer() for t in targets}
    return KeyPlan(ch, source, rows, targets, bounds, [c for c in name_map.CHANNELS if c not in keyed],
                   [o for o in meshes if o.data.shape_keys is not None and o.data.shape_keys.as_pointer() in idbs],
                   approximate, owners)


def _refuse_library_data(ch: Character, targets: list[ChannelTarget], owners: dict[int, str]) -> None:
    """Keys on linked data show, but Blender saves no change to linked data: after a reload they are gone."""
    linked = {t.idb.as_pointer(): t.idb for t in targets if t.idb.library is not None}
    if not linked:
        return
    what = [f"the {'armature' if isinstance(idb, bpy.types.Object) else 'shape keys'} of '{owners[p]}'"
            for p, idb in linked.items()]
    libraries = sorted({idb.library.filepath for idb in linked.values()})
    raise LookupError(
        f"Cannot keep animation on '{ch.head.name}': {', '.join(what)} are library data (from "
        f"{', '.join(libraries)}), which Blender does not save, so the keys would be lost on reload. Make the "
        "character local (Object > Relations > Make Local > Selected Objects and Data), or give those meshes "
        "library overrides of their own (Object > Library Override > Make, then make the mesh data editable "
        "in the Outliner's Library Overrides view), then Generate again. Nothing was changed")


def resolve_targets(ch: Character) -> tuple[list[ChannelTarget], list[str]]:
    """Targets named after the model channel each one reads back as, and the channels missing:
    for code that reads keys back in template channels (style references, the demo, the bench)."""
    try:
        plan = plan_keys(ch, check_library=False)
    except LookupError:
        return [], list(name_map.CHANNELS)
    return plan.channel_targets(), plan.missing


def use_euler_jaw(targets: list[ChannelTarget]) -> None:
    """Keyed rotation_euler only drives a bone in an Euler mode (the default is quaternion)."""
    for t in targets:
        if t.bone and isinstance(t.idb, bpy.types.Object):
            t.idb.pose.bones[t.bone].rotation_mode = "XYZ"
