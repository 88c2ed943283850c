"""Out of Blender: glTF/GLB round trips of generated animation, and Live Link Face CSV (operator, batch, core)."""
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from voice2face.core.runtime import live_link

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"
RPM = ROOT / "tests" / "data" / "heads" / "RPM_Template_Mesh_XR.glb"  # MIT, Ready Player Me; LICENSE.md beside it

# The header row of Live Link Face recordings as published by tools that read them (e.g. the Blender
# Live Link Face animator built on PyLiveLinkFace, and Flutter/Dart CSV viseme loaders): copied here
# verbatim, so a change of our order or names is caught.
PUBLISHED_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,EyeLookUpLeft,"
    "EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,EyeLookOutRight,EyeLookUpRight,"
    "EyeSquintRight,EyeWideRight,JawForward,JawRight,JawLeft,JawOpen,MouthClose,MouthFunnel,MouthPucker,"
    "MouthRight,MouthLeft,MouthSmileLeft,MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,"
    "MouthDimpleRight,MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,MouthUpperUpLeft,"
    "MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,BrowOuterUpRight,CheekPuff,"
    "CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,TongueOut,HeadYaw,HeadPitch,HeadRoll,"
    "LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,RightEyePitch,RightEyeRoll")


# ------------------------------------------------------------------------------------- Live Link (core)
def test_header_is_live_link_faces():
    assert ",".join(live_link.HEADER) == PUBLISHED_HEADER
    assert len(live_link.BLENDSHAPES) == 52 and len(live_link.VALUES) == 61


@pytest.mark.parametrize("fps,rate", [(24, 30), (25, 30), (30000 / 1001, 30), (30, 30), (50, 60), (60, 60)])
def test_timecodes_count_frames_at_30_or_60_and_give_each_rows_time(fps, rate):
    n = int(3 * fps) + 2
    rows = live_link.rows({"jawOpen": np.linspace(0, 1, n)}, n, fps, start_seconds=3599.5)
    times = [live_link.parse_timecode(r[0], rate) for r in rows[1:]]
    assert np.abs(np.array(times) - (3599.5 + np.arange(n) / fps)).max() < 0.5e-3 / rate
    frames = [float(r[0].split(":")[3]) for r in rows[1:]]
    assert max(frames) < rate and (max(frames) > 30) == (rate == 60)  # what Epic's importer infers the rate from
    assert rows[1][0] == "00:59:59:15.000" if rate == 30 else rows[1][0] == "00:59:59:30.000"
    assert rows[-1][0].startswith("01:00:")


def test_values_go_to_their_columns_and_the_rest_is_zero(tmp_path):
    n = 5
    jaw, smile = np.linspace(0, 0.8, n), np.full(n, 1.4)  # out of range: clipped to 1
    path = live_link.write_csv(tmp_path / "a.csv", {"jawOpen": jaw, "mouthSmileLeft": smile, "tongueOut": jaw / 2,
                                                     "tongueUp": np.ones(n)}, n, 24)
    with path.open() as f:
        table = list(csv.reader(f))
    assert table[0] == list(live_link.HEADER) and len(table) == n + 1
    col = {name: i for i, name in enumerate(table[0])}
    body = np.array([[float(x) for x in r[1:]] for r in table[1:]])
    assert np.all(body[:, 0] == 61)
    assert np.allclose(body[:, col["JawOpen"] - 1], jaw, atol=1e-6)
    assert np.all(body[:, col["MouthSmileLeft"] - 1] == 1.0)
    assert np.allclose(body[:, col["TongueOut"] - 1], jaw / 2, atol=1e-6)
    others = [i - 1 for name, i in col.items() if name not in ("Timecode", "BlendShapeCount", "JawOpen",
                                                               "MouthSmileLeft", "TongueOut")]
    assert np.all(body[:, others] == 0)
    with pytest.raises(ValueError, match="jawOpen"):
        live_link.rows({"jawOpen": np.zeros(3)}, 4, 24)


def test_batch_writes_one_csv_per_line_beside_its_curve_file(tmp_path):
    lines = tmp_path / "lines"
    lines.mkdir()
    (lines / "hello.wav").write_bytes(SAMPLE.read_bytes())
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, str(ROOT / "scripts" / "batch.py"), str(lines), "--out", str(out),
                           "--no-blend", "--quiet", "--live-link-csv"], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    doc = json.loads((out / "curves" / "hello.json").read_text())
    with (out / "curves" / "hello.csv").open() as f:
        table = list(csv.reader(f))
    assert ",".join(table[0]) == PUBLISHED_HEADER and len(table) == doc["frame_count"] + 1
    jaw = np.array([float(r[table[0].index("JawOpen")]) for r in table[1:]])
    want = np.array(doc["values"])[:, doc["channels"].index("jawOpen")]
    assert np.abs(jaw - want).max() < 1e-6
    assert table[2][0] == "00:00:00:01.000"  # the curve file's 30 fps


# ------------------------------------------------------------------------------------------ in Blender
bpy = pytest.importorskip("bpy")
from voice2face.core.head import channels  # noqa: E402


pytestmark = pytest.mark.usefixtures("addon")


def generate_on(head, scene, strip_name="line", start=1):
    se = scene.sequence_editor_create()
    strip = se.strips.new_sound(strip_name, str(SAMPLE), 1, start)
    se.active_strip = strip
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        assert bpy.ops.voice2face.generate_lipsync(strip=strip_name) == {"FINISHED"}
    return strip


def sample_scene(meshes, rig=None, bone=None, frames=range(1, 89)):
    """Per frame: every non-basis shape key of the meshes (name order), then the bone's rotation angle."""
    scene = bpy.context.scene
    out = []
    for f in frames:
        scene.frame_set(f)
        row = []
        for o in meshes:
            keys = o.data.shape_keys.key_blocks
            row += [keys[n].value for n in sorted(k.name for k in keys[1:])]
        if rig is not None:
            row.append(rig.pose.bones[bone].matrix_basis.to_quaternion().angle)
        out.append(row)
    return np.array(out)


def mesh_named(prefix):
    """The imported mesh object for an exported one (the importer may put it under an empty of that name)."""
    return next(o for o in bpy.data.objects if o.type == "MESH" and o.name.startswith(prefix)
                and o.data.shape_keys is not None)


def round_trip(path, **settings):
    """Export the scene with Blender's glTF exporter and import it into an empty scene at the same rate."""
    bpy.ops.export_scene.gltf(filepath=str(path), **settings)
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.context.scene.render.fps = 24
    bpy.ops.import_scene.gltf(filepath=str(path))


def test_template_head_animation_round_trips_through_glb_frame_for_frame(scene, tmp_path):
    bpy.ops.voice2face.add_template_head()
    head = bpy.data.objects["V2F_Head"]
    generate_on(head, scene)
    assert scene.voice2face.rig.pose.bones["jaw"].rotation_mode == "XYZ"
    want = sample_scene([head, bpy.data.objects["V2F_Tongue"]], scene.voice2face.rig, "jaw")
    assert want[:, -1].max() > 0.05 and want[:, :-1].max() > 0.2  # the jaw and the keys do move
    round_trip(tmp_path / "head.glb")  # the exporter's defaults
    got = sample_scene([mesh_named("V2F_Head"), mesh_named("V2F_Tongue")],
                       next(o for o in bpy.data.objects if o.type == "ARMATURE"), "jaw")
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 2e-4, np.abs(got - want).max()
    assert "V2F_line" in bpy.data.actions  # the line's Action name is the glTF animation's name


@pytest.mark.skipif(not RPM.exists(), reason="the shared ARKit avatar is not on this machine")
def test_arkit_avatar_head_and_teeth_round_trip_through_glb(scene, tmp_path):
    bpy.ops.import_scene.gltf(filepath=str(RPM))
    head, teeth = bpy.data.objects["Wolf3D_Head"], bpy.data.objects["Wolf3D_Teeth"]
    s = scene.voice2face
    s.head, s.tongue = head, teeth  # the teeth mesh carries tongueOut
    generate_on(head, scene)
    want = sample_scene([head, teeth])
    assert want.max() > 0.2
    round_trip(tmp_path / "avatar.glb")
    got = sample_scene([mesh_named("Wolf3D_Head"), mesh_named("Wolf3D_Teeth")])
    assert np.abs(got - want).max() < 2e-4, np.abs(got - want).max()


def test_generate_all_nla_lines_export_at_their_times_or_one_animation_each(scene, tmp_path):
    """NLA Tracks mode: one glTF animation per track ('Voice2Face'), lines at their sequencer frames;
    Actions mode: one glTF animation per line, named after it."""
    bpy.ops.voice2face.add_template_head()
    head = bpy.data.objects["V2F_Head"]
    se = scene.sequence_editor_create()
    se.strips.new_sound("anna_01", str(SAMPLE), 2, 1)
    se.strips.new_sound("anna_02", str(SAMPLE), 2, 120)
    scene.voice2face.generation.channels = "2"
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        assert bpy.ops.voice2face.generate_all() == {"FINISHED"}
    scene.frame_start, scene.frame_end = 1, 210
    blend = tmp_path / "lines.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    frames = range(1, 208)
    want = sample_scene([head, bpy.data.objects["V2F_Tongue"]], scene.voice2face.rig, "jaw", frames)
    round_trip(tmp_path / "tracks.glb", export_animation_mode="NLA_TRACKS")
    assert sorted(a.name for a in bpy.data.actions) == ["Voice2Face"]
    got = sample_scene([mesh_named("V2F_Head"), mesh_named("V2F_Tongue")],
                       next(o for o in bpy.data.objects if o.type == "ARMATURE"), "jaw", frames)
    assert np.abs(got - want).max() < 2e-4, np.abs(got - want).max()
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    round_trip(tmp_path / "actions.glb", export_animation_mode="ACTIONS")
    names = sorted(a.name for a in bpy.data.actions)
    assert any(n.startswith("V2F_anna_01") for n in names) and any(n.startswith("V2F_anna_02") for n in names), names


# ---------------------------------------------------------------------------------- Live Link operator
def test_file_export_live_link_csv_writes_what_blender_plays(scene, tmp_path):
    from voice2face.operators.export_live_link import menu_entry
    assert menu_entry in bpy.types.TOPBAR_MT_file_export._dyn_ui_initialize()
    bpy.ops.voice2face.add_template_head()
    head = bpy.data.objects["V2F_Head"]
    strip = generate_on(head, scene, start=11)
    path = tmp_path / "line.csv"
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        assert bpy.ops.voice2face.export_live_link(filepath=str(path), frames="STRIP") == {"FINISHED"}
    with path.open() as f:
        table = list(csv.reader(f))
    n = int(strip.frame_final_end - strip.frame_final_start)
    assert ",".join(table[0]) == PUBLISHED_HEADER and len(table) == n + 1
    assert table[1][0] == "00:00:00:00.000" and table[2][0] == "00:00:00:01.250"  # 24 fps rows, 30 fps timecode
    rig, keys = scene.voice2face.rig, head.data.shape_keys.key_blocks
    frames = np.arange(strip.frame_final_start, strip.frame_final_end)
    played = {"JawOpen": [], "MouthClose": [], "TongueOut": []}
    tongue = bpy.data.objects["V2F_Tongue"].data.shape_keys.key_blocks
    for f in frames:
        scene.frame_set(int(f))
        played["JawOpen"].append(rig.pose.bones["jaw"].rotation_euler[0] / channels.JAW_MAX_ANGLE)
        played["MouthClose"].append(keys["mouthClose"].value)
        played["TongueOut"].append(tongue["tongueOut"].value)
    for col, want in played.items():
        got = np.array([float(r[table[0].index(col)]) for r in table[1:]])
        assert np.abs(got - np.clip(want, 0, 1)).max() < 1e-5, col
    assert max(float(r[table[0].index("EyeBlinkLeft")]) for r in table[1:]) == 0.0


def test_export_live_link_refuses_a_range_without_a_strip(scene, tmp_path):
    bpy.ops.voice2face.add_template_head()
    with pytest.raises(RuntimeError, match="active sound strip"):
        bpy.ops.voice2face.export_live_link(filepath=str(tmp_path / "x.csv"), frames="STRIP")
    assert not (tmp_path / "x.csv").exists()
