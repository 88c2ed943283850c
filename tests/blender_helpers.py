"""Helpers the add-on tests share: a template head, a sound strip, Generate, the keys read back, and a
window manager stand-in for driving modal operators headless (where modal handlers never fire)."""
from pathlib import Path

import bpy
import numpy as np

SAMPLE = Path(__file__).resolve().parents[1] / "samples" / "sample_line.wav"


def add_head():
    bpy.ops.voice2face.add_template_head()
    return bpy.data.objects["V2F_Head"]


def add_strip(scene, path=SAMPLE, start=1, name="line"):
    se = scene.sequence_editor_create()
    strip = se.strips.new_sound(name, str(path), 1, start)
    se.active_strip = strip
    return strip


def generate(obj=None, **kw):
    """Generate Lip Sync with `obj` (default: the active object) as the selected head."""
    obj = obj if obj is not None else bpy.context.view_layer.objects.active
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj] if obj else []):
        return bpy.ops.voice2face.generate_lipsync(**kw)


def keyed(idb):
    """{(data_path, index): (frames, values)} of the datablock's assigned slot; {} if it has no Action."""
    from bpy_extras import anim_utils
    ad = idb.animation_data
    if ad is None or ad.action is None:
        return {}
    cb = anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot)
    out = {}
    for fc in cb.fcurves:
        co = np.empty(2 * len(fc.keyframe_points), np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[(fc.data_path, fc.array_index)] = (co[0::2], co[1::2])
    return out


class FakeWindowManager:
    """The window manager calls of a modal path, recorded (headless Blender has no window)."""

    def __init__(self):
        self.calls = []

    def event_timer_add(self, step, window=None):
        self.calls.append("timer_add")
        return "timer"

    def event_timer_remove(self, timer):
        self.calls.append("timer_remove")

    def modal_handler_add(self, op):
        self.calls.append("modal_handler_add")

    def progress_begin(self, lo, hi):
        self.calls.append(("progress_begin", hi))

    def progress_update(self, value):
        self.calls.append(("progress", value))

    def progress_end(self):
        self.calls.append("progress_end")
