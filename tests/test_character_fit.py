"""Fit to Character through bpy: heads whose rigs differ from the template's get their own Mesh2Rig.

Synthetic heads are built from the template's geometry so the expected mouth is known exactly:
other names, another seal convention, another orientation and unit, a bone jaw, visemes only,
and a head with no mouth controls (refused, nothing changed).
"""
from pathlib import Path

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from voice2face.core.head import channels, rig  # noqa: E402
from voice2face.core.head.template_head import template_head  # noqa: E402
from voice2face.core.runtime import character_fit as cf  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FAST = dict(samples=8000, epochs=15)  # a quick fit: enough for these shapes (the bench fits with the defaults)


pytestmark = pytest.mark.usefixtures("addon")


def _v(**kw) -> np.ndarray:
    v = np.zeros(len(channels.FACE_CHANNELS))
    for k, x in kw.items():
        v[channels.FACE_CHANNELS.index(k)] = x
    return v


def _template_pose(**kw) -> np.ndarray:
    return rig.face_vertices(_v(**kw), dtype=np.float64)[0]


# mouth shapes the fitted heads must reproduce (template rig frames)
SHAPES = {
    "rest": _v(),
    "open": _v(jawOpen=0.45),  # within every variant's range (JawDrop = the template's jaw at 0.5)
    "sealed": _v(jawOpen=0.3, mouthClose=0.6),
    "smile": _v(jawOpen=0.2, mouthSmileLeft=0.6, mouthSmileRight=0.6),
    "pucker": _v(jawOpen=0.1, mouthPucker=0.7),
}
# a fixed rotation (the face looks along +X instead of -Y) and a unit change (centimetres)
ROT = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
CM = 100.0


def _mesh_head(name, basis, keys: dict[str, np.ndarray], transform=lambda p: p, scale=1.0):
    h = template_head()
    mesh = bpy.data.meshes.new(name)
    mesh.from_pydata(transform(basis).tolist(), [], h.face_lists())
    obj = bpy.data.objects.new(name, mesh)
    bpy.context.scene.collection.objects.link(obj)
    obj.scale = (scale,) * 3
    obj.shape_key_add(name="Basis", from_mix=False)
    for k, pos in keys.items():
        kb = obj.shape_key_add(name=k, from_mix=False)
        kb.data.foreach_set("co", transform(pos).astype(np.float32).ravel())
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    obj.select_set(True)
    bpy.context.view_layer.objects.active = obj
    return obj


def arkit_like_head():
    """Shape keys only, other names, seals at LipsTogether = JawDrop, face along +X, in centimetres."""
    b = template_head().face_basis
    jaw = _template_pose(jawOpen=0.5)
    keys = {"JawDrop": jaw, "LipsTogether": b + (_template_pose(jawOpen=0.5, mouthClose=1.0) - jaw)}
    for src, dst in (("mouthSmileLeft", "Smile_L"), ("mouthSmileRight", "Smile_R"), ("mouthPucker", "Pucker"),
                     ("mouthFunnel", "Funnel"), ("mouthStretchLeft", "Stretch_L"), ("mouthStretchRight", "Stretch_R")):
        keys[dst] = _template_pose(**{src: 1.0})
    keys["BrowUp"] = b + np.where(b[:, 2:] > 0.03, [0.0, 0.0, 0.004], 0.0)  # not a mouth control
    return _mesh_head("ArkitLike", b, keys, lambda p: (p @ ROT.T) * CM, 1.0 / CM)


def bone_jaw_head():
    """The template head with its jaw bone renamed 'Mandible' and its keys renamed."""
    bpy.ops.voice2face.add_template_head()
    head, arm = bpy.data.objects["V2F_Head"], bpy.data.objects["V2F_Rig"]
    arm.data.bones["jaw"].name = "Mandible"  # Blender renames the vertex groups with it
    assert "Mandible" in head.vertex_groups
    for kb in head.data.shape_keys.key_blocks[1:]:
        kb.name = "m_" + kb.name
    return head, arm


VISEMES = {
    "viseme_sil": _v(), "viseme_PP": _v(mouthPressLeft=0.8, mouthPressRight=0.8), "viseme_FF": _v(jawOpen=0.1, mouthRollLower=0.7),
    "viseme_TH": _v(jawOpen=0.15), "viseme_DD": _v(jawOpen=0.25), "viseme_kk": _v(jawOpen=0.3),
    "viseme_CH": _v(jawOpen=0.15, mouthFunnel=0.6), "viseme_SS": _v(jawOpen=0.08, mouthStretchLeft=0.4, mouthStretchRight=0.4),
    "viseme_nn": _v(jawOpen=0.15), "viseme_RR": _v(jawOpen=0.15, mouthPucker=0.4),
    "viseme_aa": _v(jawOpen=0.7), "viseme_E": _v(jawOpen=0.35, mouthSmileLeft=0.4, mouthSmileRight=0.4),
    "viseme_I": _v(jawOpen=0.2, mouthSmileLeft=0.6, mouthSmileRight=0.6), "viseme_O": _v(jawOpen=0.4, mouthFunnel=0.7),
    "viseme_U": _v(jawOpen=0.12, mouthPucker=0.9),
}


def viseme_head():
    b = template_head().face_basis
    return _mesh_head("Visemes", b, {k: rig.face_vertices(v, dtype=np.float64)[0] for k, v in VISEMES.items()})


def fit(head):
    from voice2face.operators import character
    for o in bpy.context.view_layer.objects:
        o.select_set(False)
    head.select_set(True)
    bpy.context.view_layer.objects.active = head
    assert bpy.ops.voice2face.fit_character(**FAST) == {"FINISHED"}
    return character.stored_fit(head)


def _check_shapes(fitted, tol_mm: float, tol_shape: float, best_max: float = 0.1):
    """Each known mouth shape: the centre lip gap is the template's carried to this mouth (within tol_mm at
    the head's real scale; sealed lips meet within 1 mm, none cross by more than 0.5 mm), and the landmarks
    are where the rig can best put them: within tol_shape mouth widths of a long (600-step) solve's error."""
    from voice2face.core.runtime.character_mesh2rig import carry_gap_mm
    tc = cf.template_carrier()
    k = fitted.frame.scale * fitted.rig.unit_m / (tc.frame.scale * tc.rig.unit_m)
    names = list(SHAPES)
    vals = np.stack([SHAPES[n] for n in names])
    ctrl = fitted.controls_for_template(vals)
    got = fitted.gap_m(ctrl) * 1000
    t_rest = tc.gap_m(SHAPES["rest"][None])[0] * 1000
    c_rest = fitted.gap_m(np.zeros((1, fitted.rig.n_controls)))[0] * 1000
    want = carry_gap_mm(np.maximum(tc.gap_m(vals) * 1000, 0.0), t_rest, c_rest, k)
    target = fitted.carry(tc.features(vals))

    def shape_err(c):
        return np.abs(cf.features(fitted.points(c), fitted.rest, fitted.frame) - target)[:, :3 * len(cf.LANDMARKS)].max(1)
    err, best = shape_err(ctrl), shape_err(fitted.solve(target, steps=600))
    for i, n in enumerate(names):
        assert abs(got[i] - want[i]) <= tol_mm, (n, got[i], want[i])
        assert err[i] <= best[i] + tol_shape and best[i] < best_max, (n, err[i], best[i])
    assert abs(got[names.index("sealed")]) <= 1.0 and got.min() >= -0.5
    assert got[names.index("open")] > 5 * max(got[names.index("rest")], 0.5)


def test_the_numpy_rig_equals_blenders_evaluation_with_bones_and_keys(scene):
    from voice2face.operators import character
    head, arm = bone_jaw_head()
    rg, found_arm = character.gather_rig(bpy.context, head)
    assert found_arm is arm and rg.bone_names == ["Mandible"]  # the root bone moves everything: not a face bone
    rng = np.random.default_rng(0)
    values = np.zeros(rg.n_controls)
    for i in rng.choice(len(rg.key_names), 5, replace=False):
        values[i] = rng.uniform(0.2, 1.0)
        head.data.shape_keys.key_blocks[rg.key_names[i]].value = values[i]
    values[-1] = 0.27
    arm.pose.bones["Mandible"].rotation_mode = "XYZ"
    arm.pose.bones["Mandible"].rotation_euler = (0.27, 0.0, 0.0)
    dg = bpy.context.evaluated_depsgraph_get()
    dg.update()
    ev = head.evaluated_get(dg)
    me = ev.to_mesh()
    co = np.empty(3 * len(me.vertices), np.float32)
    me.vertices.foreach_get("co", co)
    ev.to_mesh_clear()
    ours = rg.evaluate(values[None])[0]
    assert np.abs(co.reshape(-1, 3) - ours).max() < 2e-6


def test_landmarks_are_found_alike_in_any_orientation_and_unit(scene):
    from voice2face.operators import character
    head = arkit_like_head()
    rg, _ = character.gather_rig(bpy.context, head)
    lm = cf.detect_landmarks(rg)
    assert rg.control_names[lm.opener] == "key:JawDrop"
    groups = template_head().vertex_groups
    assert set(lm.vertices["lip_upper_center"]) <= set(groups["lip_upper_center"].tolist())
    assert set(lm.vertices["lip_lower_center"]) <= set(groups["lip_lower_center"].tolist())
    frame = cf.mouth_frame(rg, lm)
    # the same rig in the template's axes and metres: the same vertices, the frame turned with the head
    back = cf.RigModel(rg.basis @ ROT / CM, rg.deltas @ ROT / CM, rg.key_names, rg.key_range)
    lm_back = cf.detect_landmarks(back)
    assert all(np.array_equal(lm.vertices[n], lm_back.vertices[n]) for n in cf.LANDMARKS)
    t = cf.mouth_frame(back, lm_back)
    assert np.allclose(frame.axes, t.axes @ ROT.T, atol=1e-6) and np.isclose(frame.scale, CM * t.scale)
    assert np.isclose(rg.unit_m, 1.0 / CM)
    left = rg.basis[lm.vertices["lip_corner_left"]].mean(0) @ ROT  # back in template axes
    assert left[0] > 0  # the character's left is found as the template's +X, after the rotation


@pytest.mark.parametrize("kind", ["arkit_like", "bone_jaw", "visemes"])
def test_a_fit_reproduces_known_mouth_shapes(scene, kind):
    head = {"arkit_like": arkit_like_head, "bone_jaw": lambda: bone_jaw_head()[0], "visemes": viseme_head}[kind]()
    fitted = fit(head)
    names = fitted.rig.control_names
    assert not any("BrowUp" in n for n in names)  # only mouth controls are solved for
    if kind == "bone_jaw":
        assert "bone:Mandible" in names
    for n in cf.LANDMARKS:
        assert n in head.vertex_groups  # stored on the head, correctable
    # visemes cannot hold a half-open jaw with sealed lips: the lips meet, the chin is where a viseme puts it
    tol = {"arkit_like": (0.6, 0.01, 0.1), "bone_jaw": (0.6, 0.01, 0.1), "visemes": (1.0, 0.02, 0.2)}[kind]
    _check_shapes(fitted, *tol)


def test_a_changed_rig_is_detected_and_a_refit_follows_it(scene):
    from voice2face.operators import character
    head = arkit_like_head()
    first = fit(head)
    assert character.fitted_character(bpy.context, head) is not None
    kb = head.data.shape_keys.key_blocks["LipsTogether"]
    basis = head.data.shape_keys.reference_key
    n = len(head.data.vertices)
    a, b = np.empty(3 * n, np.float32), np.empty(3 * n, np.float32)
    kb.data.foreach_get("co", a)
    basis.data.foreach_get("co", b)
    kb.data.foreach_set("co", b + 1.5 * (a - b))  # the seal now needs LipsTogether = JawDrop / 1.5
    with pytest.raises(LookupError, match="changed since it was fitted"):
        character.fitted_character(bpy.context, head)
    second = fit(head)
    assert second.fingerprint != first.fingerprint
    assert character.fitted_character(bpy.context, head) is not None
    _check_shapes(second, 0.6, 0.01)


def test_a_head_that_cannot_move_its_mouth_is_refused_and_left_unchanged(scene):
    b = template_head().face_basis
    head = _mesh_head("NoMouth", b, {"BrowUp": b + np.where(b[:, 2:] > 0.03, [0.0, 0.0, 0.004], 0.0),
                                     "BlinkL": b + np.where((b[:, :1] > 0.02) & (b[:, 2:] > 0.005), [0.0, 0.0, -0.003], 0.0)})
    groups = len(head.vertex_groups)
    with pytest.raises(RuntimeError, match="cannot open the mouth|could not find the lips"):
        bpy.ops.voice2face.fit_character(**FAST)
    assert len(head.vertex_groups) == groups and "voice2face_fit" not in head


def test_fit_files_round_trip_and_bad_files_name_the_field(scene, tmp_path):
    import json

    from voice2face.operators import character
    from voice2face.weights_io.character import CharacterFileError, load_fit, save_fit
    head = viseme_head()
    fitted = fit(head)
    js, st = save_fit(fitted, tmp_path / "visemes")
    again = load_fit(js)
    vals = np.stack(list(SHAPES.values()))
    assert np.allclose(again.controls_for_template(vals), fitted.controls_for_template(vals), atol=1e-6)
    assert again.fingerprint == fitted.fingerprint == character.stored_fit(head).fingerprint
    meta = json.loads(js.read_text())
    del meta["key_names"]
    js.write_text(json.dumps(meta))
    with pytest.raises(CharacterFileError, match="key_names"):
        load_fit(js)
    st.write_bytes(b"not a safetensors file")
    with pytest.raises(CharacterFileError, match="safetensors"):
        load_fit(st)
    # a fit of another rig is refused on import, naming the reason
    save_fit(fitted, tmp_path / "ok")
    other = arkit_like_head()
    with pytest.raises(RuntimeError, match="another rig"):
        bpy.ops.voice2face.import_fit(filepath=str(tmp_path / "ok.json"))
    assert "voice2face_fit" not in other


def test_generate_keys_a_fitted_head_through_its_fit_and_an_unfitted_one_as_before(scene):
    from voice2face.operators import keying
    head = viseme_head()
    se = scene.sequence_editor_create()
    se.active_strip = se.strips.new_sound("line", str(ROOT / "samples" / "sample_line.wav"), 1, 1)
    frames = np.arange(1, 60)
    assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}  # unfitted: the by-name (viseme map) path
    before = keying.read_curves(head.data.shape_keys, frames)
    fitted = fit(head)
    bpy.context.view_layer.objects.active = head
    assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
    curves = keying.read_curves(head.data.shape_keys, frames)
    keyed = {p.split('"')[1] for p, _ in curves}
    assert keyed == set(fitted.rig.key_names) and all(n.startswith("viseme_") for n in keyed)
    pp = np.array(curves[('key_blocks["viseme_PP"].value', 0)])
    assert pp.max() > 0.3  # the sample line's /b/ and /m/ at its start press the lips
    assert any(not np.allclose(curves[k], before[k], atol=1e-3) for k in curves if k in before)
    # Clear Fit: back to exactly the unfitted keys
    assert bpy.ops.voice2face.clear_fit() == {"FINISHED"}
    assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
    again = keying.read_curves(head.data.shape_keys, frames)
    assert again.keys() == before.keys() and all(np.allclose(again[k], before[k]) for k in before)


def test_fit_in_the_ui_shows_progress_and_esc_leaves_the_head_unchanged(scene):
    from types import SimpleNamespace
    from unittest import mock

    from voice2face.operators.character import VOICE2FACE_OT_fit_character as Op
    head = viseme_head()
    calls = []
    wm = SimpleNamespace(event_timer_add=lambda *a, **k: calls.append("timer_add") or "t",
                         event_timer_remove=lambda t: calls.append("timer_remove"),
                         modal_handler_add=lambda op: calls.append("modal"),
                         progress_begin=lambda a, b: calls.append(("begin", b)),
                         progress_update=lambda v: calls.append(("progress", v)),
                         progress_end=lambda: calls.append("end"))
    status = []

    class Ctx:
        window, window_manager = object(), wm
        workspace = SimpleNamespace(status_text_set=status.append)

        def __getattr__(self, name):
            return getattr(bpy.context, name)

    class Driver:
        samples, epochs, _timer, _fitter = 4000, 30, None, None
        reports = []
        _prepare, _finish, _end_modal, modal, invoke = Op._prepare, Op._finish, Op._end_modal, Op.modal, Op.invoke

        def report(self, kind, msg):
            self.reports.append((kind, msg))

    op, ctx = Driver(), Ctx()
    with mock.patch.object(bpy, "app", SimpleNamespace(background=False)):
        assert op.invoke(ctx, SimpleNamespace(type="LEFTMOUSE")) == {"RUNNING_MODAL"}
    assert op.modal(ctx, SimpleNamespace(type="TIMER")) == {"RUNNING_MODAL"}
    assert op.modal(ctx, SimpleNamespace(type="MOUSEMOVE")) == {"PASS_THROUGH"}
    assert op.modal(ctx, SimpleNamespace(type="ESC")) == {"CANCELLED"}
    assert ("progress", 1) in calls and calls[-2:] == ["timer_remove", "end"] and status[-1] is None
    assert any("Esc to cancel" in (s or "") for s in status)
    assert "voice2face_fit" not in head and not any(n in head.vertex_groups for n in cf.LANDMARKS)
    assert "cancelled" in op.reports[-1][1]


def test_the_batch_keys_a_fitted_head_of_a_blend_through_its_fit(scene, tmp_path):
    """The batch's .blend side (operators/batch.build_blend) on a scene whose head is fitted."""
    from voice2face.core.runtime.batch import Line, curve_document, write_curves
    from voice2face.core.runtime.lines import LINE_CHANNELS
    from voice2face.operators import batch, character, keying
    head = viseme_head()
    fitted = fit(head)
    scene_path = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(scene_path))
    frames = np.stack([SHAPES[n] for n in ("rest", "sealed", "open", "sealed", "rest")])  # 5 frames at 30 fps
    values = np.concatenate([frames, np.zeros((len(frames), len(LINE_CHANNELS) - frames.shape[1]))], 1)
    curves = tmp_path / "line1.json"
    write_curves(curves, curve_document("line1", 30, LINE_CHANNELS, values, "line1.wav", len(frames) / 30, "m", "p"))
    keyed, problems, _ = batch.build_blend([(Line("line1", tmp_path / "line1.wav"), curves)], tmp_path / "out.blend",
                                           scene_path, "Visemes", log=lambda s: None)
    assert keyed == 1 and not problems
    bpy.ops.wm.open_mainfile(filepath=str(tmp_path / "out.blend"))
    head = bpy.data.objects["Visemes"]
    got = keying.read_curves(head.data.shape_keys, np.arange(1, 6))
    assert {p.split('"')[1] for p, _ in got} == set(fitted.rig.key_names)
    fps = bpy.context.scene.render.fps / bpy.context.scene.render.fps_base
    want = character.stored_fit(head).controls_for_template(
        np.stack([np.interp(np.arange(5) / fps, np.arange(5) / 30, frames[:, c]) for c in range(frames.shape[1])], 1))
    for i, name in enumerate(fitted.rig.key_names):
        assert np.allclose(got[(f'key_blocks["{name}"].value', 0)], want[:, i], atol=1e-4), name


def test_a_landmark_set_by_hand_is_used_and_a_bad_one_is_refused(scene):
    from voice2face.operators import character
    head = arkit_like_head()
    with pytest.raises(RuntimeError, match="indices must be below"):
        bpy.ops.voice2face.set_landmark(landmark="lip_upper_center", vertices=f"1,{len(head.data.vertices)}")
    assert "lip_upper_center" not in head.vertex_groups
    assert bpy.ops.voice2face.set_landmark(landmark="lip_upper_center", vertices="2784, 2785, 2786") == {"FINISHED"}
    rg, _ = character.gather_rig(bpy.context, head)
    lm = character.landmarks_for(rg, head)
    assert lm.vertices["lip_upper_center"].tolist() == [2784, 2785, 2786] and lm.source["lip_upper_center"] == "user"
    assert lm.source["lip_lower_center"] == "detected"
