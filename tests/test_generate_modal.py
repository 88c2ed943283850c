"""Generate Lip Sync's UI path (modal: worker thread, timer, progress, Esc) and Generate All."""
from pathlib import Path
from types import SimpleNamespace
from unittest import mock

import numpy as np
import pytest
from blender_helpers import FakeWindowManager, add_head

bpy = pytest.importorskip("bpy")

from voice2face.core.head import channels  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"  # 3.7 s: above MODAL_MIN_SECONDS


pytestmark = pytest.mark.usefixtures("addon")


def add_strip(scene, name, start, channel=1, path=SAMPLE):
    se = scene.sequence_editor_create()
    strip = se.strips.new_sound(name, str(path), channel, start)
    se.active_strip = strip
    return strip


def ctx(obj):
    return bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj])


def state():
    """What a cancelled or refused run must leave as it was."""
    def action_of(idb):
        ad = getattr(idb, "animation_data", None)
        return (ad.action.name if ad and ad.action else None, len(ad.nla_tracks) if ad else 0)
    return (sorted(a.name for a in bpy.data.actions),
            {o.name: action_of(o) for o in bpy.data.objects},
            {k.name: ([b.value for b in k.key_blocks], action_of(k)) for k in bpy.data.shape_keys})


def played(head, rig, frames):
    """Face rig values Blender plays at `frames` (frame_set: NLA and active Actions), jaw as a value."""
    scene = bpy.context.scene
    keys = head.data.shape_keys.key_blocks
    out = []
    for f in frames:
        scene.frame_set(int(f))
        row = [rig.pose.bones[channels.JAW_BONE].rotation_euler[0] / channels.JAW_MAX_ANGLE
               if c == channels.JAW_CHANNEL else keys[c].value for c in channels.FACE_CHANNELS]
        out.append(row)
    return np.array(out)


def drive(op_cls, head, props, events, wait_for_worker=False):
    """Run an operator's UI path as Blender's event loop would: invoke with `bpy.app.background` seen as
    False, then modal() per event (a TIMER waits for the worker when `wait_for_worker`)."""
    wm, status = FakeWindowManager(), []

    class Context:
        window, window_manager, screen = object(), wm, SimpleNamespace(areas=[])
        workspace = SimpleNamespace(status_text_set=status.append)

        def __getattr__(self, name):
            return getattr(bpy.context, name)

    names = [n for n in ("invoke", "modal", "execute", "_run_sync", "_report", "_show", "_end_modal", "_start", "_next",
                          "_gather")
             if hasattr(op_cls, n)]
    Driver = type("Driver", (), {n: getattr(op_cls, n) for n in names})
    op = Driver()
    op._timer = op._worker = op._run = None
    op.reports = []
    op.report = lambda kind, msg: op.reports.append((kind, msg))
    for k, v in props.items():
        setattr(op, k, v)
    results, c = [], Context()
    with ctx(head):
        with mock.patch.object(bpy, "app", SimpleNamespace(background=False)):
            results.append(op.invoke(c, SimpleNamespace(type="LEFTMOUSE")))
        for kind in events:
            if kind == "TIMER" and wait_for_worker and op._worker is not None:
                op._worker.thread.join(timeout=120)
            results.append(op.modal(c, SimpleNamespace(type=kind)))
            if results[-1] not in ({"RUNNING_MODAL"}, {"PASS_THROUGH"}):
                break
    return results, wm.calls, status, op


# ------------------------------------------------------------------------------------ Generate Lip Sync
def long_line(folder: Path, seconds: float) -> Path:
    """The sample line repeated to `seconds`: a line the speech encoder hears in several windows."""
    import soundfile as sf
    x, sr = sf.read(SAMPLE, dtype="float32")
    path = folder / f"long_{seconds:g}.wav"
    sf.write(path, np.tile(x, int(np.ceil(seconds * sr / len(x))))[:int(seconds * sr)], sr)
    return path


def test_modal_generate_shows_progress_and_esc_leaves_the_scene_untouched(scene, tmp_path):
    from voice2face.operators.generate import LineCancelled
    from voice2face.operators.generate import VOICE2FACE_OT_generate_lipsync as Op
    head = add_head()
    add_strip(scene, "line", 1, path=long_line(tmp_path, 40.0))
    before = state()
    results, calls, status, op = drive(Op, head, {"strip": ""}, ["TIMER", "MOUSEMOVE", "ESC"])
    assert results == [{"RUNNING_MODAL"}, {"RUNNING_MODAL"}, {"PASS_THROUGH"}, {"CANCELLED"}]
    assert any("Esc to cancel" in (t or "") for t in status) and status[-1] is None
    assert calls[:3] == ["timer_add", "modal_handler_add", ("progress_begin", 100)]
    assert calls[-2:] == ["timer_remove", "progress_end"]
    assert scene.voice2face.generation.progress == -1.0
    assert op.reports[-1][0] == {"WARNING"} and "nothing was keyed" in op.reports[-1][1]
    op._worker.thread.join(timeout=120)  # the worker stops at its next encoder window, before the end
    assert isinstance(op._worker.error, LineCancelled) and op._worker.curves is None
    assert op._worker.clock.updates < op._worker.clock.expected and state() == before


def test_modal_generate_keys_what_the_synchronous_path_keys(scene):
    from voice2face.operators.generate import VOICE2FACE_OT_generate_lipsync as Op
    head = add_head()
    add_strip(scene, "line", 5)
    with ctx(head):
        assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
    rig = scene.voice2face.rig
    frames = np.arange(5, 5 + 80)
    want = played(head, rig, frames)
    bpy.data.actions.remove(bpy.data.actions["V2F_line"])
    results, calls, status, op = drive(Op, head, {"strip": "line"}, ["TIMER"] * 3, wait_for_worker=True)
    assert results[0] == {"RUNNING_MODAL"} and results[-1] == {"FINISHED"}
    assert "Keyed" in op.reports[-1][1] and status[-1] is None
    assert np.abs(played(head, rig, frames) - want).max() < 1e-6


def test_modal_generate_refuses_bad_input_before_starting(scene):
    from voice2face.operators.generate import VOICE2FACE_OT_generate_lipsync as Op
    head = add_head()
    before = state()
    results, calls, _, op = drive(Op, head, {"strip": "nope"}, [])
    assert results == [{"CANCELLED"}] and "No strip named 'nope'" in op.reports[-1][1]
    assert calls == [] and state() == before


def test_headless_invoke_runs_synchronously_and_prints_progress(scene, capfd):
    head = add_head()
    add_strip(scene, "line", 1)
    with ctx(head):
        assert bpy.ops.voice2face.generate_lipsync("INVOKE_DEFAULT") == {"FINISHED"}
    out = capfd.readouterr().out
    for words in ("3.7 s of audio read", "features done", "network done", "CPU s per stage"):
        assert words in out, out


def test_headless_long_line_prints_how_far_the_encoder_is(scene, capfd, tmp_path):
    head = add_head()
    add_strip(scene, "long", 1, path=long_line(tmp_path, 20.0))
    with ctx(head):
        assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
    out = capfd.readouterr().out
    import re
    assert re.search(r"hearing: window (\d+) of \1\b", out) and "window 1 of 1" not in out, out


# ------------------------------------------------------------------------------------------ Generate All
def dialogue(scene):
    """Two lines of Anna on channel 2, one of Bob on channel 3 (overlapping Anna's first)."""
    add_strip(scene, "anna_01", 1, 2)
    add_strip(scene, "anna_02", 150, 2)
    add_strip(scene, "bob_01", 40, 3)


@pytest.mark.parametrize("how", ["channels", "pattern"])
def test_generate_all_places_one_action_per_strip_as_nla_at_the_strip_frames(scene, how):
    head = add_head()
    dialogue(scene)
    gen = scene.voice2face.generation
    if how == "channels":
        gen.channels = "2"
    else:
        gen.name_pattern = "anna_*"
    with ctx(head):
        assert bpy.ops.voice2face.generate_all() == {"FINISHED"}
    assert {"V2F_anna_01", "V2F_anna_02"} <= {a.name for a in bpy.data.actions}
    assert "V2F_bob_01" not in bpy.data.actions
    key_ad, rig = head.data.shape_keys.animation_data, scene.voice2face.rig
    assert key_ad.action is None and rig.animation_data.action is None  # the NLA plays
    placed = sorted((s.name, s.frame_start) for t in key_ad.nla_tracks for s in t.strips)
    assert placed == [("anna_01", 1.0), ("anna_02", 150.0)]
    got = played(head, rig, np.r_[1:80, 150:230])
    # each line as a single Generate keys it
    for line in ("anna_01", "anna_02"):
        bpy.data.actions.remove(bpy.data.actions[f"V2F_{line}"])
    for t in list(key_ad.nla_tracks):
        key_ad.nla_tracks.remove(t)
    for t in list(rig.animation_data.nla_tracks):
        rig.animation_data.nla_tracks.remove(t)
    want = []
    for line, frames in (("anna_01", np.r_[1:80]), ("anna_02", np.r_[150:230])):
        with ctx(head):
            bpy.ops.voice2face.generate_lipsync(strip=line)
        want.append(played(head, rig, frames))
    assert np.abs(got - np.concatenate(want)).max() < 1e-6


def test_generate_all_merged_is_one_action_with_rest_between_lines(scene):
    head = add_head()
    dialogue(scene)
    gen = scene.voice2face.generation
    gen.channels, gen.placement = "2", "MERGED"
    with ctx(head):
        assert bpy.ops.voice2face.generate_all() == {"FINISHED"}
    act = head.data.shape_keys.animation_data.action
    assert act.name == "V2F_V2F_Head all" and scene.voice2face.rig.animation_data.action == act
    first_end = int(bpy.context.scene.sequence_editor.strips_all["anna_01"].frame_final_end)
    gap = played(head, scene.voice2face.rig, [first_end + 5, 140])
    assert np.abs(gap).max() < 1e-6  # rest between the lines
    assert np.abs(played(head, scene.voice2face.rig, [30])).max() > 0.01


def test_generate_all_skips_done_lines_and_redoes_changed_ones(scene, capfd):
    head = add_head()
    dialogue(scene)
    scene.voice2face.generation.channels = "2"
    with ctx(head):
        bpy.ops.voice2face.generate_all()
    capfd.readouterr()
    scene.sequence_editor.strips_all["anna_02"].voice2face_transcript = "a changed line"  # its input changed
    with ctx(head):
        assert bpy.ops.voice2face.generate_all() == {"FINISHED"}
    out = capfd.readouterr().out
    assert "1 line(s) to generate, 1 kept" in out
    strips = [s.name for t in head.data.shape_keys.animation_data.nla_tracks for s in t.strips]
    assert sorted(strips) == ["anna_01", "anna_02"]  # replaced, not doubled


def test_generate_all_stopped_with_esc_keeps_finished_lines_and_resumes(scene):
    from voice2face.operators.generate_all import VOICE2FACE_OT_generate_all as Op
    head = add_head()
    dialogue(scene)
    scene.voice2face.generation.channels = "2-3"
    results, calls, status, op = drive(Op, head, {}, ["TIMER", "ESC"], wait_for_worker=True)
    assert results[-1] == {"FINISHED"} and "stopped after 1 of 3" in op.reports[-1][1]
    assert "Esc to stop" in status[-2] and status[-1] is None
    op._worker.thread.join(timeout=120)
    assert "V2F_anna_01" in bpy.data.actions and "V2F_bob_01" not in bpy.data.actions
    results, _, _, op = drive(Op, head, {}, ["TIMER"] * 4, wait_for_worker=True)
    assert results[-1] == {"FINISHED"} and "kept 1 already generated" in op.reports[-1][1]
    assert {"V2F_anna_01", "V2F_anna_02", "V2F_bob_01"} <= {a.name for a in bpy.data.actions}


@pytest.mark.parametrize("case", ["no_match", "bad_channels", "one_bad_audio"])
def test_generate_all_refuses_bad_input_naming_it_and_changes_nothing(scene, tmp_path, case):
    head = add_head()
    dialogue(scene)
    gen = scene.voice2face.generation
    gen.channels = {"no_match": "7", "bad_channels": "2, x", "one_bad_audio": "2-4"}[case]
    if case == "one_bad_audio":
        bad = tmp_path / "broken.wav"
        bad.write_bytes(b"not audio at all" * 100)
        add_strip(scene, "broken", 300, 4, bad)
    before = state()
    with pytest.raises(RuntimeError) as err:
        with ctx(head):
            bpy.ops.voice2face.generate_all()
    words = {"no_match": "No sound strip on channel(s) 7", "bad_channels": "'x' is not a channel",
             "one_bad_audio": "Strip 'broken'"}[case]
    assert words in str(err.value)
    assert state() == before
