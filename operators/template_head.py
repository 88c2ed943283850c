"""Operator: Add Template Head (the head, tongue and jaw rig the bundled model speaks with)."""
from __future__ import annotations

import bpy

from .blender_head import build_template_head


class VOICE2FACE_OT_add_template_head(bpy.types.Operator):
    """Add the Voice2Face template head, tongue and jaw armature, and make them the targets"""

    bl_idname = "voice2face.add_template_head"
    bl_label = "Add Template Head"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "voice2face")

    def execute(self, context):
        head, tongue, rig = build_template_head(context)
        settings = context.scene.voice2face
        settings.head, settings.tongue, settings.rig = head, tongue, rig
        self.report({"INFO"}, f"Added {head.name}, {tongue.name} and {rig.name}")
        return {"FINISHED"}
