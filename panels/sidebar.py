"""3D View > Sidebar > Voice2Face: model, style, targets, strip, Generate."""
from __future__ import annotations

import bpy


class VOICE2FACE_PT_main(bpy.types.Panel):
    bl_idname = "VOICE2FACE_PT_main"
    bl_label = "Voice2Face"
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Voice2Face"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.voice2face
        from ..operators.dependencies import missing_packages
        missing = missing_packages()
        if missing:
            layout.label(text=f"Missing: {', '.join(missing)}", icon="ERROR")
            layout.operator("voice2face.install_dependencies")
            return
        col = layout.column(align=True)
        col.prop(settings, "bundle_dir")
        col.prop(settings, "style_preset")
        col = layout.column(align=True)
        col.prop(settings, "head")
        col.prop(settings, "tongue")
        col.prop(settings, "rig")
        layout.operator("voice2face.add_template_head", icon="MONKEY")
        se = context.scene.sequence_editor
        strip = se.active_strip if se else None
        if strip is not None and strip.type == "SOUND":
            layout.label(text=f"Strip: {strip.name}", icon="SOUND")
        else:
            layout.label(text="Make a sound strip active in the Sequencer", icon="INFO")
        layout.operator("voice2face.generate_lipsync", icon="PLAY_SOUND")
