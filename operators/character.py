"""Fit to Character in Blender: gather the head's rig, find its landmarks, fit, store, key through it.

The math is in `core.runtime.character_fit`; this module reads the head (shape keys of the head,
face bones of its armature, landmark vertex groups), writes the result (landmark groups and the
fit as an ID property on the head) and turns template rig values into the head's own keys.
Everything that can fail runs before the scene is touched.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

import bpy
import numpy as np
from bpy.props import EnumProperty, IntProperty, StringProperty
from bpy_extras.io_utils import ExportHelper, ImportHelper

from ..core.runtime import character_fit as cf
from . import modal, targets
from .keying import ChannelTarget

if TYPE_CHECKING:
    from ..core.runtime.character_mesh2rig import CharacterFit

def _m2r():
    """The torch half, loaded on first use (the panel and landmark tools do not need torch)."""
    from ..core.runtime import character_mesh2rig
    return character_mesh2rig


FIT_PROP = "voice2face_fit"          # the fitted solver (JSON + base64 safetensors) on the head object
FIT_INFO_PROP = "voice2face_fit_info"  # one line for the panel (parsing the fit on every redraw is wasteful)
FACE_BONE_MAX_SHARE = 0.4            # a bone that moves more of the head than this is the head or neck, not the face
BONE_RANGE = 0.4                     # radians each way a face bone is sampled (a wide-open jaw turns ~0.35)
_LANDMARK_ITEMS = [(n, n.replace("_", " ").title(), f"Vertex group '{n}'") for n in cf.LANDMARKS]


# ------------------------------------------------------------------------------ reading the rig

def find_armature(head: bpy.types.Object) -> bpy.types.Object | None:
    for mod in head.modifiers:
        if mod.type == "ARMATURE" and mod.object is not None and mod.show_viewport:
            return mod.object
    return head.parent if head.parent is not None and head.parent.type == "ARMATURE" else None


def _unit_m(context, head) -> float:
    s = np.array(head.matrix_world.to_scale())
    return float(np.abs(s).mean()) * float(context.scene.unit_settings.scale_length or 1.0)


def _key_data(head: bpy.types.Object):
    keys = head.data.shape_keys
    n = len(head.data.vertices)
    if keys is None:
        return np.array([[v.co.x, v.co.y, v.co.z] for v in head.data.vertices]), [], np.zeros((0, n, 3)), []

    def co(kb):
        a = np.empty(3 * n, np.float32)
        kb.data.foreach_get("co", a)
        return a.reshape(n, 3).astype(np.float64)

    ref = keys.reference_key
    basis = co(ref)
    names, deltas, ranges = [], [], []
    for kb in keys.key_blocks:
        if kb == ref or kb.mute:
            continue
        base = basis if kb.relative_key in (None, ref) else co(kb.relative_key)
        names.append(kb.name)
        deltas.append(co(kb) - base)
        ranges.append((kb.slider_min, kb.slider_max))
    return basis, names, np.array(deltas).reshape(len(names), n, 3), ranges


def _bone_data(head: bpy.types.Object, arm: bpy.types.Object | None):
    """Face bones: deforming bones (with their children) that move part of the head, not all of it.

    Returns names, pivots and X axes in the head's object space, and effective LBS weights: the
    Armature modifier's normalized vertex-group weights, summed over the bone and its descendants
    (turning a bone carries its children).
    """
    n = len(head.data.vertices)
    if arm is None:
        return [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((n, 0))
    bones = arm.data.bones
    gi = {g.index: g.name for g in head.vertex_groups}
    deform = {b.name for b in bones if b.use_deform}
    raw = np.zeros((n, len(bones)))
    col = {b.name: i for i, b in enumerate(bones)}
    for v in head.data.vertices:
        for g in v.groups:
            name = gi.get(g.group)
            if name in deform and g.weight > 0:
                raw[v.index, col[name]] = g.weight
    total = raw.sum(1, keepdims=True)
    norm = np.divide(raw, total, out=np.zeros_like(raw), where=total > 0)
    to_head = np.array(head.matrix_world.inverted() @ arm.matrix_world)
    names, piv, axes, weights = [], [], [], []
    for b in bones:
        fam = [col[b.name]] + [col[c.name] for c in b.children_recursive]
        w = norm[:, fam].sum(1)
        moved = (w > 0.5).mean()
        if w.max() <= 0.5 or moved > FACE_BONE_MAX_SHARE:
            continue
        m = to_head @ np.array(b.matrix_local)
        names.append(b.name)
        piv.append(m[:3, 3])
        axes.append(m[:3, 0] / np.linalg.norm(m[:3, 0]))
        weights.append(w)
    return names, np.array(piv).reshape(-1, 3), np.array(axes).reshape(-1, 3), np.array(weights).T.reshape(n, -1)


def gather_rig(context, head: bpy.types.Object) -> tuple[cf.RigModel, bpy.types.Object | None]:
    """The head's rig as a RigModel (object space), and its armature."""
    if head is None or head.type != "MESH":
        raise cf.CharacterFitError("Select the character's head mesh (or set it in the Voice2Face panel)")
    context.view_layer.update()  # matrix_world is stale after a script moves or scales an object
    arm = find_armature(head)
    basis, names, deltas, ranges = _key_data(head)
    bnames, piv, axes, w = _bone_data(head, arm)
    rig = cf.RigModel(basis, deltas, names, np.array(ranges).reshape(-1, 2), bnames, piv, axes, w,
                      np.tile([-BONE_RANGE, BONE_RANGE], (len(bnames), 1)), _unit_m(context, head))
    if rig.n_controls == 0:
        raise cf.CharacterFitError(f"'{head.name}' has no shape keys and no face bones: it has no controls to "
                                   "animate. Add mouth shape keys (ARKit or visemes) or a jaw bone")
    return rig, arm


def user_landmarks(head: bpy.types.Object) -> dict[str, np.ndarray]:
    """Landmark vertex groups already on the head (set by the user or a previous fit)."""
    out = {}
    for name in cf.LANDMARKS:
        g = head.vertex_groups.get(name)
        if g is None:
            continue
        idx = [v.index for v in head.data.vertices if any(e.group == g.index and e.weight > 0 for e in v.groups)]
        if idx:
            out[name] = np.array(idx, np.int64)
    return out


def landmarks_for(rig: cf.RigModel, head: bpy.types.Object) -> cf.Landmarks:
    """Detected landmarks, with any the head already has as vertex groups taking precedence."""
    given = user_landmarks(head)
    found = cf.detect_landmarks(rig)
    verts, src = dict(found.vertices), dict(found.source)
    for name, idx in given.items():
        verts[name], src[name] = idx, "user"
    return cf.derive_between(rig, cf.Landmarks(verts, src, found.opener))


def shared_key_objects(head: bpy.types.Object, key_names: list[str]) -> list[bpy.types.Object]:
    """Other meshes (teeth, beard…) with shape keys of the same names, deformed by the same armature."""
    arm = find_armature(head)
    out = []
    for obj in bpy.data.objects:
        keys = obj.data.shape_keys if obj.type == "MESH" and obj is not head else None
        if keys is None or (arm is not None and find_armature(obj) is not arm):
            continue
        if any(n in keys.key_blocks for n in key_names):
            out.append(obj)
    return out


# ------------------------------------------------------------------------------ storing the fit

def stored_fit(head: bpy.types.Object) -> CharacterFit | None:
    """The fit stored on the head, or None; CharacterFileError if the property is damaged."""
    from ..weights_io.character import from_bytes
    text = head.get(FIT_PROP) if head is not None else None
    return None if not text else from_bytes(str(text), f"'{head.name}'['{FIT_PROP}']")


def check_current(context, head: bpy.types.Object, fit: CharacterFit) -> None:
    """LookupError if the rig changed since the fit (keys, bones or their shapes)."""
    rig, _ = gather_rig(context, head)
    if cf.rig_fingerprint(rig) != fit.fingerprint:
        raise LookupError(f"'{head.name}'s rig changed since it was fitted (shape keys or bones differ): click "
                          "Fit Character again (or Clear Fit to key it by name)")


def write_landmarks(head: bpy.types.Object, vertices: dict[str, np.ndarray]) -> None:
    for name, idx in vertices.items():
        g = head.vertex_groups.get(name) or head.vertex_groups.new(name=name)
        g.remove(list(range(len(head.data.vertices))))
        g.add([int(i) for i in idx], 1.0, "REPLACE")


def store_fit(head: bpy.types.Object, fit: CharacterFit) -> None:
    from ..weights_io.character import to_bytes
    write_landmarks(head, fit.landmark_vertices)
    head[FIT_PROP] = to_bytes(fit)
    head[FIT_INFO_PROP] = fit.report.summary() if fit.report is not None else "fitted"


# ------------------------------------------------------------------------------ keying through the fit

def fitted_targets(head: bpy.types.Object, fit: CharacterFit, arm: bpy.types.Object | None) -> list[ChannelTarget]:
    """One target per fitted control: shape keys on the head and on meshes sharing the key, bones' X rotation."""
    esc = bpy.utils.escape_identifier
    out = []
    objs = [head] + shared_key_objects(head, fit.rig.key_names)
    for name in fit.rig.key_names:
        for obj in objs:
            keys = obj.data.shape_keys
            if keys is not None and name in keys.key_blocks:
                out.append(ChannelTarget(f"key:{name}", keys, f'key_blocks["{esc(name)}"].value'))
    for name in fit.rig.bone_names:
        if arm is not None and name in arm.pose.bones:
            out.append(ChannelTarget(f"bone:{name}", arm, f'pose.bones["{esc(name)}"].rotation_euler', 0, 1.0, name,
                                     name))
    return out


@dataclass
class FittedPlan(targets.KeyPlan):
    """A KeyPlan that keys the head's face through its fit: the fitted controls (shape keys on the
    head and the meshes sharing them, face bones) from the character's Mesh2Rig; the tongue rows as
    the by-name plan has them."""

    fit: "CharacterFit | None" = None

    @property
    def n_channels(self) -> int:
        return self.fit.rig.n_controls + len({r.channel for r in self.rows})

    def values(self, by_channel: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        from ..core.head.channels import FACE_CHANNELS
        from ..core.runtime import name_map
        out = name_map.control_values(self.rows, by_channel, self.bounds) if self.rows else {}
        face = np.stack([np.asarray(by_channel[c], np.float64) for c in FACE_CHANNELS], 1)
        controls = self.fit.controls_for_template(face)
        out.update({n: controls[:, i].astype(np.float32) for i, n in enumerate(self.fit.rig.control_names)})
        return out

    def report_lines(self, width: int = targets.REPORT_WIDTH) -> list[str]:
        names = [n.split(":", 1)[1] for n in self.fit.rig.control_names]
        lines = [f"Head '{self.character.head.name}': {self.source}; keyed on "
                 f"{', '.join(o.name for o in self.meshes) or 'no mesh'}",
                 f"  through its fit ({len(names)}): " + ", ".join(names),
                 f"  tongue by name ({len(self.rows)}): " + (", ".join(r.channel for r in self.rows) or "none"),
                 f"  missing ({len(self.missing)}): " + (", ".join(self.missing) or "none")]
        return [part for line in lines for part in targets._wrap(line, width)]


class Fitted:
    """A head with a current fit."""

    def __init__(self, head: bpy.types.Object, fit: "CharacterFit"):
        self.head, self.fit = head, fit

    def plan(self, ch: targets.Character) -> FittedPlan:
        from ..core.head.channels import FACE_CHANNELS, TONGUE_CHANNELS
        try:
            base = targets.plan_keys(ch)
        except LookupError:  # no channel by name: only the fit keys it
            base = None
        rows = [r for r in base.rows if r.channel in TONGUE_CHANNELS] if base else []
        tongue_controls = {r.control for r in rows} - set(self.fit.rig.key_names)
        fitted = fitted_targets(self.head, self.fit, find_armature(self.head))
        tongue = [t for t in base.targets if t.channel in tongue_controls] if base else []
        owners = dict(base.owners) if base else {}
        for t in fitted:
            owners.setdefault(t.idb.as_pointer(), t.idb.name)
        idbs = {t.idb.as_pointer() for t in fitted + tongue}
        meshes = [o for o in bpy.data.objects if o.type == "MESH" and o.data.shape_keys is not None
                  and o.data.shape_keys.as_pointer() in idbs]
        meshes.sort(key=lambda o: o != self.head)
        keyed = {r.channel for r in rows} | set(FACE_CHANNELS)
        return FittedPlan(ch, "fitted to this head (Fit to Character)", [r for r in rows if r.control in tongue_controls],
                          fitted + tongue, dict(base.bounds) if base else {},
                          [c for c in FACE_CHANNELS + TONGUE_CHANNELS if c not in keyed], meshes, False, owners,
                          fit=self.fit)


def plan_keys(context, ch: targets.Character) -> targets.KeyPlan:
    """How Generate (and the batch's .blend) key the character: through its fit when the head has
    a current one, else `targets.plan_keys` (by name or its Name Map), as without a fit.
    LookupError if the fit is stale (the rig changed) or damaged: refit, or Clear Fit."""
    fitted = fitted_character(context, ch.head)
    return targets.plan_keys(ch) if fitted is None else fitted.plan(ch)


def fitted_character(context, head: bpy.types.Object | None) -> Fitted | None:
    """The head's fit if it has one (None: key by name, as without this feature).

    LookupError if the rig changed since the fit, or the stored fit is damaged: refit (or Clear Fit).
    """
    from ..weights_io.character import CharacterFileError
    if head is None or FIT_PROP not in head:
        return None
    try:
        fit = stored_fit(head)
    except CharacterFileError as err:
        raise LookupError(f"{err}: click Fit Character again (or Clear Fit)") from err
    try:
        check_current(context, head, fit)
    except cf.CharacterFitError as err:
        raise LookupError(str(err)) from err
    return Fitted(head, fit)


# ------------------------------------------------------------------------------ operators

def _errors():
    from ..weights_io.character import CharacterFileError
    return (cf.CharacterFitError, CharacterFileError, LookupError)


class VOICE2FACE_OT_fit_character(bpy.types.Operator):
    """Train a Mesh2Rig on this head's own rig, so Generate keys its own controls (lips meet on p, b, m)"""

    bl_idname = "voice2face.fit_character"
    bl_label = "Fit Character"
    bl_options = {"REGISTER", "UNDO"}

    samples: IntProperty(name="Samples", default=24000, min=1000, max=200000, description="Random rig samples to train on")
    epochs: IntProperty(name="Epochs", default=40, min=1, max=500)

    _timer = None
    _fitter = None

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def _prepare(self, context):
        self._t0 = time.perf_counter()
        self._head_obj = targets.require_head(context, "fit")
        rig, _ = gather_rig(context, self._head_obj)
        try:
            lm = landmarks_for(rig, self._head_obj)
            self._fitter = _m2r().CharacterFitter(rig, lm, self.samples, epochs=self.epochs)
        except cf.CharacterFitError as err:
            if "cannot open the mouth" in str(err):
                raise
            names = ", ".join(n.split(":", 1)[1] for n in rig.control_names[:6])
            raise cf.CharacterFitError(
                f"'{self._head_obj.name}'s rig cannot open the mouth: none of its controls ({names}"
                f"{'…' if rig.n_controls > 6 else ''}) parts the lips as a jaw does ({err}). Add a jawOpen shape key "
                "or a jaw bone; if the head has one, set the lip landmarks by hand (Set Landmark)") from err

    def _finish(self, context, cancelled: bool):
        if cancelled:
            self.report({"WARNING"}, f"Fit Character cancelled after {self._fitter.steps_done} of "
                                     f"{self._fitter.steps_total} epochs; the head is unchanged")
            return {"CANCELLED"}
        fit = self._fitter.result()
        store_fit(self._head_obj, fit)
        found = [n for n, s in fit.landmarks.source.items() if s == "detected"]
        msg = (f"Fitted '{self._head_obj.name}': {fit.report.summary()}; landmarks "
               f"{'detected' if found else 'as set'}" + (f" ({len(found)} found automatically)" if found else ""))
        print(f"Voice2Face: {msg}", flush=True)
        self.report({"INFO"}, msg)
        return {"FINISHED"}

    def execute(self, context):
        try:
            self._prepare(context)
            while not self._fitter.done:
                self._fitter.step()
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        return self._finish(context, cancelled=False)

    def invoke(self, context, event):
        if bpy.app.background or context.window is None:
            return self.execute(context)
        try:
            self._prepare(context)
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        modal.start(self, context, self._fitter.steps_total, 0.02)
        return {"RUNNING_MODAL"}

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"}:
            self._end_modal(context)
            return self._finish(context, cancelled=True)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        f = self._fitter
        f.step()
        modal.show(context, f.steps_done, f"Fit Character: epoch {f.steps_done}/{f.steps_total}, "
                                          f"loss {f.loss:.5f} (Esc to cancel)")
        if f.done:
            self._end_modal(context)
            return self._finish(context, cancelled=False)
        return {"RUNNING_MODAL"}

    def _end_modal(self, context):
        modal.end(self, context)

    def cancel(self, context):
        self._end_modal(context)


class VOICE2FACE_OT_set_landmark(bpy.types.Operator):
    """Make the selected vertices of the head this landmark (the next Fit Character uses it)"""

    bl_idname = "voice2face.set_landmark"
    bl_label = "Set Landmark"
    bl_options = {"REGISTER", "UNDO"}

    landmark: EnumProperty(name="Landmark", items=_LANDMARK_ITEMS)
    vertices: StringProperty(name="Vertices", default="",
                             description="Vertex indices, comma separated; empty = the selected vertices")

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "MESH"

    def execute(self, context):
        head = context.active_object
        if head.mode == "EDIT":
            head.update_from_editmode()
        try:
            idx = [int(t) for t in self.vertices.replace(" ", "").split(",") if t] if self.vertices else \
                [v.index for v in head.data.vertices if v.select]
        except ValueError:
            self.report({"ERROR"}, f"Vertices '{self.vertices}': give vertex indices separated by commas")
            return {"CANCELLED"}
        n = len(head.data.vertices)
        if not idx or min(idx) < 0 or max(idx) >= n:
            self.report({"ERROR"}, "Select one or a few vertices of the head (in Edit Mode) for the landmark "
                                   f"'{self.landmark}'" + (f"; indices must be below {n}" if idx else ""))
            return {"CANCELLED"}
        mode = head.mode
        if mode == "EDIT":
            bpy.ops.object.mode_set(mode="OBJECT")
        write_landmarks(head, {self.landmark: np.array(idx)})
        if mode == "EDIT":
            bpy.ops.object.mode_set(mode="EDIT")
        self.report({"INFO"}, f"Landmark '{self.landmark}' = {len(idx)} vertex(es) of '{head.name}'; "
                              "click Fit Character to use it")
        return {"FINISHED"}


class VOICE2FACE_OT_detect_landmarks(bpy.types.Operator):
    """Find the mouth landmarks from the head's geometry and shape keys, as vertex groups to check and correct"""

    bl_idname = "voice2face.detect_landmarks"
    bl_label = "Detect Landmarks"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.scene is not None

    def execute(self, context):
        try:
            head = targets.require_head(context, "fit")
            rig, _ = gather_rig(context, head)
            lm = cf.detect_landmarks(rig)
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        write_landmarks(head, lm.vertices)
        self.report({"INFO"}, f"Landmarks on '{head.name}': {', '.join(cf.LANDMARKS)} (vertex groups; jaw opener "
                              f"'{rig.control_names[lm.opener].split(':', 1)[1]}')")
        return {"FINISHED"}


class VOICE2FACE_OT_clear_fit(bpy.types.Operator):
    """Remove the fitted solver from the head: Generate keys it by name again"""

    bl_idname = "voice2face.clear_fit"
    bl_label = "Clear Fit"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and FIT_PROP in context.active_object

    def execute(self, context):
        obj = context.active_object
        for prop in (FIT_PROP, FIT_INFO_PROP):
            if prop in obj:
                del obj[prop]
        self.report({"INFO"}, f"Removed the fit from '{context.active_object.name}'")
        return {"FINISHED"}


class VOICE2FACE_OT_export_fit(bpy.types.Operator, ExportHelper):
    """Save the head's fit as .json + .safetensors (with the rig's fingerprint)"""

    bl_idname = "voice2face.export_fit"
    bl_label = "Export Fit"
    filename_ext = ".json"

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and FIT_PROP in context.active_object

    def execute(self, context):
        from ..weights_io.character import save_fit
        try:
            js, st = save_fit(stored_fit(context.active_object), bpy.path.abspath(self.filepath))
        except _errors() as err:
            self.report({"ERROR"}, str(err))
            return {"CANCELLED"}
        self.report({"INFO"}, f"Saved {js.name} and {st.name}")
        return {"FINISHED"}


class VOICE2FACE_OT_import_fit(bpy.types.Operator, ImportHelper):
    """Load a fit (.json + .safetensors) onto the active head; refused if it was fitted on another rig"""

    bl_idname = "voice2face.import_fit"
    bl_label = "Import Fit"
    bl_options = {"REGISTER", "UNDO"}
    filename_ext = ".json"

    @classmethod
    def poll(cls, context):
        return context.active_object is not None and context.active_object.type == "MESH"

    def execute(self, context):
        from ..weights_io.character import load_fit
        head = context.active_object
        try:
            fit = load_fit(bpy.path.abspath(self.filepath))
            check_current(context, head, fit)
        except _errors() as err:
            self.report({"ERROR"}, f"{err}" if "changed" not in str(err) else
                        f"{self.filepath} was fitted on another rig than '{head.name}'s: click Fit Character to refit")
            return {"CANCELLED"}
        store_fit(head, fit)
        self.report({"INFO"}, f"Loaded the fit onto '{head.name}'")
        return {"FINISHED"}


CLASSES = (VOICE2FACE_OT_fit_character, VOICE2FACE_OT_set_landmark, VOICE2FACE_OT_detect_landmarks,
           VOICE2FACE_OT_clear_fit, VOICE2FACE_OT_export_fit, VOICE2FACE_OT_import_fit)
