"""The head's Name Map: rows (model channel, control, gain) stored on the head object, and its operators.

An empty map means Generate uses the naming convention it detects on the head's keys (see
`core.runtime.name_map`); a map with rows overrides that detection, for the head and the batch alike
(both go through `targets.plan_keys`). The map lives on the head object, so it travels with the
head when the head is appended into another file, and two heads keep two maps.
"""
from __future__ import annotations

import bpy
from bpy.props import CollectionProperty, FloatProperty, IntProperty, StringProperty

from ..core.runtime import name_map
from . import targets


class VOICE2FACE_PG_map_row(bpy.types.PropertyGroup):
    """One term of a control's value: Gain x the model channel."""

    channel: StringProperty(name="Channel", description="The model's rig channel (a template ARKit name)")
    control: StringProperty(name="Control", description="The character's shape key it drives (on the head, its "
                                                        "teeth, beard or tongue), or the 'jaw' bone for jawOpen; "
                                                        "empty = leave the channel out")
    gain: FloatProperty(name="Gain", default=1.0, soft_min=-2.0, soft_max=2.0,
                        description="The control moves Gain x the channel's value (rows on one control add up)")


class VOICE2FACE_OT_fill_name_map(bpy.types.Operator):
    """Fill the head's Name Map from the naming convention found on its keys; rows already there are kept,
    and channels the head lacks get an empty row to fill in"""

    bl_idname = "voice2face.fill_name_map"
    bl_label = "Fill from Convention"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and targets.chosen_head(context) is not None

    def execute(self, context):
        head = targets.chosen_head(context)
        if head.library is not None:
            self.report({"ERROR"}, f"'{head.name}' is linked from a library: make it local to give it a Name Map")
            return {"CANCELLED"}
        ch = targets.character_from(context.scene.voice2face, context)
        have = {r.channel for r in head.voice2face_map}
        try:
            detected = targets.plan_keys(ch, check_library=False, use_map=False)
        except LookupError:
            detected = None
        rows = [r for r in (detected.rows if detected else []) if r.channel not in have]
        found = {r.channel for r in rows}
        rows += [name_map.MapRow(c, "", 1.0) for c in name_map.CHANNELS if c not in have | found]
        for r in rows:
            item = head.voice2face_map.add()
            item.channel, item.control, item.gain = r.channel, r.control, r.gain
        source = detected.source if detected else "no naming convention found on its keys"
        self.report({"INFO"}, f"Name Map of '{head.name}': added {len(rows)} rows ({source}), kept {len(have)} "
                              f"channels it had; {sum(not r.control for r in rows)} rows have no control to fill in")
        return {"FINISHED"}


class VOICE2FACE_OT_add_name_map_row(bpy.types.Operator):
    """Add a row to the head's Name Map (several rows on one control add up)"""

    bl_idname = "voice2face.add_name_map_row"
    bl_label = "Add Row"
    bl_options = {"REGISTER", "UNDO"}

    channel: StringProperty(name="Channel", default="jawOpen")

    @classmethod
    def poll(cls, context):
        return VOICE2FACE_OT_fill_name_map.poll(context)

    def execute(self, context):
        head = targets.chosen_head(context)
        if self.channel not in name_map.CHANNELS:
            self.report({"ERROR"}, f"'{self.channel}' is not one of the model's channels: "
                                   f"{', '.join(name_map.CHANNELS)}")
            return {"CANCELLED"}
        item = head.voice2face_map.add()
        item.channel = self.channel
        head.voice2face_map_index = len(head.voice2face_map) - 1
        return {"FINISHED"}


class VOICE2FACE_OT_remove_name_map_row(bpy.types.Operator):
    """Remove the selected row of the head's Name Map"""

    bl_idname = "voice2face.remove_name_map_row"
    bl_label = "Remove Row"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        head = targets.chosen_head(context) if VOICE2FACE_OT_fill_name_map.poll(context) else None
        return head is not None and 0 <= head.voice2face_map_index < len(head.voice2face_map)

    def execute(self, context):
        head = targets.chosen_head(context)
        head.voice2face_map.remove(head.voice2face_map_index)
        head.voice2face_map_index = min(head.voice2face_map_index, len(head.voice2face_map) - 1)
        return {"FINISHED"}


CLASSES = (VOICE2FACE_OT_fill_name_map, VOICE2FACE_OT_add_name_map_row, VOICE2FACE_OT_remove_name_map_row)


def register_properties() -> None:
    bpy.utils.register_class(VOICE2FACE_PG_map_row)
    bpy.types.Object.voice2face_map = CollectionProperty(type=VOICE2FACE_PG_map_row)
    bpy.types.Object.voice2face_map_index = IntProperty(name="Active Row", default=0)


def unregister_properties() -> None:
    del bpy.types.Object.voice2face_map_index
    del bpy.types.Object.voice2face_map
    bpy.utils.unregister_class(VOICE2FACE_PG_map_row)
