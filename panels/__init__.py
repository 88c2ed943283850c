"""bpy UI: the sidebar panel and the add-on preferences."""
import bpy

from . import preferences, sidebar

CLASSES = (preferences.Voice2FacePreferences, sidebar.VOICE2FACE_PT_main, sidebar.VOICE2FACE_UL_style_presets,
           sidebar.VOICE2FACE_PT_style, sidebar.VOICE2FACE_UL_name_map, sidebar.VOICE2FACE_PT_name_map,
           sidebar.VOICE2FACE_UL_references, sidebar.VOICE2FACE_PT_references, sidebar.VOICE2FACE_PT_generate_all,
           sidebar.VOICE2FACE_PT_character)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
