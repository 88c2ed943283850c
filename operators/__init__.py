"""bpy operators: thin execute() methods that call core and write to Blender."""
import bpy

from . import dependencies, generate, settings, style, template_head

CLASSES = (
    generate.VOICE2FACE_OT_generate_lipsync,
    template_head.VOICE2FACE_OT_add_template_head,
    dependencies.VOICE2FACE_OT_install_dependencies,
) + style.CLASSES


def register() -> None:
    dependencies.add_site_packages()
    settings.register()
    for cls in CLASSES:
        bpy.utils.register_class(cls)


def unregister() -> None:
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
    settings.unregister()
