"""The add-on's scene settings: one PropertyGroup at `scene.voice2face`.

Style: `style_preset` (what Generate uses) lists the model's bundled presets and the scene's own
(`scene_presets`, stored in the .blend); `style_blend_with` + `style_blend` mix two presets linearly
in z; `intensity` scales the output around the rest pose. The enums store their choice as a name
(`style_name`, `style_blend_name`) so that adding, renaming or deleting presets never silently
shifts the selection (a dynamic enum otherwise stores an index).
"""
from __future__ import annotations

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

_preset_items: list[tuple] = []  # kept alive: Blender does not own callback strings


def preset_names(settings) -> list[str]:
    """Bundled presets of the settings' model, then the scene's presets (names are unique)."""
    from ..weights_io.presets import available_presets
    bundled = available_presets(settings.bundle_dir)
    return bundled + [p.name for p in settings.scene_presets if p.name not in bundled]


def _presets(self, context):
    from ..weights_io.presets import available_presets
    bundled = set(available_presets(self.bundle_dir))
    names = preset_names(self) or ["neutral"]
    _preset_items[:] = [(n, n, f"{'Bundled' if n in bundled else 'Scene'} style preset '{n}'",
                         "PACKAGE" if n in bundled else "SCENE_DATA", i) for i, n in enumerate(names)]
    return _preset_items


def _enum_get(attr):
    def get(self):
        names = preset_names(self) or ["neutral"]
        name = getattr(self, attr)
        return names.index(name) if name in names else 0
    return get


def _enum_set(attr):
    def set_(self, value):
        names = preset_names(self) or ["neutral"]
        if 0 <= value < len(names):
            setattr(self, attr, names[value])
    return set_


def _rename(self, context):
    """Keep names unique (bundled ones included) and the selections pointing at the renamed preset."""
    if self.get("_renaming"):
        return
    settings = self.id_data.voice2face
    old, new = self.prev_name, self.name.strip() or "style"
    from ..weights_io.presets import available_presets
    taken = set(available_presets(settings.bundle_dir)) | {p.name for p in settings.scene_presets
                                                           if p.as_pointer() != self.as_pointer()}
    new = unique_name(new, taken)
    self["_renaming"] = True
    try:
        if self.name != new:
            self.name = new
        self.prev_name = new
    finally:
        del self["_renaming"]
    if old and old != new:
        if settings.style_name == old:
            settings.style_name = new
        if settings.style_blend_name == old:
            settings.style_blend_name = new


def unique_name(name: str, taken: set[str]) -> str:
    if name not in taken:
        return name
    i = 1
    while f"{name}.{i:03d}" in taken:
        i += 1
    return f"{name}.{i:03d}"


class VOICE2FACE_PG_float(bpy.types.PropertyGroup):
    value: FloatProperty()


class VOICE2FACE_PG_style_preset(bpy.types.PropertyGroup):
    """A style latent made in this scene (Optimize Style or Import)."""

    name: StringProperty(name="Name", default="style", update=_rename)
    prev_name: StringProperty(options={"HIDDEN"})
    z: CollectionProperty(type=VOICE2FACE_PG_float, options={"HIDDEN"})
    gain: CollectionProperty(type=VOICE2FACE_PG_float, options={"HIDDEN"},
                             description="Rig correction gain per face channel (empty = none)")
    bias: CollectionProperty(type=VOICE2FACE_PG_float, options={"HIDDEN"},
                             description="Rig correction offset per face channel (empty = none)")
    model: StringProperty(name="Model", description="Fingerprint of the model this latent was optimized for")
    info: StringProperty(name="Info", description="How the preset was made")
    mse_zero: FloatProperty(name="MSE at z=0", default=-1.0, description="Reference reconstruction error with z = 0")
    mse_after: FloatProperty(name="MSE", default=-1.0, description="Reference reconstruction error with this z")


class VOICE2FACE_PG_reference(bpy.types.PropertyGroup):
    """A reference performance for Optimize Style: an Action, its audio and a frame range."""

    use: BoolProperty(name="Use", default=True, description="Optimize the style on this reference")
    action: PointerProperty(name="Action", type=bpy.types.Action, description="The reference performance")
    audio_source: EnumProperty(name="Audio", items=[("STRIP", "Strip", "A sound strip of this scene"),
                                                    ("FILE", "File", "An audio file")], default="STRIP")
    strip: StringProperty(name="Strip", description="Sound strip holding the reference's audio")
    filepath: StringProperty(name="File", subtype="FILE_PATH", description="Audio file of the reference")
    audio_frame: IntProperty(name="Audio Start", default=1,
                             description="Scene frame at which the audio file starts (File audio only)")
    frame_start: IntProperty(name="Start", default=1, description="First frame of the reference")
    frame_end: IntProperty(name="End", default=100, description="Last frame of the reference (included)")


class VOICE2FACE_PG_settings(bpy.types.PropertyGroup):
    bundle_dir: StringProperty(
        name="Model", subtype="DIR_PATH", default="",
        description="Folder of a Voice2Face model bundle; empty uses the model bundled with the add-on")
    style_name: StringProperty(name="Style name", default="neutral", options={"HIDDEN"})
    style_blend_name: StringProperty(name="Blend name", default="neutral", options={"HIDDEN"})
    style_preset: EnumProperty(name="Style", items=_presets, get=_enum_get("style_name"), set=_enum_set("style_name"),
                               description="Speech style (latent preset) to generate with")
    style_blend_with: EnumProperty(name="Blend With", items=_presets, get=_enum_get("style_blend_name"),
                                   set=_enum_set("style_blend_name"),
                                   description="Second style preset, mixed in by Blend")
    style_blend: FloatProperty(name="Blend", default=0.0, min=0.0, max=1.0, subtype="FACTOR",
                               description="Mix of the two styles in latent space: 0 = Style, 1 = Blend With")
    intensity: FloatProperty(name="Intensity", default=1.0, min=0.0, max=2.0, subtype="FACTOR",
                             description="Scale of the generated motion around the rest pose (1 = as generated)")
    lip_seals: EnumProperty(  # numbered: a .blend saved with the removed Phone Recognizer (1) must not read as English
        name="Lip Seals", default="NONE",
        items=[("NONE", "Model Alone", "The model's own lips: it hears p, b and m in any language, fastest", 0),
               ("ENGLISH_WORDS", "English", "Seal the lips on the p, b and m of the English words Whisper hears, "
                                            "and keep them apart on the words' other sounds: better closures on "
                                            "English, several times the CPU time, wrong on other languages", 2)],
        description="Which recognizer's p, b and m press the lips together")
    scene_presets: CollectionProperty(type=VOICE2FACE_PG_style_preset)
    active_preset: IntProperty(name="Active Preset", default=0)
    references: CollectionProperty(type=VOICE2FACE_PG_reference)
    active_reference: IntProperty(name="Active Reference", default=0)
    new_preset_name: StringProperty(name="Name", default="my style", description="Name of the optimized preset")
    style_rig_correction: BoolProperty(
        name="Rig Correction", default=True,
        description="Also fit a per-channel gain and offset of the rig output to the references, after the latent: "
                    "carries what the model's latent cannot express")
    optimize_steps: IntProperty(name="Steps", default=120, min=10, max=1000,
                                description="Gradient steps of the latent optimization")
    optimize_progress: FloatProperty(name="Progress", default=-1.0, options={"SKIP_SAVE"},
                                     description="Progress of a running Optimize Style (-1 = none)")
    head: PointerProperty(name="Head", type=bpy.types.Object, poll=lambda self, o: o.type == "MESH",
                          description="Mesh whose shape keys receive the face channels; empty = active object")
    tongue: PointerProperty(name="Tongue", type=bpy.types.Object, poll=lambda self, o: o.type == "MESH",
                            description="Mesh whose shape keys receive the tongue channels")
    rig: PointerProperty(name="Armature", type=bpy.types.Object, poll=lambda self, o: o.type == "ARMATURE",
                         description="Armature with the 'jaw' bone; empty = found from the head's Armature modifier")
    generation: PointerProperty(type=VOICE2FACE_PG_generation)  # defined below (Generate All)


# ---------------------------------------------------------------------------------- Generate / Generate All
class VOICE2FACE_PG_generation(bpy.types.PropertyGroup):
    """A running generation's progress, and which strips Generate All animates and how it places them."""

    progress: FloatProperty(name="Progress", default=-1.0, min=-1.0, max=1.0, options={"SKIP_SAVE"},
                            description="Progress of a running Generate Lip Sync / Generate All (-1 = none)")
    status: StringProperty(name="Status", default="", options={"SKIP_SAVE"})
    channels: StringProperty(
        name="Channels", default="",
        description="Sequencer channels holding this character's dialogue, e.g. '2' or '2, 4-5'; empty = any channel")
    name_pattern: StringProperty(
        name="Name Pattern", default="",
        description="Only sound strips whose name matches this pattern (* and ? wildcards, e.g. 'anna_*'); "
                    "empty = any name")
    placement: EnumProperty(
        name="Placement", default="NLA",
        items=[("NLA", "NLA Strips", "One Action per sound strip, placed as NLA strips at the strip's frames"),
               ("MERGED", "One Action", "All lines keyed into one Action (rest between lines)")],
        description="How Generate All places the lines on the character")
    skip_done: BoolProperty(
        name="Skip Done", default=True,
        description="Keep lines already generated from the same audio and settings (resume an interrupted run)")


CLASSES = (VOICE2FACE_PG_float, VOICE2FACE_PG_style_preset, VOICE2FACE_PG_reference, VOICE2FACE_PG_generation,
           VOICE2FACE_PG_settings)


def register() -> None:
    for cls in CLASSES:
        bpy.utils.register_class(cls)
    bpy.types.Scene.voice2face = PointerProperty(type=VOICE2FACE_PG_settings)
    bpy.types.Strip.voice2face_transcript = StringProperty(
        name="Transcript", default="",
        description="The line's English text (optional): the lips seal on its p, b and m, force-aligned to the "
                    "audio, and stay apart on its other sounds; empty seals where Lip Seals' recognizer hears them")


def unregister() -> None:
    del bpy.types.Strip.voice2face_transcript
    del bpy.types.Scene.voice2face
    for cls in reversed(CLASSES):
        bpy.utils.unregister_class(cls)
