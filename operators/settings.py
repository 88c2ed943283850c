"""The add-on's scene settings: one PropertyGroup at `scene.voice2face`."""
from __future__ import annotations

import bpy
from bpy.props import EnumProperty, PointerProperty, StringProperty

_preset_items: list[tuple[str, str, str]] = []  # kept alive: Blender does not own callback strings


def _presets(self, context):
    from ..weights_io.presets import available_presets
    _preset_items[:] = [(n, n, f"Style preset '{n}'") for n in available_presets(self.bundle_dir)] or [
        ("neutral", "neutral", "Style preset 'neutral'")]
    return _preset_items


class VOICE2FACE_PG_settings(bpy.types.PropertyGroup):
    bundle_dir: StringProperty(
        name="Model", subtype="DIR_PATH", default="",
        description="Folder of a Voice2Face model bundle; empty uses the model bundled with the add-on")
    style_preset: EnumProperty(name="Style", items=_presets, description="Speech style (latent preset) to generate with")
    head: PointerProperty(name="Head", type=bpy.types.Object, poll=lambda self, o: o.type == "MESH",
                          description="Mesh whose shape keys receive the face channels; empty = active object")
    tongue: PointerProperty(name="Tongue", type=bpy.types.Object, poll=lambda self, o: o.type == "MESH",
                            description="Mesh whose shape keys receive the tongue channels")
    rig: PointerProperty(name="Armature", type=bpy.types.Object, poll=lambda self, o: o.type == "ARMATURE",
                         description="Armature with the 'jaw' bone; empty = found from the head's Armature modifier")


def register() -> None:
    bpy.utils.register_class(VOICE2FACE_PG_settings)
    bpy.types.Scene.voice2face = PointerProperty(type=VOICE2FACE_PG_settings)


def unregister() -> None:
    del bpy.types.Scene.voice2face
    bpy.utils.unregister_class(VOICE2FACE_PG_settings)
