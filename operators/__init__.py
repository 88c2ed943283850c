"""bpy operators: thin execute() methods that gather Blender input, call one core use case, key, report.

The operators live in generate.py (Generate Lip Sync), template_head.py (Add Template Head), style.py
(style references and presets), generate_all.py (Generate All) and export_live_link.py (File > Export >
Live Link Face CSV) and character.py (Fit to Character: landmarks, fit, export/import). The other modules here are not operators but the Blender side of the core's data, kept here because they need bpy and core/ must not:
lipsync.py (one strip -> keys: the operator's body), keying.py (Actions, slots, bulk F-Curves),
targets.py (which shape keys and bones receive which channel), sound.py (a strip's audio and frame
times), blender_head.py (the template head built from core/head data), style_refs.py (reference clips
read from Actions), settings.py (the scene's properties), batch.py (the batch's .blend side).
"""
import bpy

from . import (
    character,
    export_live_link,
    generate,
    generate_all,
    name_map,
    settings,
    style,
    template_head,
)

CLASSES = (
    generate.VOICE2FACE_OT_generate_lipsync,
    template_head.VOICE2FACE_OT_add_template_head,
    generate_all.VOICE2FACE_OT_generate_all,
    export_live_link.VOICE2FACE_OT_export_live_link,
) + style.CLASSES + name_map.CLASSES + character.CLASSES


def register() -> None:
    settings.register()
    name_map.register_properties()
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.TOPBAR_MT_file_export.append(export_live_link.menu_entry)


def unregister() -> None:
    bpy.types.TOPBAR_MT_file_export.remove(export_live_link.menu_entry)
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    name_map.unregister_properties()
    settings.unregister()
