"""Operator: File > Export > Live Link Face CSV — the character's face as Unreal/Maya/MotionBuilder read it.

What is written is what Blender plays: each frame of the range is evaluated (`frame_set`, so NLA strips,
Generate All's placement and the user's own edits count) and the value of every channel the character
has is read back from its shape keys and jaw bone (bone angle / JAW_MAX_ANGLE = jawOpen), in the
model's ARKit names; the CSV layout is `core.runtime.live_link`'s. Rows are at the scene's rate, the
first frame of the range at timecode 00:00:00:00.000.
"""
from __future__ import annotations

import bpy
import numpy as np
from bpy.props import EnumProperty, StringProperty
from bpy_extras.io_utils import ExportHelper


def frame_range(scene, which: str) -> tuple[int, int]:
    """(first, last) frames: the scene's range, or the active sound strip's. LookupError if none."""
    if which == "STRIP":
        se = scene.sequence_editor
        strip = se.active_strip if se else None
        if strip is None or strip.type != "SOUND":
            raise LookupError("Range 'Active Strip' needs an active sound strip in the Sequencer")
        return int(strip.frame_final_start), int(strip.frame_final_end) - 1
    return int(scene.frame_start), int(scene.frame_end)


def sample_channels(context, first: int, last: int) -> dict[str, np.ndarray]:
    """{channel: values per frame first..last} read from the character after evaluating each frame."""
    from . import targets
    scene, settings = context.scene, context.scene.voice2face
    chans, _ = targets.resolve_targets(targets.character_from(settings, context))
    if not chans:
        raise LookupError("The character has none of the model's channels (ARKit shape keys or a 'jaw' bone)")
    frames = range(first, last + 1)
    out = {t.channel: np.empty(len(frames)) for t in chans}
    current = scene.frame_current
    try:
        for i, f in enumerate(frames):
            scene.frame_set(f)
            for t in chans:
                v = t.idb.path_resolve(t.data_path)
                out[t.channel][i] = (v[t.index] if not isinstance(v, float) else v) / t.scale
    finally:
        scene.frame_set(current)
    return out


class VOICE2FACE_OT_export_live_link(ExportHelper, bpy.types.Operator):
    """Export the character's face animation as a Live Link Face CSV (ARKit blendshapes, for Unreal, Maya, MotionBuilder)"""

    bl_idname = "voice2face.export_live_link"
    bl_label = "Export Live Link Face CSV"
    filename_ext = ".csv"
    filter_glob: StringProperty(default="*.csv", options={"HIDDEN"})
    frames: EnumProperty(name="Range", default="SCENE",
                         items=[("SCENE", "Scene", "The scene's frame range"),
                                ("STRIP", "Active Strip", "The frames of the active sound strip")],
                         description="Which frames become rows")

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "voice2face")

    def execute(self, context):
        from ..core.runtime import live_link
        from .sound import scene_fps
        scene = context.scene
        try:
            first, last = frame_range(scene, self.frames)
            values = sample_channels(context, first, last)
            path = live_link.write_csv(bpy.path.abspath(self.filepath), values, last - first + 1, scene_fps(scene))
        except (LookupError, ValueError, OSError) as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        made = sum(live_link.arkit_name(c) in values for c in live_link.BLENDSHAPES)
        self.report({"INFO"}, f"Live Link Face CSV: {last - first + 1} frames at {scene_fps(scene):g} fps, "
                              f"{made} of 52 blendshapes from the character (the rest 0), to {path}")
        return {"FINISHED"}


def menu_entry(self, context):
    self.layout.operator(VOICE2FACE_OT_export_live_link.bl_idname, text="Live Link Face CSV (.csv)")
