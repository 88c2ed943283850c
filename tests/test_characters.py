"""Characters other than the template head, in Blender (bpy, background mode): naming conventions,
name maps, visemes, a multi-mesh game avatar, two heads on one strip, linked and overridden heads,
the full report, and previews that frame the mouth."""
import json
from pathlib import Path

import numpy as np
import pytest
from blender_helpers import keyed

bpy = pytest.importorskip("bpy")

from voice2face.core.head import channels  # noqa: E402
from voice2face.core.runtime import name_map  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"
FPS = 24
AVATAR = ROOT / "tests" / "data" / "heads" / "RPM_Template_Mesh_XR.glb"  # MIT, Ready Player Me; LICENSE.md beside it
needs_avatar = pytest.mark.skipif(not AVATAR.exists(), reason=f"{AVATAR} is missing")


pytestmark = pytest.mark.usefixtures("addon")


@pytest.fixture(scope="module")
def expected():
    """Model channel -> the values Generate keys at scene frames 1.. for the sample line (strip at frame 1)."""
    from voice2face.core.runtime.audio import load_audio
    from voice2face.core.runtime.lines import LINE_CHANNELS, line_curves
    from voice2face.core.runtime.retime import curves_at_times
    from voice2face.weights_io.bundle import cached_bundle
    from voice2face.weights_io.presets import choose_style
    model = cached_bundle()
    values = line_curves(model, load_audio(SAMPLE), choose_style(model, "neutral"))
    assert LINE_CHANNELS == name_map.CHANNELS

    def at(frames):
        return dict(zip(name_map.CHANNELS, curves_at_times(values, (np.asarray(frames) - 1) / FPS).T))
    return at


def add_strip(scene, name="line"):
    se = scene.sequence_editor_create()
    strip = se.strips.new_sound(name, str(SAMPLE), 1, 1)
    se.active_strip = strip
    return strip


def mesh_with_keys(name, keys, parent=None, offset=0.01):
    """A monkey mesh with a Basis and shape keys `keys`, each moving every vertex by `offset` in Z."""
    bpy.ops.mesh.primitive_monkey_add()
    obj = bpy.context.active_object
    obj.name = obj.data.name = name
    obj.shape_key_add(name="Basis")
    for k in keys:
        kb = obj.shape_key_add(name=k, from_mix=False)
        co = np.empty(3 * len(obj.data.vertices), np.float32)
        kb.data.foreach_get("co", co)
        co[2::3] += offset
        kb.data.foreach_set("co", co)
    obj.parent = parent
    return obj


def generate(head, **kw):
    bpy.context.scene.voice2face.head = head
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        return bpy.ops.voice2face.generate_lipsync(**kw)


def shape_curves(obj):
    """Shape key name -> keyed values on the object's Key."""
    return {p[len('key_blocks["'):-len('"].value')]: v for (p, _), (_, v) in keyed(obj.data.shape_keys).items()}


def snapshot():
    """What a refused Generate must leave untouched."""
    def action_of(idb):
        ad = getattr(idb, "animation_data", None)
        return ad.action.name if ad and ad.action else None
    return (sorted(o.name for o in bpy.data.objects), sorted((a.name, a.use_fake_user) for a in bpy.data.actions),
            {o.name: action_of(o) for o in bpy.data.objects},
            {k.name: ([b.value for b in k.key_blocks], action_of(k)) for k in bpy.data.shape_keys})


def lr(c):
    return name_map._lr_name(c)


CONVENTION_NAMES = {
    "ARKIT_LR": lr,
    "AK_PREFIX": lambda c: f"AK_{name_map.CHANNELS.index(c) + 1:02d}_{c[0].upper()}{c[1:]}",
    "LIVE_LINK": lambda c: c[0].upper() + c[1:],
}


@pytest.mark.parametrize("convention", sorted(CONVENTION_NAMES))
def test_a_head_in_another_naming_convention_is_keyed_on_its_own_names(scene, capfd, expected, convention):
    to_name = CONVENTION_NAMES[convention]
    names = [to_name(c) for c in name_map.CHANNELS]
    head = mesh_with_keys("Face", names + ["browDown_L", "eyeBlink_L"])
    add_strip(scene)
    assert generate(head) == {"FINISHED"}
    curves = shape_curves(head)
    assert set(curves) == set(names), "every model channel on the head's own key, and nothing else"
    frames = keyed(head.data.shape_keys)[next(iter(keyed(head.data.shape_keys)))][0]
    want = expected(frames)
    for c in name_map.CHANNELS:
        assert np.abs(curves[to_name(c)] - want[c]).max() < 1e-4, c
    out = capfd.readouterr().out
    assert name_map.BY_ID[convention].label in out
    assert "missing (0): none" in out
    if convention == "ARKIT_LR":  # the unsided names are ARKit's own: keyed by name; the sided ones mapped
        assert "mouthSmileLeft -> mouthSmile_L" in out and "keyed by name (16)" in out


def test_a_viseme_head_is_keyed_by_the_fixed_viseme_map(scene, capfd):
    visemes = [f"viseme_{v}" for v in name_map.VISEMES]
    head = mesh_with_keys("VisemeHead", visemes)
    add_strip(scene)
    assert generate(head) == {"FINISHED"}
    curves = shape_curves(head)
    assert {"viseme_PP", "viseme_aa", "viseme_E", "viseme_I", "viseme_O", "viseme_U"} <= set(curves) <= set(visemes)
    assert all(v.min() >= 0.0 and v.max() <= 1.0 for v in curves.values())
    phones = json.loads(SAMPLE.with_suffix(".json").read_text())["phones"]
    frames = keyed(head.data.shape_keys)[('key_blocks["viseme_PP"].value', 0)][0]

    def at(p):
        return int(np.argmin(np.abs(frames - (1 + FPS * (p["start"] + p["end"]) / 2))))
    bilabial = [at(p) for p in phones if p["phone"] in ("p", "b", "m")]
    vowels = [at(p) for p in phones if p["phone"] in ("aa", "ae", "ao", "eh")]
    pp, aa = curves["viseme_PP"], curves["viseme_aa"]
    assert np.median(pp[bilabial]) > 0.5 and np.median(pp[vowels]) < 0.2, (pp[bilabial], pp[vowels])
    assert np.median(aa[vowels]) > np.median(aa[bilabial]) + 0.2
    out = capfd.readouterr().out
    assert "Oculus visemes" in out and "approximate" in out and "Fit to Character" in out


@needs_avatar
def test_a_game_avatar_keys_teeth_and_beard_with_the_head_and_no_eye_as_tongue(scene, capfd):
    from voice2face.operators import targets
    bpy.ops.import_scene.gltf(filepath=str(AVATAR))
    obs = bpy.data.objects
    head, teeth, beard = obs["Wolf3D_Head"], obs["Wolf3D_Teeth"], obs["Wolf3D_Beard"]
    assert [o.name for o in targets.key_sharing_meshes(head)] == ["EyeLeft", "EyeRight", "Wolf3D_Beard", "Wolf3D_Teeth"]
    assert targets.find_tongue(head, targets.find_rig(head)) is None
    add_strip(scene)
    assert generate(head) == {"FINISHED"}
    action = head.data.shape_keys.animation_data.action
    assert teeth.data.shape_keys.animation_data.action == action == beard.data.shape_keys.animation_data.action
    on_head, on_teeth, on_beard = shape_curves(head), shape_curves(teeth), shape_curves(beard)
    assert {"jawOpen", "mouthClose", "mouthSmileLeft", "tongueOut"} <= set(on_head)
    assert set(on_teeth) == {"jawOpen", "tongueOut"}  # the keys that move the teeth (the tongue is in them)
    assert "mouthPucker" in on_beard and "tongueOut" not in on_beard
    assert np.array_equal(on_head["jawOpen"], on_teeth["jawOpen"]) and np.array_equal(on_head["jawOpen"],
                                                                                      on_beard["jawOpen"])
    for eye in ("EyeLeft", "EyeRight"):  # their mouth and tongue keys move nothing
        assert not keyed(obs[eye].data.shape_keys), f"{eye} was keyed"
    assert not any(keyed(o) for o in obs if o.type == "ARMATURE")
    out = capfd.readouterr().out
    assert "keyed on Wolf3D_Head, Wolf3D_Beard, Wolf3D_Teeth" in out
    assert "on Wolf3D_Head, Wolf3D_Beard, Wolf3D_Teeth (1): jawOpen" in out
    assert "on Wolf3D_Head, Wolf3D_Teeth (1): tongueOut" in out
    assert "truncated" not in out and all(len(x) < 1000 for x in out.splitlines())
    assert "of 'Wolf3D_Head'" in out


def test_two_heads_from_one_strip_keep_both_animations_and_the_report_names_the_head(scene, capfd):
    s = scene.voice2face
    bpy.ops.voice2face.add_template_head()
    a = (s.head, s.tongue, s.rig)
    bpy.ops.voice2face.add_template_head()
    b = (s.head, s.tongue, s.rig)
    assert a[0] != b[0] and a[2] != b[2]
    add_strip(scene)

    def gen(head, tongue, rig):
        s.tongue, s.rig = tongue, rig
        assert generate(head) == {"FINISHED"}
        return head.data.shape_keys.animation_data.action

    act_a = gen(*a)
    act_b = gen(*b)
    assert act_a.name != act_b.name  # the second head's Action is its own
    assert f"of '{b[0].name}' into '{act_b.name}'" in capfd.readouterr().out
    act_a2 = gen(*a)  # regenerate the first: the second head's animation stays
    for (head, tongue, rig), act in ((a, act_a2), (b, act_b)):
        assert head.data.shape_keys.animation_data.action == act == rig.animation_data.action
        assert tongue.data.shape_keys.animation_data.action == act
        assert len(keyed(head.data.shape_keys)) == len(channels.FACE_SHAPE_KEYS)
        assert ('pose.bones["jaw"].rotation_euler', 0) in keyed(rig)
    assert act_a2 != act_b
    assert sorted(a.name for a in bpy.data.actions) == sorted(["V2F_line", f"V2F_line_{b[0].name}"])


def _library(tmp_path) -> Path:
    """A .blend with the template head in collection 'Char'."""
    bpy.ops.voice2face.add_template_head()
    coll = bpy.data.collections.new("Char")
    bpy.context.scene.collection.children.link(coll)
    for name in ("V2F_Head", "V2F_Tongue", "V2F_Rig"):
        obj = bpy.data.objects[name]
        coll.objects.link(obj)
        bpy.context.scene.collection.objects.unlink(obj)
    path = tmp_path / "char.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = FPS
    return path


def _link(path) -> bpy.types.Collection:
    with bpy.data.libraries.load(str(path), link=True) as (_, dst):
        dst.collections = ["Char"]
    return dst.collections[0]


def test_a_linked_head_is_refused_with_what_to_do_and_nothing_changes(scene, tmp_path):
    coll = _link(_library(tmp_path))
    scene = bpy.context.scene  # _library reloaded the factory scene
    inst = bpy.data.objects.new("CharInstance", None)
    inst.instance_type, inst.instance_collection = "COLLECTION", coll
    bpy.context.scene.collection.objects.link(inst)
    head = bpy.data.objects["V2F_Head"]
    assert head.library is not None
    add_strip(scene)
    before = snapshot()
    with pytest.raises(RuntimeError) as err:
        generate(head)
    assert "library data" in str(err.value) and "Make Local" in str(err.value) and "char.blend" in str(err.value)
    assert snapshot() == before
    assert not bpy.data.actions


def test_a_library_override_head_is_refused_until_its_mesh_is_overridden_then_keys_survive_reload(scene, tmp_path):
    coll = _link(_library(tmp_path))
    scene = bpy.context.scene  # _library reloaded the factory scene
    bpy.context.scene.collection.children.link(coll)
    coll.override_hierarchy_create(bpy.context.scene, bpy.context.view_layer, do_fully_editable=True)
    bpy.context.scene.collection.children.unlink(coll)
    head = next(o for o in bpy.data.objects if o.name.startswith("V2F_Head") and o.override_library)
    add_strip(scene)
    before = snapshot()
    with pytest.raises(RuntimeError) as err:
        generate(head)
    assert "shape keys of 'V2F_Head'" in str(err.value) and "library override" in str(err.value).lower()
    assert snapshot() == before
    assert "shape keys of 'V2F_Tongue'" in str(err.value)
    for obj in (head, next(o for o in bpy.data.objects if o.name.startswith("V2F_Tongue") and o.override_library)):
        obj.data.override_create(remap_local_usages=True)  # what the message asks for: the meshes overridden
    assert generate(head) == {"FINISHED"}
    saved = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(saved))
    bpy.ops.wm.open_mainfile(filepath=str(saved))
    head = next(o for o in bpy.data.objects if o.name.startswith("V2F_Head") and o.override_library)
    assert len(keyed(head.data.shape_keys)) == len(channels.FACE_SHAPE_KEYS), "the keys survive save + reload"
    rig = next(o for o in bpy.data.objects if o.type == "ARMATURE" and o.override_library)
    assert ('pose.bones["jaw"].rotation_euler', 0) in keyed(rig)


def test_the_report_names_every_channel_keyed_mapped_and_missing(scene, capfd):
    have = ["jawOpen", "mouthClose", "mouthSmile_L", "tongueOut"]
    head = mesh_with_keys("Sparse", have)
    strip = add_strip(scene)
    strip.mute = True
    assert generate(head) == {"FINISHED"}
    out = capfd.readouterr().out
    missing = [c for c in name_map.CHANNELS if c not in ("jawOpen", "mouthClose", "mouthSmileLeft", "tongueOut")]
    line = next(x for x in out.splitlines() if "missing (" in x)
    assert line.endswith(f"missing ({len(missing)}): " + ", ".join(missing)), line
    assert "keyed by name (3): jawOpen, mouthClose, tongueOut" in out
    assert "mapped (1): mouthSmileLeft -> mouthSmile_L" in out
    assert "strip 'line' is muted" in out and "Warning:" in out  # keyed all the same, and said
    assert set(shape_curves(head)) == set(have)


def test_the_name_map_fills_from_the_convention_and_its_gains_and_rows_drive_generate(scene, expected):
    head = mesh_with_keys("Face", [lr(c) for c in channels.FACE_CHANNELS] + ["MyTongueOut"])
    scene.voice2face.head = head
    assert bpy.ops.voice2face.fill_name_map() == {"FINISHED"}
    rows = {(r.channel, r.control) for r in head.voice2face_map}
    assert ("mouthSmileLeft", "mouthSmile_L") in rows and ("tongueOut", "") in rows
    assert len(head.voice2face_map) == len(name_map.CHANNELS)
    for r in head.voice2face_map:
        if r.channel == "mouthSmileLeft":
            r.gain = 0.5
        if r.channel == "tongueOut":
            r.control = "MyTongueOut"
    add_strip(scene)
    assert generate(head) == {"FINISHED"}
    curves = shape_curves(head)
    frames = keyed(head.data.shape_keys)[('key_blocks["MyTongueOut"].value', 0)][0]
    want = expected(frames)
    assert np.abs(curves["mouthSmile_L"] - 0.5 * want["mouthSmileLeft"]).max() < 1e-4
    assert np.abs(curves["MyTongueOut"] - want["tongueOut"]).max() < 1e-4
    assert "tongueTipUp" not in curves and len(curves) == len(channels.FACE_CHANNELS) + 1

    head.voice2face_map[0].control = "NoSuchKey"  # a row naming a key the head lacks: refused, nothing changes
    before = snapshot()
    with pytest.raises(RuntimeError, match="NoSuchKey"):
        generate(head)
    assert snapshot() == before


def test_the_batch_keys_through_the_same_name_map(scene):
    from voice2face.operators import batch as bpy_batch
    from voice2face.operators import targets
    head = mesh_with_keys("Face", [lr(c) for c in name_map.CHANNELS])
    teeth = mesh_with_keys("Teeth", ["jawOpen"], parent=head)
    plan = targets.plan_keys(targets.Character(head, None, None))
    assert [o.name for o in plan.meshes] == ["Face", "Teeth"]
    values = np.linspace(0, 1, 30, dtype=np.float32)[:, None] * np.ones(len(name_map.CHANNELS), np.float32)
    doc = {"audio": {"seconds": 1.0}, "fps": 30, "values": values, "channels": list(name_map.CHANNELS)}
    action = bpy_batch.key_curves("b1", doc, plan, scene)
    assert action.name == "V2F_b1" and action.use_fake_user
    assert {"mouthSmile_L", "jawOpen"} <= set(shape_curves(head))
    assert set(shape_curves(teeth)) == {"jawOpen"}
    assert teeth.data.shape_keys.animation_data.action == action


def _preview():
    from voice2face.scripts import preview
    return preview


def _projected(scene, cam, points):
    from bpy_extras.object_utils import world_to_camera_view
    from mathutils import Vector
    bpy.context.view_layer.update()
    return np.array([tuple(world_to_camera_view(scene, cam, Vector(p)))[:2] for p in points])


def _group_centre(obj, group):
    g = obj.vertex_groups[group]
    return np.mean([obj.matrix_world @ v.co for v in obj.data.vertices if any(e.group == g.index for e in v.groups)], 0)


@pytest.mark.parametrize("view", ["FRONT", "PROFILE"])
def test_the_preview_camera_frames_the_template_heads_lips(scene, view):
    preview = _preview()
    bpy.ops.voice2face.add_template_head()
    head = bpy.data.objects["V2F_Head"]
    cam = preview.setup_camera(scene, head, view)
    lips = [_group_centre(head, "lip_upper_center"), _group_centre(head, "lip_lower_center")]
    uv = _projected(scene, cam, lips + [np.mean(lips, 0)])
    assert np.abs(uv[2] - 0.5).max() < 0.08, uv
    assert (uv > 0.1).all() and (uv < 0.9).all()


@needs_avatar
def test_the_preview_camera_frames_the_avatars_mouth_not_its_chin(scene, tmp_path):
    """The avatar has no lip groups: its mouth is found from its own lip shape keys. Its teeth, an
    independent landmark, must sit at the image centre, front and profile, and fill a fair part of it."""
    import matplotlib.pyplot as plt
    preview = _preview()
    bpy.ops.import_scene.gltf(filepath=str(AVATAR))
    head, teeth = bpy.data.objects["Wolf3D_Head"], bpy.data.objects["Wolf3D_Teeth"]
    corners = np.array([teeth.matrix_world @ v.co for v in teeth.data.vertices])
    for view in ("FRONT", "PROFILE"):
        cam = preview.setup_camera(scene, head, view)
        uv = _projected(scene, cam, [corners.mean(0), corners.min(0), corners.max(0)])
        if view == "FRONT":
            assert np.abs(uv[0] - 0.5).max() < 0.1, (view, uv)
        else:  # seen from the side the teeth sit behind the lips: height centred, depth near the centre
            assert abs(uv[0, 1] - 0.5) < 0.1 and abs(uv[0, 0] - 0.5) < 0.25, (view, uv)
        span = np.abs(uv[2] - uv[1])[0 if view == "FRONT" else 1]
        assert 0.1 < span < 0.6, (view, uv)
        image = preview.render_frames(scene, [1])[0]
        assert image.std() > 0.05  # something is in the picture
        plt.imsave(tmp_path / f"avatar_{view.lower()}.png", image)
