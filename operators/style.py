"""Operators for style latents: reference clips, Optimize Style, and scene presets (apply, delete, JSON).

Optimize Style runs synchronously in `execute` (headless, scripts, tests), printing progress to the
terminal. Invoked from the UI it runs modally on a timer, a few steps per tick, with the progress
in the panel and ESC (or right click) to cancel; modal handlers never fire headless, so `invoke`
falls back to `execute` there.
"""
from __future__ import annotations

import time

import bpy
from bpy.props import IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from . import modal


def _errors() -> tuple:
    """Generate's bad-input errors, and the ValueErrors of reference clips and preset files."""
    from .generate import errors
    return errors() + (ValueError,)


def _poll(context) -> bool:
    return context.scene is not None and hasattr(context.scene, "voice2face")


def _model(settings):
    from ..weights_io.bundle import BUNDLED, cached_bundle
    return cached_bundle(settings.bundle_dir or BUNDLED)


def fit_correction(model, refs, z):
    """The rig correction after z, on the channels the references key; and a line on what it changed."""
    import numpy as np

    from ..core.head import channels
    from ..core.runtime.style import fit_style_correction
    keyed = np.array([any(c not in r.filled for r in refs) for c in channels.FACE_CHANNELS])
    fit = fit_style_correction(model, z, [(r.samples, r.first_frame, r.values) for r in refs], keyed)
    return fit.correction, fit.summary(channels.FACE_CHANNELS)


class VOICE2FACE_OT_add_reference(bpy.types.Operator):
    """Add the head's current Action and the sound strip under the current frame as a style reference"""

    bl_idname = "voice2face.add_reference"
    bl_label = "Add Reference"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _poll(context)

    def execute(self, context):
        from . import style_refs
        scene, settings = context.scene, context.scene.voice2face
        try:
            action = style_refs.head_action(settings, context)
        except LookupError as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        if action is None:
            self.report({"ERROR"}, "The head has no Action: generate a line (or animate it) first")
            return {"CANCELLED"}
        strip = style_refs.strip_under(scene, scene.frame_current)
        ref = settings.references.add()
        ref.action = action
        lo, hi = action.frame_range
        if strip is not None:
            ref.audio_source, ref.strip = "STRIP", strip.name
            lo, hi = max(lo, strip.frame_final_start), min(hi, strip.frame_final_end - 1)
        ref.frame_start, ref.frame_end = int(round(lo)), int(round(hi))
        settings.active_reference = len(settings.references) - 1
        where = f"strip '{strip.name}'" if strip is not None else "no strip (choose the audio)"
        self.report({"INFO"}, f"Reference: '{action.name}', {where}, frames {ref.frame_start}-{ref.frame_end}")
        return {"FINISHED"}


class VOICE2FACE_OT_remove_reference(bpy.types.Operator):
    """Remove the active style reference from the list (the Action is kept)"""

    bl_idname = "voice2face.remove_reference"
    bl_label = "Remove Reference"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return _poll(context) and len(context.scene.voice2face.references) > 0

    def execute(self, context):
        s = context.scene.voice2face
        s.references.remove(s.active_reference)
        s.active_reference = min(s.active_reference, len(s.references) - 1)
        return {"FINISHED"}


class VOICE2FACE_OT_optimize_style(bpy.types.Operator):
    """Optimize a style latent on the selected reference clips (decoder frozen) and save it as a scene preset"""

    bl_idname = "voice2face.optimize_style"
    bl_label = "Optimize Style"
    bl_options = {"REGISTER", "UNDO"}

    name: StringProperty(name="Name", default="", description="Preset name; empty = the panel's name field")
    steps: IntProperty(name="Steps", default=0, min=0, max=1000, description="0 = the panel's Steps")

    _timer = None
    _optimizer = None

    @classmethod
    def poll(cls, context):
        return _poll(context)

    # the parts shared by execute and modal -------------------------------------------------
    def _prepare(self, context):
        from ..core.runtime.style import LatentOptimizer
        from . import style_refs
        settings = context.scene.voice2face
        model = _model(settings)
        refs = style_refs.selected_clips(context, model)
        self._refs = refs
        self._model_ref = model
        self._n_steps = self.steps or settings.optimize_steps
        self._name = (self.name or settings.new_preset_name).strip() or "style"
        self._t0 = time.perf_counter()
        self._optimizer = LatentOptimizer(model.face, [r.clip for r in refs])
        n = sum(r.n_frames for r in refs)
        self._log(f"Optimize style '{self._name}': {len(refs)} reference(s), {n} frames ({n / 30:.1f} s), "
                  f"{self._n_steps} steps; MSE at z=0 {self._optimizer.mse_zero:.4f}")

    def _finish(self, context, cancelled: bool):
        from ..weights_io.bundle import model_fingerprint
        from ..weights_io.presets import Preset
        from . import style_refs
        settings = context.scene.voice2face
        opt = self._optimizer
        seconds = time.perf_counter() - self._t0
        if cancelled:
            self.report({"WARNING"}, f"Optimize Style cancelled after {opt.steps_done} steps; no preset saved")
            return {"CANCELLED"}
        res = opt.result()
        filled = sorted({c for r in self._refs for c in r.filled})
        correction, rig_note = None, ""
        if settings.style_rig_correction:
            correction, rig_note = fit_correction(self._model_ref, self._refs, res.z)
        info = (f"{len(self._refs)} reference(s), {sum(r.n_frames for r in self._refs)} frames; "
                f"MSE {res.mse_zero:.4f} (z=0) -> {res.mse_after:.4f}" + (f"; {rig_note}" if rig_note else ""))
        preset = Preset(self._name, res.z, model_fingerprint(self._model_ref), correction=correction)
        name = style_refs.store_preset(settings, preset, info, (res.mse_zero, res.mse_after))
        settings.style_name = name
        settings.style_blend = 0.0
        msg = (f"Style preset '{name}': reconstruction MSE {res.mse_zero:.4f} at z=0 -> {res.mse_after:.4f} "
               f"({res.steps} steps, {seconds:.1f} s)" + (f"; {rig_note}" if rig_note else "") +
               "; Generate now uses it")
        if filled:
            msg += f". Channels not in the Action(s), taken from the neutral generation: {', '.join(filled[:5])}"
            msg += "…" if len(filled) > 5 else ""
        self._log(msg)
        self.report({"INFO"}, msg)
        return {"FINISHED"}

    @staticmethod
    def _log(msg: str) -> None:
        print(f"Voice2Face: {msg}", flush=True)

    # synchronous path ------------------------------------------------------------------------
    def execute(self, context):
        try:
            self._prepare(context)
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        opt, every = self._optimizer, max(1, self._n_steps // 10)
        for step in range(self._n_steps):
            loss = opt.step()
            if (step + 1) % every == 0 or step + 1 == self._n_steps:
                self._log(f"  step {step + 1}/{self._n_steps}  mse {loss:.4f}  {time.perf_counter() - self._t0:.1f} s")
        return self._finish(context, cancelled=False)

    # modal path (UI only) ----------------------------------------------------------------------
    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._prepare(context)
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        modal.start(self, context, self._n_steps, 0.02)
        context.scene.voice2face.optimize_progress = 0.0
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"}:
            self._end_modal(context)
            return self._finish(context, cancelled=True)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        opt, tick = self._optimizer, time.perf_counter()
        while opt.steps_done < self._n_steps and time.perf_counter() - tick < 0.15:
            opt.step()
        settings = context.scene.voice2face
        settings.optimize_progress = opt.steps_done / self._n_steps
        modal.show(context, opt.steps_done,
                   f"Optimize Style: step {opt.steps_done}/{self._n_steps}, mse {opt.loss:.4f} (Esc to cancel)")
        if opt.steps_done >= self._n_steps:
            self._end_modal(context)
            return self._finish(context, cancelled=False)
        return {"RUNNING_MODAL"}

    def _end_modal(self, context):
        modal.end(self, context)
        context.scene.voice2face.optimize_progress = -1.0

    def cancel(self, context):
        self._end_modal(context)


class VOICE2FACE_OT_apply_style_preset(bpy.types.Operator):
    """Generate with this style preset"""

    bl_idname = "voice2face.apply_style_preset"
    bl_label = "Apply Style"
    bl_options = {"REGISTER", "UNDO"}

    name: StringProperty(name="Preset")

    @classmethod
    def poll(cls, context):
        return _poll(context)

    def execute(self, context):
        from .settings import preset_names
        s = context.scene.voice2face
        if self.name not in preset_names(s):
            self.report({"ERROR"}, f"No style preset named '{self.name}'")
            return {"CANCELLED"}
        s.style_name = self.name
        self.report({"INFO"}, f"Generate uses style '{self.name}'")
        return {"FINISHED"}


class VOICE2FACE_OT_remove_style_preset(bpy.types.Operator):
    """Delete the active scene style preset"""

    bl_idname = "voice2face.remove_style_preset"
    bl_label = "Delete Style Preset"
    bl_options = {"REGISTER", "UNDO"}

    index: IntProperty(name="Index", default=-1, description="-1 = the active preset")

    @classmethod
    def poll(cls, context):
        return _poll(context) and len(context.scene.voice2face.scene_presets) > 0

    def execute(self, context):
        s = context.scene.voice2face
        i = self.index if self.index >= 0 else s.active_preset
        if not 0 <= i < len(s.scene_presets):
            self.report({"ERROR"}, f"No scene style preset at index {i}")
            return {"CANCELLED"}
        name = s.scene_presets[i].name
        s.scene_presets.remove(i)
        s.active_preset = max(0, min(s.active_preset, len(s.scene_presets) - 1))
        for attr in ("style_name", "style_blend_name"):
            if getattr(s, attr) == name:
                setattr(s, attr, "neutral")
        self.report({"INFO"}, f"Deleted style preset '{name}'")
        return {"FINISHED"}


class VOICE2FACE_OT_export_style_preset(ExportHelper, bpy.types.Operator):
    """Save a style preset as a small JSON file (with the model's fingerprint)"""

    bl_idname = "voice2face.export_style_preset"
    bl_label = "Export Style Preset"
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})
    name: StringProperty(name="Preset", default="", description="Preset to export; empty = the current style")

    @classmethod
    def poll(cls, context):
        return _poll(context)

    def execute(self, context):
        from ..weights_io.bundle import model_fingerprint
        from ..weights_io.presets import Preset, lookup_preset, save_preset
        from .style_refs import scene_preset_map
        s = context.scene.voice2face
        name = self.name or s.style_name
        try:
            model = _model(s)
            p = lookup_preset(model, name, scene_preset_map(s))
            path = save_preset(Preset(name, p.z, model_fingerprint(model), correction=p.correction),
                               bpy.path.abspath(self.filepath))
        except _errors() + (OSError,) as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Style preset '{name}' saved to {path}")
        return {"FINISHED"}


class VOICE2FACE_OT_import_style_preset(ImportHelper, bpy.types.Operator):
    """Load a style preset JSON file into the scene (refused if it was made for another model)"""

    bl_idname = "voice2face.import_style_preset"
    bl_label = "Import Style Preset"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".json"
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return _poll(context)

    def execute(self, context):
        from ..weights_io.presets import load_preset
        from .style_refs import store_preset
        s = context.scene.voice2face
        try:
            preset = load_preset(bpy.path.abspath(self.filepath), _model(s))
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        name = store_preset(s, preset, info=f"imported from {self.filepath}")
        s.style_name = name
        self.report({"INFO"}, f"Imported style preset '{name}'; Generate now uses it")
        return {"FINISHED"}


CLASSES = (VOICE2FACE_OT_add_reference, VOICE2FACE_OT_remove_reference, VOICE2FACE_OT_optimize_style,
           VOICE2FACE_OT_apply_style_preset, VOICE2FACE_OT_remove_style_preset,
           VOICE2FACE_OT_export_style_preset, VOICE2FACE_OT_import_style_preset)
