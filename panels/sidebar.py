"""3D View > Sidebar > Voice2Face: model, targets, strip, Generate; Style and Style References sub-panels."""
from __future__ import annotations

import bpy

from ..operators.targets import chosen_head


class _Sidebar:
    """Where every Voice2Face panel lives: 3D View › Sidebar › Voice2Face."""

    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "Voice2Face"


class _SubPanel(_Sidebar):
    """A sub-panel of the main Voice2Face panel."""

    bl_parent_id = "VOICE2FACE_PT_main"


class VOICE2FACE_PT_main(_Sidebar, bpy.types.Panel):
    bl_idname = "VOICE2FACE_PT_main"
    bl_label = "Voice2Face"

    def draw(self, context):
        layout = self.layout
        settings = context.scene.voice2face
        from .preferences import missing_advice, missing_packages
        missing = missing_packages()
        if missing:
            layout.label(text=missing_advice(missing), icon="ERROR")
            return
        from ..weights_io.warm_up import warm_up
        warm_up(settings.bundle_dir)  # the panel is open: load the model before the click
        col = layout.column(align=True)
        col.prop(settings, "bundle_dir")
        col.prop(settings, "style_preset")
        col.prop(settings, "lip_seals")
        col = layout.column(align=True)
        col.prop(settings, "head")
        col.prop(settings, "tongue")
        col.prop(settings, "rig")
        layout.operator("voice2face.add_template_head", icon="MONKEY")
        se = context.scene.sequence_editor
        strip = se.active_strip if se else None
        if strip is not None and strip.type == "SOUND":
            layout.label(text=f"Strip: {strip.name}", icon="SOUND")
            layout.prop(strip, "voice2face_transcript")
        else:
            layout.label(text="Make a sound strip active in the Sequencer", icon="INFO")
        layout.operator("voice2face.generate_lipsync", icon="PLAY_SOUND")


class VOICE2FACE_UL_style_presets(bpy.types.UIList):
    """The scene's own style presets (double-click to rename)."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        settings = context.scene.voice2face
        row = layout.row(align=True)
        current = settings.style_name == item.name
        row.prop(item, "name", text="", emboss=False, icon="CHECKMARK" if current else "SCENE_DATA")
        op = row.operator("voice2face.apply_style_preset", text="", icon="PLAY", emboss=False)
        op.name = item.name


class VOICE2FACE_PT_style(_SubPanel, bpy.types.Panel):
    bl_idname = "VOICE2FACE_PT_style"
    bl_label = "Style"

    def draw(self, context):
        from ..weights_io.presets import available_presets
        layout = self.layout
        s = context.scene.voice2face
        col = layout.column(align=True)
        col.prop(s, "style_preset")
        col.prop(s, "style_blend_with")
        col.prop(s, "style_blend", slider=True)
        col.prop(s, "intensity", slider=True)
        layout.label(text="Bundled presets:")
        flow = layout.grid_flow(columns=2, align=True)
        for name in available_presets(s.bundle_dir):
            op = flow.operator("voice2face.apply_style_preset", text=name,
                               icon="CHECKMARK" if s.style_name == name else "PACKAGE", depress=s.style_name == name)
            op.name = name
        layout.label(text="Scene presets (saved in the .blend):")
        row = layout.row()
        row.template_list("VOICE2FACE_UL_style_presets", "", s, "scene_presets", s, "active_preset", rows=3)
        col = row.column(align=True)
        col.operator("voice2face.import_style_preset", text="", icon="IMPORT")
        col.operator("voice2face.export_style_preset", text="", icon="EXPORT")
        col.operator("voice2face.remove_style_preset", text="", icon="X")
        if 0 <= s.active_preset < len(s.scene_presets) and s.scene_presets[s.active_preset].info:
            layout.label(text=s.scene_presets[s.active_preset].info, icon="INFO")


class VOICE2FACE_UL_name_map(bpy.types.UIList):
    """The head's Name Map rows: model channel, the control it drives (searched in the head's keys), gain."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.label(text=item.channel, icon="SHAPEKEY_DATA" if item.control else "BLANK1")
        keys = data.data.shape_keys if data.type == "MESH" else None
        if keys is not None:
            row.prop_search(item, "control", keys, "key_blocks", text="")
        else:
            row.prop(item, "control", text="")
        row.prop(item, "gain", text="")


class VOICE2FACE_PT_name_map(_SubPanel, bpy.types.Panel):
    bl_idname = "VOICE2FACE_PT_name_map"
    bl_label = "Name Map"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        head = chosen_head(context)
        if head is None:
            layout.label(text="Select the head mesh", icon="INFO")
            return
        if not len(head.voice2face_map):
            from ..core.runtime import name_map  # cheap: names only (Generate also looks at teeth, tongue, bones)
            keys = head.data.shape_keys
            conv, rows = name_map.detect(keys.key_blocks.keys() if keys else [])
            text = (f"Empty: Generate uses {conv.label.split(' (')[0]}" if rows
                    else "Empty, and no naming convention found on the head's keys")
            layout.label(text=text, icon="INFO")
        row = layout.row()
        row.template_list("VOICE2FACE_UL_name_map", "", head, "voice2face_map", head, "voice2face_map_index", rows=5)
        col = row.column(align=True)
        col.operator("voice2face.add_name_map_row", text="", icon="ADD")
        col.operator("voice2face.remove_name_map_row", text="", icon="REMOVE")
        layout.operator("voice2face.fill_name_map", icon="FILE_REFRESH")


class VOICE2FACE_UL_references(bpy.types.UIList):
    """Reference clips for Optimize Style: a checkbox, the Action, its audio, the range."""

    def draw_item(self, context, layout, data, item, icon, active_data, active_propname, index):
        row = layout.row(align=True)
        row.prop(item, "use", text="")
        row.label(text=item.action.name if item.action else "(no Action)", icon="ACTION")
        audio = item.strip if item.audio_source == "STRIP" else bpy.path.basename(item.filepath)
        row.label(text=audio or "(no audio)", icon="SOUND")
        row.label(text=f"{item.frame_start}-{item.frame_end}")


class VOICE2FACE_PT_references(_SubPanel, bpy.types.Panel):
    bl_idname = "VOICE2FACE_PT_references"
    bl_label = "Style References"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        layout = self.layout
        s = context.scene.voice2face
        row = layout.row()
        row.template_list("VOICE2FACE_UL_references", "", s, "references", s, "active_reference", rows=3)
        col = row.column(align=True)
        col.operator("voice2face.add_reference", text="", icon="ADD")
        col.operator("voice2face.remove_reference", text="", icon="REMOVE")
        if 0 <= s.active_reference < len(s.references):
            ref = s.references[s.active_reference]
            box = layout.box().column(align=True)
            box.prop(ref, "action")
            box.prop(ref, "audio_source", expand=True)
            if ref.audio_source == "STRIP":
                se = context.scene.sequence_editor
                if se is not None:
                    box.prop_search(ref, "strip", se, "strips_all", icon="SOUND")
                else:
                    box.prop(ref, "strip")
            else:
                box.prop(ref, "filepath")
                box.prop(ref, "audio_frame")
            r = box.row(align=True)
            r.prop(ref, "frame_start")
            r.prop(ref, "frame_end")
        col = layout.column(align=True)
        col.prop(s, "new_preset_name")
        col.prop(s, "optimize_steps")
        col.prop(s, "style_rig_correction")
        if s.optimize_progress >= 0.0:
            layout.progress(factor=s.optimize_progress, text=f"Optimizing… {100 * s.optimize_progress:.0f}% (Esc cancels)")
        else:
            layout.operator("voice2face.optimize_style", icon="SHADERFX")


# ---------------------------------------------------------------------------------- Generate All (ext)
class VOICE2FACE_PT_generate_all(_SubPanel, bpy.types.Panel):
    """A running generation's progress; Generate All's strip choice and placement."""

    bl_idname = "VOICE2FACE_PT_generate_all"
    bl_label = "Generate All"

    def draw(self, context):
        layout = self.layout
        gen = context.scene.voice2face.generation
        if gen.progress >= 0:
            layout.progress(factor=gen.progress, text=f"{gen.status} {100 * gen.progress:.0f}% (Esc to stop)")
        col = layout.column(align=True)
        col.prop(gen, "channels")
        col.prop(gen, "name_pattern")
        layout.prop(gen, "placement", expand=True)
        layout.prop(gen, "skip_done")
        layout.operator("voice2face.generate_all", icon="SEQ_STRIP_DUPLICATE")


class VOICE2FACE_PT_character(_SubPanel, bpy.types.Panel):
    """Fit to Character: landmarks and the head's own Mesh2Rig (operators/character.py)."""

    bl_label = "Character"
    bl_options = {"DEFAULT_CLOSED"}

    def draw(self, context):
        from ..operators.character import FIT_INFO_PROP, FIT_PROP
        from ..core.runtime.character_fit import LANDMARKS
        layout = self.layout
        head = chosen_head(context)
        if head is None:
            layout.label(text="Select the character's head mesh", icon="INFO")
            return
        box = layout.box().column(align=True)
        if FIT_PROP in head:
            box.label(text=f"{head.name}: fitted", icon="CHECKMARK")
            box.label(text=str(head.get(FIT_INFO_PROP, "")))
        else:
            box.label(text=f"{head.name}: keyed by name (not fitted)", icon="INFO")
        have = [n for n in LANDMARKS if n in head.vertex_groups]
        box.label(text=f"Landmarks: {len(have)} of {len(LANDMARKS)} set", icon="GROUP_VERTEX")
        row = layout.row(align=True)
        row.operator("voice2face.detect_landmarks", icon="VIEWZOOM")
        row.operator_menu_enum("voice2face.set_landmark", "landmark", text="Set Landmark…")
        layout.operator("voice2face.fit_character", text="Refit Character" if FIT_PROP in head else "Fit Character",
                        icon="MOD_SHRINKWRAP")
        row = layout.row(align=True)
        row.operator("voice2face.export_fit", icon="EXPORT")
        row.operator("voice2face.import_fit", icon="IMPORT")
        row.operator("voice2face.clear_fit", icon="X")
