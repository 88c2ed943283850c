"""The bad-input matrix (issue 26): every way a user's audio, scene, model, preset, manifest or
transcript can be wrong, through the real Generate / Import Style Preset operators and the real
batch CLI. Each case asserts that the message names the problem and that the scene and files are
unchanged, or that the result is correct.

Speed: one tiny model bundle for the module; the batch cases share a few CLI runs (one run over a
manifest holding every audio, row and transcript case; a damaged-output resume; a killed run).
Two heads and linked or overridden heads are tested with operators/targets.py, not here.
"""
from __future__ import annotations

import csv
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from blender_helpers import add_head, add_strip

bpy = pytest.importorskip("bpy")

from conftest import make_tiny_model  # noqa: E402
from voice2face.core.head import channels  # noqa: E402
from voice2face.core.runtime import audio as audio_mod  # noqa: E402
from voice2face.core.runtime import batch  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"
SAMPLE_TEXT = json.loads(SAMPLE.with_suffix(".json").read_text())["text"]  # "Bob brought a map of Peru, ..."
SR = 16000


# ---------------------------------------------------------------------------------------------
# Shared material: a tiny bundle, speech, the audio cases

pytestmark = pytest.mark.usefixtures("addon")


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("bad_inputs")


@pytest.fixture(scope="module")
def model():
    return make_tiny_model()


@pytest.fixture(scope="module")
def bundle(work, model):
    from voice2face.weights_io.bundle import save_bundle
    return save_bundle(model, work / "bundle")


@pytest.fixture(scope="module")
def speech():
    return audio_mod.load_audio(SAMPLE)


def _tone_speech(speech, seconds, rate=SR):
    """`seconds` of the sample line's speech at `rate` (resampled with numpy: no test depends on quality)."""
    x = speech[: int(seconds * SR)]
    if rate != SR:
        x = np.interp(np.arange(int(len(x) * rate / SR)) * SR / rate, np.arange(len(x)), x).astype(np.float32)
    return x


def _wav(path, x, rate=SR, subtype=None, fmt=None):
    sf.write(path, x, rate, subtype=subtype, format=fmt)
    return path


def _truncated(path, speech):
    _wav(path, speech[:SR], SR)
    data = path.read_bytes()
    path.write_bytes(data[: 44 + SR])  # header says 1 s, 0.5 s of samples follow
    return path


def _nan(path, speech):
    x = speech[:SR].copy()
    x[100:200] = np.nan
    return _wav(path, x, subtype="FLOAT")


def _inf(path, speech):
    x = speech[:SR].copy()
    x[5] = np.inf
    return _wav(path, x, subtype="FLOAT")


def _too_long(path, speech, minutes=31.0):
    """A file whose header says `minutes`: refused before it is decoded (silence inside, 8 kHz u8: 15 MB)."""
    with sf.SoundFile(path, "w", 8000, 1, subtype="PCM_U8") as f:
        block = np.zeros(8000 * 60, np.float32)
        for _ in range(int(np.ceil(minutes))):
            f.write(block)
    return path


# name -> (make(path, speech) -> path to give, file name, expected: seconds of audio, or words of the refusal)
AUDIO_CASES = {
    "missing": (lambda p, s: p, "missing.wav", "does not exist"),
    "empty": (lambda p, s: (p.write_bytes(b""), p)[1], "empty.wav", "empty (0 bytes)"),
    "not_audio": (lambda p, s: (p.write_text("this is a text file, not sound\n" * 20), p)[1], "text.wav", "corrupt"),
    "garbage_riff": (lambda p, s: (p.write_bytes(b"RIFF\x10\x00\x00\x00WAVEfmt " + bytes(range(256)) * 4), p)[1],
                     "garbage.wav", "corrupt"),
    "header_only": (lambda p, s: (_wav(p, s[:SR]), p.write_bytes(p.read_bytes()[:44]), p)[2], "header.wav",
                    "no audio samples"),
    "truncated": (_truncated, "truncated.wav", 0.5),
    "folder": (lambda p, s: (p.mkdir(), p)[1], "folder.wav", "is a folder"),
    "nan": (_nan, "nan.wav", "NaN"),
    "inf": (_inf, "inf.wav", "NaN or infinite"),
    "float_huge_values": (lambda p, s: _wav(p, np.where(np.arange(SR) % 400 == 0, 3.2e38, s[:SR]).astype(np.float32),
                                            subtype="FLOAT"), "huge.wav", "holds samples of magnitude 3.2e+38"),
    "silence": (lambda p, s: _wav(p, np.zeros(SR, np.float32)), "silence.wav", "only silence"),
    "near_silence": (lambda p, s: _wav(p, s[:SR] * 1e-4, subtype="FLOAT"), "quiet.wav", "only silence"),
    "clipping": (lambda p, s: _wav(p, np.clip(s[:SR] * 40, -4, 4), subtype="FLOAT"), "clipped.wav", 1.0),
    "0.05s": (lambda p, s: _wav(p, s[8000:8800]), "short.wav", "0.05 s long"),
    "0.19s": (lambda p, s: _wav(p, s[8000:8000 + 3040]), "short19.wav", "0.19 s long"),
    "0.25s": (lambda p, s: _wav(p, s[8000:12000]), "q.wav", 0.25),
    "0.5s": (lambda p, s: _wav(p, s[8000:16000]), "half.wav", 0.5),
    "8kHz": (lambda p, s: _wav(p, _tone_speech(s, 1.0, 8000), 8000), "r8k.wav", 1.0),
    "11025Hz": (lambda p, s: _wav(p, _tone_speech(s, 1.0, 11025), 11025), "r11k.wav", 1.0),
    "44.1kHz": (lambda p, s: _wav(p, _tone_speech(s, 1.0, 44100), 44100), "r44k.wav", 1.0),
    "96kHz": (lambda p, s: _wav(p, _tone_speech(s, 1.0, 96000), 96000), "r96k.wav", 1.0),
    "stereo": (lambda p, s: _wav(p, np.stack([s[:SR], s[:SR] * 0.5], 1)), "stereo.wav", 1.0),
    "6_channels": (lambda p, s: _wav(p, np.stack([s[:SR] * (k + 1) / 6 for k in range(6)], 1)), "six.wav", 1.0),
    "one_silent_channel": (lambda p, s: _wav(p, np.stack([s[:SR], np.zeros(SR, np.float32)], 1)), "half_st.wav",
                           1.0),
    "pcm24": (lambda p, s: _wav(p, s[:SR], subtype="PCM_24"), "p24.wav", 1.0),
    "pcm_u8": (lambda p, s: _wav(p, s[:SR], subtype="PCM_U8"), "pu8.wav", 1.0),
    "float64": (lambda p, s: _wav(p, s[:SR].astype(np.float64), subtype="DOUBLE"), "f64.wav", 1.0),
    "flac": (lambda p, s: _wav(p, s[:SR], fmt="FLAC"), "line.flac", 1.0),
    "ogg": (lambda p, s: _wav(p, s[:SR], fmt="OGG", subtype="VORBIS"), "line.ogg", 1.0),
    "mp3": (lambda p, s: _wav(p, s[:SR], fmt="MP3", subtype="MPEG_LAYER_III"), "line.mp3", 1.0),
    "mp3_named_wav": (lambda p, s: _wav(p, s[:SR], fmt="MP3", subtype="MPEG_LAYER_III"), "really_mp3.wav", 1.0),
    "non_ascii_path": (lambda p, s: _wav(p, s[:SR]), "Ünïcødé 台词 line.wav", 1.0),
    "space_and_comma": (lambda p, s: _wav(p, s[:SR]), "a line, with comma.wav", 1.0),
}
BATCH_TOO_LONG_S = 40.0  # the batch matrix runs with --max-minutes 0.5


@pytest.fixture(scope="module")
def audio_files(work, speech):
    folder = work / "audio"
    folder.mkdir()
    out = {name: make(folder / fname, speech) for name, (make, fname, _) in AUDIO_CASES.items()}
    out["too_long"] = _wav(folder / "long.wav", np.tile(speech, 11)[: int(BATCH_TOO_LONG_S * SR)])
    return out


LOSSY = ("mp3", "mp3_named_wav", "ogg")  # their decoders add or drop a few ms of padding


def _seconds_ok(expected, got, case):
    assert abs(got - expected) < (0.1 if case in LOSSY else 0.02), f"{got} s of audio, expected {expected}"


# ---------------------------------------------------------------------------------------------
# Blender helpers

@pytest.fixture
def scene(bundle):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = 24, 1.0
    sc.voice2face.bundle_dir = str(bundle)
    return sc


def generate(obj, **kw):
    with bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj] if obj else []):
        return bpy.ops.voice2face.generate_lipsync(**kw)


def snapshot():
    """Everything a refused operation must leave as it was."""
    def action_of(idb):
        ad = getattr(idb, "animation_data", None)
        return (ad.action.name, ad.action_slot.identifier if ad.action_slot else None) if ad and ad.action else None

    def keys(a):
        from bpy_extras import anim_utils
        return sorted((fc.data_path, fc.array_index, len(fc.keyframe_points)) for s in a.slots
                      for fc in anim_utils.action_get_channelbag_for_slot(a, s).fcurves)
    s = bpy.context.scene.voice2face
    return (
        sorted(o.name for o in bpy.data.objects),
        sorted((a.name, a.use_fake_user, tuple(keys(a))) for a in bpy.data.actions),
        {o.name: action_of(o) for o in bpy.data.objects},
        {k.name: ([round(b.value, 6) for b in k.key_blocks], action_of(k)) for k in bpy.data.shape_keys},
        {o.name: [(tuple(b.rotation_euler), b.rotation_mode) for b in o.pose.bones]
         for o in bpy.data.objects if o.type == "ARMATURE"},
        sorted(p.name for p in s.scene_presets), s.style_name,
        sorted(st.name for st in bpy.context.scene.sequence_editor.strips_all)
        if bpy.context.scene.sequence_editor else None,
    )


def refused(target, words, **kw):
    """Run Generate on `target`; it must fail with a message holding every one of `words` and change nothing."""
    before = snapshot()
    with pytest.raises(RuntimeError) as err:
        generate(target, **kw)
    # Blender crashes on Python threads that outlive the operator that started them
    assert not [t for t in threading.enumerate() if t.name == "voice2face-warm-up" and t.is_alive()]
    msg = str(err.value)
    assert "Traceback" not in msg
    for w in words:
        assert w in msg, msg
    assert snapshot() == before
    return msg


def keyed(idb):
    """{data_path: (frames, values)} of the datablock's assigned slot."""
    from bpy_extras import anim_utils
    ad = idb.animation_data
    cb = anim_utils.action_get_channelbag_for_slot(ad.action, ad.action_slot)
    out = {}
    for fc in cb.fcurves:
        co = np.empty(2 * len(fc.keyframe_points), np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[fc.data_path] = (co[0::2], co[1::2])
    return out


def check_keys(head, strip, n_shape_keys=None):
    """The head's keys cover the strip's frames one by one, with rig values in [0, 1]."""
    curves = keyed(head.data.shape_keys)
    assert curves and (n_shape_keys is None or len(curves) == n_shape_keys)
    for frames, values in curves.values():
        assert frames[0] == strip.frame_final_start and frames[-1] == strip.frame_final_end - 1
        assert np.all(np.diff(frames) == 1) and np.all(np.isfinite(values))
        assert values.min() >= -1e-6 and values.max() <= 1 + 1e-6
    return curves


# ---------------------------------------------------------------------------------------------
# 1. Audio through Generate Lip Sync

@pytest.mark.parametrize("case", list(AUDIO_CASES) + ["too_long", "packed", "packed_garbage"])
def test_generate_with_bad_or_unusual_audio(scene, work, audio_files, speech, case):
    head = add_head()
    if case == "too_long":
        path, expected = _too_long(work / "op_long.wav", speech), "the limit is 30 minutes"
    elif case.startswith("packed"):
        path = _wav(work / f"{case}.wav", speech[:SR])
        expected = 1.0
    else:
        _, _, expected = AUDIO_CASES[case]
        path = audio_files[case]
    strip = add_strip(scene, path)
    if case.startswith("packed"):
        strip.sound.pack()
        if case == "packed_garbage":
            # a packed file that is not audio: what a damaged .blend or a wrong pack holds
            strip.sound.unpack(method="REMOVE")
            garbage = work / "packed_garbage.bin"
            garbage.write_bytes(b"\x00\x01garbage" * 100)
            strip.sound.filepath = str(garbage)
            strip.sound.pack()
            expected = "corrupt"
        path.unlink()  # the strip must not need the file any more
    if isinstance(expected, str):
        refused(head, [expected] + ([] if case.startswith("packed") else [Path(path).name]))
        return
    assert generate(head) == {"FINISHED"}
    check_keys(head, strip)
    n = strip.frame_final_duration
    assert abs(n - expected * 24) <= (3 if case in LOSSY else 1.5), (n, expected)


# ---------------------------------------------------------------------------------------------
# 2. Scenes: strips, objects, frame rates, partial heads, re-runs, undo

@pytest.mark.parametrize("case, words", [
    ("no_sequence_editor", ["No sound strip", "Video Sequencer"]),
    ("editor_without_strips", ["No sound strip"]),
    ("color_strip", ["is a color strip, not a sound strip"]),
    ("text_strip", ["is a text strip"]),
    ("adjustment_strip", ["is an adjustment strip"]),
    ("named_strip_missing", ["No strip named 'nope'"]),
    ("active_camera", ["'Camera' is a camera", "head mesh"]),
    ("active_light", ["is a light"]),
    ("active_empty", ["'Empty' is an empty"]),
    ("nothing_active", ["nothing is selected"]),
    ("cube_without_channels", ["none of the model's channels"]),
    ("strip_sound_removed", ["does not exist"]),
])
def test_generate_refuses_a_scene_it_cannot_animate(scene, work, speech, case, words):
    head = add_head()
    wav = _wav(work / "scene_line.wav", speech[:SR])
    se = scene.sequence_editor_create() if case != "no_sequence_editor" else None
    target, kw = head, {}
    if case in ("color_strip", "text_strip", "adjustment_strip"):
        kind = {"color_strip": "COLOR", "text_strip": "TEXT", "adjustment_strip": "ADJUSTMENT"}[case]
        se.active_strip = se.strips.new_effect(kind.lower(), kind, 1, 1, length=20)
    elif case == "named_strip_missing":
        add_strip(scene, wav)
        kw = {"strip": "nope"}
    elif case not in ("no_sequence_editor", "editor_without_strips"):
        add_strip(scene, wav)
    if case.startswith("active_") or case in ("nothing_active", "cube_without_channels"):
        scene.voice2face.head = scene.voice2face.tongue = scene.voice2face.rig = None
        kind = {"active_camera": "camera", "active_light": "light", "active_empty": "empty"}.get(case)
        target = None
        if kind == "camera":
            bpy.ops.object.camera_add()
        elif kind == "light":
            bpy.ops.object.light_add(type="POINT")
        elif kind == "empty":
            bpy.ops.object.empty_add()
        elif case == "cube_without_channels":
            bpy.ops.mesh.primitive_cube_add()
        if case != "nothing_active":
            target = bpy.context.active_object
            target.name = {"camera": "Camera", "light": "Light", "empty": "Empty"}.get(kind, target.name)
        else:
            bpy.context.view_layer.objects.active = None
    if case == "strip_sound_removed":
        wav.unlink()
    refused(target, words, **kw)


@pytest.mark.parametrize("fps, fps_base", [(24000, 1001.0), (25, 1.0), (30000, 1001.0), (50, 1.0), (60, 1.0),
                                           (120, 1.0)])
def test_generate_at_any_frame_rate_keys_every_frame_of_the_strip(scene, work, speech, fps, fps_base):
    scene.render.fps, scene.render.fps_base = fps, fps_base
    head = add_head()
    strip = add_strip(scene, _wav(work / "fps_line.wav", speech[: int(1.5 * SR)]), start=7)
    assert generate(head) == {"FINISHED"}
    check_keys(head, strip)
    assert abs(strip.frame_final_duration - 1.5 * fps / fps_base) <= 1


def test_trimmed_and_offset_strip_keys_only_its_visible_part(scene, work, speech):
    head = add_head()
    strip = add_strip(scene, _wav(work / "trim_line.wav", speech[: 3 * SR]), start=101)
    strip.frame_final_start, strip.frame_final_end = 113, 150
    assert generate(head) == {"FINISHED"}
    curves = check_keys(head, strip)
    frames = next(iter(curves.values()))[0]
    assert (frames[0], frames[-1], len(frames)) == (113, 149, 37)


def test_a_partial_head_gets_what_it_has_and_is_told_what_it_lacks(scene, work, speech):
    bpy.ops.mesh.primitive_monkey_add()
    head = bpy.context.active_object
    head.shape_key_add(name="Basis")
    for name in ("jawOpen", "mouthClose", "mouthFunnel"):
        head.shape_key_add(name=name)
    strip = add_strip(scene, _wav(work / "partial.wav", speech[:SR]))
    with bpy.context.temp_override(object=head, active_object=head, selected_objects=[head]):
        assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
    check_keys(head, strip, n_shape_keys=3)


def test_a_head_without_tongue_or_rig_keys_its_face_only(scene, work, speech):
    head = add_head()
    for name in ("V2F_Tongue",):
        bpy.data.objects.remove(bpy.data.objects[name])
    scene.voice2face.tongue = None
    strip = add_strip(scene, _wav(work / "notongue.wav", speech[:SR]))
    assert generate(head) == {"FINISHED"}
    check_keys(head, strip)
    assert "V2F_Tongue" not in bpy.data.objects


def test_a_rerun_replaces_only_its_own_action_with_the_same_keys(scene, work, speech):
    head = add_head()
    mine = bpy.data.actions.new("MyTake")
    mine.use_fake_user = True
    strip = add_strip(scene, _wav(work / "rerun.wav", speech[:SR]))
    assert generate(head) == {"FINISHED"}
    first = {k: v[1].copy() for k, v in keyed(head.data.shape_keys).items()}
    names = sorted(a.name for a in bpy.data.actions)
    assert generate(head) == {"FINISHED"}
    again = keyed(head.data.shape_keys)
    assert sorted(a.name for a in bpy.data.actions) == names and "MyTake" in names
    assert all(np.array_equal(first[k], again[k][1]) for k in first)
    check_keys(head, strip)


def test_undo_after_generate_restores_the_scene(scene, work, speech):
    head = add_head()
    add_strip(scene, _wav(work / "undo.wav", speech[:SR]))
    bpy.ops.ed.undo_push(message="before generate")
    before = snapshot()
    assert generate(head) == {"FINISHED"}
    assert snapshot() != before
    bpy.ops.ed.undo_push(message="Generate Lip Sync")  # what the UI pushes after an UNDO operator
    bpy.ops.ed.undo()
    assert snapshot() == before


# ---------------------------------------------------------------------------------------------
# 3. Model bundles and style presets

def _edit_manifest(folder, edit):
    path = folder / "manifest.json"
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


BUNDLE_CASES = {
    # name: (damage(folder), words the message must hold)
    "folder_missing": (lambda f: shutil.rmtree(f), ["does not exist"]),
    "manifest_missing": (lambda f: (f / "manifest.json").unlink(), ["manifest.json", "does not exist"]),
    "manifest_truncated": (lambda f: (f / "manifest.json").write_text((f / "manifest.json").read_text()[:300]),
                           ["manifest.json", "not valid JSON"]),
    "manifest_binary": (lambda f: (f / "manifest.json").write_bytes(b"\x80\x04\x95garbage\xff"),
                        ["manifest.json", "not text"]),
    "manifest_a_list": (lambda f: (f / "manifest.json").write_text("[1, 2]"), ["manifest.json", "a list"]),
    "wrong_format": (lambda f: _edit_manifest(f, lambda d: d.update(format="something-else")),
                     ["not a Voice2Face bundle manifest"]),
    "wrong_version": (lambda f: _edit_manifest(f, lambda d: d.update(version=99)), ["'version'", "99", "update"]),
    "missing_offset_scale": (lambda f: _edit_manifest(f, lambda d: d.pop("face_offset_scale")),
                             ["manifest.json", "'face_offset_scale' is missing"]),
    "offset_scale_a_string": (lambda f: _edit_manifest(f, lambda d: d.update(face_offset_scale="0.01")),
                              ["'face_offset_scale' should be a number, not a string"]),
    "offset_scale_negative": (lambda f: _edit_manifest(f, lambda d: d.update(tongue_offset_scale=-1)),
                              ["'tongue_offset_scale'"]),
    "z_dim_a_string": (lambda f: _edit_manifest(f, lambda d: d["face_cvae"].update(z_dim="4")),
                       ["'face_cvae.z_dim' should be a whole number"]),
    "width_absurd": (lambda f: _edit_manifest(f, lambda d: d["face_cvae"].update(lstm_hidden=10 ** 9)),
                     ["'face_cvae.lstm_hidden'"]),
    "unknown_setting": (lambda f: _edit_manifest(f, lambda d: d["face_cvae"].update(dropout=0.1)),
                        ["'face_cvae.dropout' is not a face_cvae setting"]),
    "preset_not_numbers": (lambda f: _edit_manifest(f, lambda d: d["presets"].update(neutral=["a", "b", "c", "d"])),
                           ["'presets.neutral'", "item 0 is a string"]),
    "preset_wrong_length": (lambda f: _edit_manifest(f, lambda d: d["presets"].update(neutral=[0.1, 0.2])),
                            ["'presets.neutral' has 2 values, expected 4"]),
    "presets_a_list": (lambda f: _edit_manifest(f, lambda d: d.update(presets=[1, 2])),
                       ["'presets' should be an object, not a list"]),
    "correction_for_no_preset": (lambda f: _edit_manifest(f, lambda d: d.update(
        preset_corrections={"ghost": {"gain": [1.0] * 23, "bias": [0.0] * 23}})), ["'preset_corrections.ghost'"]),
    "stats_wrong_length": (lambda f: _edit_manifest(f, lambda d: d["feature_stats"].update(mean=[0.0] * 3)),
                           ["'feature_stats.mean' has 3 values, expected 39"]),
    "other_encoder": (lambda f: _edit_manifest(f, lambda d: d["face_cvae"].update(front_end="whisper-large")),
                      ["'face_cvae.front_end' is 'whisper-large', a speech encoder this add-on does not carry"]),
    "encoders_differ": (lambda f: _edit_manifest(f, lambda d: d["tongue_cvae"].update(front_end="whisper-tiny.en",
                                                                                   n_features=384)),
                        ["'tongue_cvae'", "both must hear the same speech features"]),
    "channels_differ": (lambda f: _edit_manifest(f, lambda d: d["face_channels"].reverse()),
                        ["'face_channels' differs"]),
    "other_template": (lambda f: _edit_manifest(f, lambda d: d.update(template_fingerprint="feedface")),
                       ["'template_fingerprint'", "another template head"]),
    "tensors_truncated": (lambda f: (f / "model.safetensors").write_bytes((f / "model.safetensors").read_bytes()[:5000]),
                          ["model.safetensors", "damaged"]),
    "tensors_pickle": (lambda f: __import__("torch").save({"x": __import__("torch").zeros(1)}, f / "model.safetensors"),
                       ["pickle", "safetensors"]),
    "tensors_missing": (lambda f: (f / "model.safetensors").unlink(), ["model.safetensors", "missing"]),
    "tensor_shape": (lambda f: _edit_manifest(f, lambda d: d["face_cvae"].update(fc_hidden=33)),
                     ["has shape", "face."]),
}


def _damaged_bundle(work, bundle, case):
    folder = work / f"bundle_{case}"
    if folder.exists():
        shutil.rmtree(folder)
    shutil.copytree(bundle, folder)
    BUNDLE_CASES[case][0](folder)
    return folder


@pytest.mark.parametrize("case", list(BUNDLE_CASES))
def test_generate_with_a_damaged_model_bundle_names_the_file_and_field(scene, work, bundle, speech, case):
    folder = _damaged_bundle(work, bundle, case)
    head = add_head()
    add_strip(scene, _wav(work / "bundle_line.wav", speech[:SR]))
    scene.voice2face.bundle_dir = str(folder)
    refused(head, BUNDLE_CASES[case][1] + [str(folder)])


def test_a_bundle_written_with_the_old_version_key_still_loads(scene, work, bundle, speech):
    """Bundles written before the formats agreed on "version" say "format_version"."""
    folder = _damaged_bundle(work, bundle, "manifest_missing")
    shutil.copy(bundle / "manifest.json", folder / "manifest.json")
    _edit_manifest(folder, lambda d: d.update(format_version=d.pop("version")))
    head = add_head()
    strip = add_strip(scene, _wav(work / "old_key.wav", speech[:SR]))
    scene.voice2face.bundle_dir = str(folder)
    assert generate(head) == {"FINISHED"}
    check_keys(head, strip)


def _preset_doc(model):
    from voice2face.weights_io.bundle import model_fingerprint
    return {"format": "voice2face-preset", "version": 1, "name": "calm", "z": [0.1, 0.2, 0.3, 0.4],
            "model": model_fingerprint(model)}


PRESET_CASES = {
    "truncated": (lambda d: json.dumps(d)[:40], ["not valid JSON"]),
    "binary": (lambda d: b"\x80\x04\x95\x00garbage", ["not text"]),
    "wrong_format": (lambda d: json.dumps({**d, "format": "voice2face-curves"}), ["not a Voice2Face style preset"]),
    "wrong_version": (lambda d: json.dumps({**d, "version": 7}), ["'version' is 7", "update the add-on"]),
    "version_a_string": (lambda d: json.dumps({**d, "version": "1"}), ["'version'"]),
    "foreign_model": (lambda d: json.dumps({**d, "model": "0123456789abcdef"}), ["another model", "0123456789abcdef"]),
    "missing_z": (lambda d: json.dumps({k: v for k, v in d.items() if k != "z"}), ["'z' is missing"]),
    "z_a_string": (lambda d: json.dumps({**d, "z": "0.1 0.2"}), ["'z' should be a list of numbers, not a string"]),
    "z_non_numeric": (lambda d: json.dumps({**d, "z": [0.1, "x", 0.3, 0.4]}), ["'z'", "item 1 is a string"]),
    "z_nan": (lambda d: json.dumps({**d, "z": [0.1, float("nan"), 0.3, 0.4]}), ["'z' holds non-finite"]),
    "z_wrong_length": (lambda d: json.dumps({**d, "z": [0.1, 0.2]}), ["2 latent values", "needs 4"]),
    "missing_name": (lambda d: json.dumps({k: v for k, v in d.items() if k != "name"}), ["'name' is missing"]),
    "name_a_number": (lambda d: json.dumps({**d, "name": 5}), ["'name' should be a string"]),
    "gain_short": (lambda d: json.dumps({**d, "face_channels": list(channels.FACE_CHANNELS), "rig_gain": [1.0],
                                         "rig_bias": [0.0] * 23}), ["'rig_gain' has 1 values, expected 23"]),
    "gain_without_channels": (lambda d: json.dumps({**d, "rig_gain": [1.0] * 23, "rig_bias": [0.0] * 23}),
                              ["'face_channels' is missing"]),
    "a_bundle_manifest": (lambda d: json.dumps({"format": "voice2face-bundle", "version": 1}),
                          ["not a Voice2Face style preset"]),
}


@pytest.mark.parametrize("case", list(PRESET_CASES))
def test_import_style_preset_refuses_a_bad_file_and_names_the_field(scene, work, model, case):
    make, words = PRESET_CASES[case]
    data = make(_preset_doc(model))
    path = work / f"preset_{case}.json"
    path.write_bytes(data if isinstance(data, bytes) else data.encode())
    before = snapshot()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.voice2face.import_style_preset(filepath=str(path))
    for w in words + [path.name]:
        assert w in str(err.value), str(err.value)
    assert snapshot() == before


def test_a_scene_preset_for_another_model_is_refused_on_generate(scene, work, bundle, model, speech):
    path = work / "preset_good.json"
    path.write_text(json.dumps(_preset_doc(model)))
    assert bpy.ops.voice2face.import_style_preset(filepath=str(path)) == {"FINISHED"}
    assert scene.voice2face.style_name == "calm"
    other = make_tiny_model()
    import torch
    with torch.no_grad():
        other.face_m2r.first.bias += 0.1  # retrained: another fingerprint
    from voice2face.weights_io.bundle import save_bundle
    scene.voice2face.bundle_dir = str(save_bundle(other, work / "bundle_other"))
    head = add_head()
    add_strip(scene, _wav(work / "foreign.wav", speech[:SR]))
    refused(head, ["calm", "another model", "Optimize the style again"])


# ---------------------------------------------------------------------------------------------
# 4. The batch CLI: one run over every audio, row, transcript and target case

def run_batch(*args, timeout=300):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, str(ROOT / "scripts" / "batch.py"), *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


CAFE_TEXT = "Bób brought a máp of Péru, and maybe some bréad for Pam."  # folds to the sample's own words
TRANSCRIPT_CASES = {  # line id: (text, expected: None = generated with it, else words of the refusal)
    "t_accents": (CAFE_TEXT, None),
    "t_unknown": ("Zorblax brought a map", ["zorblax", "not in the English dictionary"]),
    "t_czech": ("Dobrý den, pane Bělský, jak se máte?", ["jak", "not in English"]),
    "t_cyrillic": ("Привет, как дела?", ["does not look like English", "привет"]),
    "t_huge": (" ".join(["map"] * 3000), ["3000 words", "this line's text"]),
    "t_no_words": ("?! ...", ["no words"]),
}
ROW_CASES = {  # a manifest row (raw CSV) -> words of the problem reported at its line number
    "stray_quote": ('q2,"b.wav', ["malformed CSV row", "quote"]),
    "too_many_columns": ("cols,a.wav,,,text,extra", ["6 columns"]),
    "no_id": (",a.wav", ["empty line id"]),
    "no_audio": ("noaudio,", ["no audio path"]),
    "id_too_long": ("x" * 70 + ",a.wav", ["63-byte"]),
    "control_chars": ("ctl,a\x01b.wav", ["control characters"]),
    "duplicate": ("a_0.5s,half.wav", ["duplicate line id 'a_0.5s'"]),
}
TARGET_CASES = {  # line id: (target, preset, words)
    "g_empty_target": ("Empty", "", ["'Empty' is an empty, not the head mesh"]),
    "g_missing_target": ("Nobody", "", ["target object 'Nobody' is not in scene"]),
    "g_unknown_preset": ("", "grumpy", ["Style preset 'grumpy' does not exist"]),
}


@pytest.fixture(scope="module")
def batch_scene(work):
    """A .blend with the template head and an Empty, for --scene."""
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.voice2face.add_template_head()
    bpy.ops.object.empty_add()
    bpy.context.active_object.name = "Empty"
    path = work / "batch_scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True)
    return path


@pytest.fixture(scope="module")
def matrix_run(work, bundle, audio_files, batch_scene, speech):
    """One batch over a manifest of every case; returns what it printed and wrote, before later tests
    touch the output folder."""
    folder = audio_files["missing"].parent
    sample = _wav(folder / "sample.wav", speech)
    rows = ["line_id,audio,target,preset,text", "# a comment line"]
    where: dict[str, int] = {}
    for name in list(AUDIO_CASES) + ["too_long"]:
        where[f"a_{name}"] = len(rows) + 1
        rows.append(_csv_row([f"a_{name}", os.path.relpath(audio_files[name], work)]))
    for line_id, (text, _) in TRANSCRIPT_CASES.items():
        rows.append(_csv_row([line_id, os.path.relpath(sample, work), "", "", text]))
    for name, (raw, _) in ROW_CASES.items():
        where[f"row_{name}"] = len(rows) + 1
        rows.append(raw.replace("half.wav", os.path.relpath(audio_files["0.5s"], work)))
    for line_id, (target, preset, _) in TARGET_CASES.items():
        rows.append(_csv_row([line_id, os.path.relpath(audio_files["0.5s"], work), target, preset]))
    manifest = work / "matrix.csv"
    manifest.write_text("\n".join(rows) + "\n", encoding="utf-8")
    out = work / "batch_out"
    r = run_batch(manifest, "--out", out, "--model", bundle, "--scene", batch_scene, "--max-minutes", "0.5")
    summary = json.loads((out / "summary.json").read_text())
    return {"r": r, "summary": summary, "out": out, "manifest": manifest, "where": where, "rows": rows,
            "curves": {p.name: p.read_bytes() for p in (out / "curves").glob("*.json")},
            "actions": _blend_actions(out / "lines.blend")}


def _csv_row(fields):
    import io
    buf = io.StringIO()
    csv.writer(buf, lineterminator="").writerow(fields)
    return buf.getvalue()


def _blend_actions(path):
    with bpy.data.libraries.load(str(path)) as (src, _):
        return sorted(src.actions)


def _failed(summary):
    return {p["line"]: p for p in summary["failed"]}


@pytest.mark.parametrize("case", list(AUDIO_CASES) + ["too_long"])
def test_batch_audio_case(matrix_run, case):
    summary, line = matrix_run["summary"], f"a_{case}"
    expected = AUDIO_CASES[case][2] if case != "too_long" else "minutes long; the limit is 0 minutes"
    if isinstance(expected, str):
        assert line in _failed(summary), summary
        msg = _failed(summary)[line]["message"]
        name = AUDIO_CASES[case][1] if case != "too_long" else "long.wav"
        assert expected in msg and name in msg, msg
        assert batch.curve_filename(line) not in matrix_run["curves"]
        return
    assert line in summary["done"], _failed(summary).get(line)
    doc = json.loads(matrix_run["curves"][batch.curve_filename(line)])
    _seconds_ok(expected, doc["audio"]["seconds"], case)
    values = np.asarray(doc["values"])
    assert values.shape == (doc["frame_count"], len(doc["channels"]))
    assert abs(len(values) - expected * 30) <= (4 if case in LOSSY else 1)
    assert np.all(np.isfinite(values)) and values.min() >= 0 and values.max() <= 1


@pytest.mark.parametrize("case", list(TRANSCRIPT_CASES))
def test_batch_transcript_case(matrix_run, case):
    text, words = TRANSCRIPT_CASES[case]
    if words is None:
        assert case in matrix_run["summary"]["done"], _failed(matrix_run["summary"]).get(case)
        doc = json.loads(matrix_run["curves"][batch.curve_filename(case)])
        assert doc["transcript"] == text
        return
    msg = _failed(matrix_run["summary"])[case]["message"]
    for w in words:
        assert w in msg, msg
    assert "caf," not in msg and "belsk," not in msg  # the words as typed, never fragments of them


@pytest.mark.parametrize("case", list(ROW_CASES))
def test_batch_bad_manifest_row_is_reported_by_line_number(matrix_run, case):
    raw, words = ROW_CASES[case]
    n = matrix_run["where"][f"row_{case}"]
    probs = [p for p in matrix_run["summary"]["failed"] if p["where"] == f"matrix.csv:{n}"]
    assert len(probs) == 1, matrix_run["summary"]["failed"]
    for w in words:
        assert w in probs[0]["message"], probs[0]["message"]


@pytest.mark.parametrize("case", list(TARGET_CASES))
def test_batch_target_or_preset_case(matrix_run, case):
    msg = _failed(matrix_run["summary"])[case]["message"]
    for w in TARGET_CASES[case][2]:
        assert w in msg, msg


def test_batch_counts_every_row_once_and_the_blend_holds_what_it_says(matrix_run):
    s, r = matrix_run["summary"], matrix_run["r"]
    rows = [x for x in matrix_run["rows"][1:] if not x.startswith("#")]
    failed_lines = [p["line"] for p in s["failed"] if p["line"] and not p["message"].startswith("duplicate")]
    assert s["total"] == len(rows) == len(s["done"]) + len(s["skipped"]) + len(s["failed"])
    assert not set(s["done"]) & set(failed_lines)
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr, r.stderr[-3000:]
    assert f"({len(s['done'])} Actions)" in r.stdout, r.stdout[-2500:]
    assert matrix_run["actions"] == sorted(f"V2F_{x}" for x in s["done"])
    # the target failures were generated as curve files, then failed at the .blend: counted as failed only
    assert "g_empty_target" in failed_lines and "g_empty_target" not in s["done"]


# ---------------------------------------------------------------------------------------------
# 5. The batch CLI: damaged outputs, a killed run, concurrent runs, unusable --out and models

@pytest.fixture(scope="module")
def resumed_run(matrix_run, bundle, batch_scene):
    """Damage three curve files and the ledger, make lines.blend unsaveable, and run again."""
    out, done = matrix_run["out"], sorted(matrix_run["summary"]["done"])
    cut, edited, deleted = (out / "curves" / batch.curve_filename(x) for x in done[:3])
    cut.write_bytes(cut.read_bytes()[: 200])
    text = edited.read_text()
    i = text.index('"values"')
    edited.write_text(text[:i] + text[i:].replace("0.", "0.9", 1))  # still a valid curve file, one value edited
    deleted.unlink()
    with open(next((out / "ledger").glob("*.jsonl")), "a") as f:
        f.write('{"line": "a_flac", "curves": 5}\n{"cut short by a cras')
    (out / "lines.blend").unlink()
    (out / "lines.blend").mkdir()
    r = run_batch(matrix_run["manifest"], "--out", out, "--model", bundle, "--scene", batch_scene,
                  "--max-minutes", "0.5")
    return {"r": r, "summary": json.loads((out / "summary.json").read_text()), "redone": done[:3], "out": out}


def test_resume_remakes_exactly_the_damaged_curve_files(matrix_run, resumed_run):
    s = resumed_run["summary"]
    assert sorted(s["done"]) == resumed_run["redone"], s["done"]
    assert sorted(s["skipped"]) == sorted(set(matrix_run["summary"]["done"]) - set(resumed_run["redone"]))
    now = {p.name: p.read_bytes() for p in (resumed_run["out"] / "curves").glob("*.json")}
    assert now == matrix_run["curves"]  # the same bytes as the first run made
    ledger = batch.Ledger(resumed_run["out"], "read-only check")  # the redone lines' entries survived the
    assert all(ledger.entries[x]["curves_sha1"] for x in resumed_run["redone"])  # line a crash cut short


def test_an_unsaveable_blend_is_an_error_and_the_summary_is_still_written(matrix_run, resumed_run):
    r, s = resumed_run["r"], resumed_run["summary"]
    assert r.returncode == 1 and "Traceback" not in r.stdout + r.stderr
    assert any("lines.blend" in e and "curve files are complete" in e for e in s["errors"]), s["errors"]
    assert s["total"] == matrix_run["summary"]["total"] == len(s["done"]) + len(s["skipped"]) + len(s["failed"])


def test_a_killed_run_resumes_where_it_stopped(work, bundle, audio_files, matrix_run):
    ok = [x for x in matrix_run["summary"]["done"] if x.startswith("a_")]
    manifest = work / "kill.csv"
    manifest.write_text("\n".join(_csv_row([x, os.path.relpath(audio_files[x[2:]], work)]) for x in ok) + "\n")
    out = work / "kill_out"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    p = subprocess.Popen([sys.executable, str(ROOT / "scripts" / "batch.py"), str(manifest), "--out", str(out),
                          "--model", str(bundle), "--no-blend"], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and p.poll() is None:
        ledger = list((out / "ledger").glob("*.jsonl")) if (out / "ledger").is_dir() else []
        if ledger and ledger[0].read_text().count("\n") >= 2:
            break
        time.sleep(0.01)
    p.send_signal(signal.SIGKILL)
    p.wait()
    finished = sum(1 for _ in (out / "curves").glob("*.json"))
    assert 2 <= finished < len(ok), "the run finished before it was killed: give it more lines"
    r = run_batch(manifest, "--out", out, "--model", bundle, "--no-blend")  # the killed run's lock is gone
    s = json.loads((out / "summary.json").read_text())
    assert r.returncode == 0, r.stdout + r.stderr
    assert len(s["skipped"]) >= 2 and len(s["done"]) + len(s["skipped"]) == len(ok)
    for x in ok:
        name = batch.curve_filename(x)
        assert (out / "curves" / name).read_bytes() == matrix_run["curves"][name]


def test_a_second_run_on_the_same_lines_is_refused(work, bundle, audio_files):
    manifest = work / "busy.csv"
    manifest.write_text(_csv_row(["b1", os.path.relpath(audio_files["0.5s"], work)]) + "\n")
    out = work / "busy_out"
    out.mkdir()
    held = batch.claim_lines(out, 0, 1)  # as a running batch holds it
    try:
        r = run_batch(manifest, "--out", out, "--model", bundle, "--no-blend")
    finally:
        held.release()
    assert r.returncode == 2 and "another batch run is already working on these lines" in r.stderr, r.stderr
    assert f"pid {os.getpid()}" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "curves").exists() and not (out / "ledger").exists()


def test_shard_claims_conflict_exactly_when_they_share_lines(tmp_path):
    held = batch.claim_lines(tmp_path, 0, 2)
    try:
        for i, n, conflict in ((1, 2, False), (0, 2, True), (0, 1, True), (1, 4, False), (3, 4, False),
                               (2, 4, True), (1, 3, True)):
            if conflict:
                with pytest.raises(batch.BatchBusy, match="another batch run"):
                    batch.claim_lines(tmp_path, i, n)
            else:
                batch.claim_lines(tmp_path, i, n).release()
    finally:
        held.release()
    batch.claim_lines(tmp_path, 0, 1).release()  # free again once released


@pytest.mark.parametrize("case", ["under_a_file", "is_a_file", "read_only"])
def test_an_unusable_out_folder_is_refused_before_any_work(work, bundle, audio_files, case):
    manifest = work / "out_case.csv"
    manifest.write_text(_csv_row(["o1", os.path.relpath(audio_files["0.5s"], work)]) + "\n")
    blocker = work / "a_file"
    blocker.write_text("not a folder")
    out = {"under_a_file": blocker / "out", "is_a_file": blocker, "read_only": Path("/proc")}[case]  # root may
    # write anywhere else, so an existing read-only folder is /proc (or a chmod 555 one for other users)
    if case == "read_only" and os.geteuid() != 0:
        out = work / "read_only"
        out.mkdir(exist_ok=True)
        out.chmod(0o555)
    r = run_batch(manifest, "--out", out, "--model", bundle)
    assert r.returncode == 2 and str(out) in r.stderr and "Traceback" not in r.stderr, r.stderr
    assert ("is a file, not a folder" if case == "is_a_file" else "cannot write to the output folder") in r.stderr
    assert blocker.read_text() == "not a folder"


@pytest.mark.parametrize("case", ["missing_offset_scale", "preset_not_numbers", "tensors_pickle"])
def test_batch_with_a_damaged_model_says_which_file_and_field(work, bundle, audio_files, case):
    folder = _damaged_bundle(work, bundle, case)
    manifest = work / "model_case.csv"
    manifest.write_text(_csv_row(["m1", os.path.relpath(audio_files["0.5s"], work)]) + "\n")
    out = work / f"model_out_{case}"
    r = run_batch(manifest, "--out", out, "--model", folder, "--no-blend")
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    for w in BUNDLE_CASES[case][1] + [str(folder)]:
        assert w in r.stderr, r.stderr
    assert not (out / "curves").exists()


# ---------------------------------------------------------------------------------------------
# 6. Transcripts through Generate, and the progress of long lines

@pytest.mark.parametrize("case", list(TRANSCRIPT_CASES))
def test_generate_with_a_strip_transcript(scene, work, speech, case):
    text, words = TRANSCRIPT_CASES[case]
    head = add_head()
    strip = add_strip(scene, _wav(work / "spoken.wav", speech))
    strip.voice2face_transcript = text
    if words is None:
        assert generate(head) == {"FINISHED"}
        check_keys(head, strip)
    else:
        refused(head, words)


def test_a_long_line_shows_progress_while_it_is_worked_on():
    import io

    class Log(io.StringIO):
        def isatty(self):
            return False
    log = Log()
    progress = batch.BatchProgress(2, stream=log, every_s=0.05)
    progress.update("ok", 60.0, line="first", force=True)
    progress.working("long_line", 1200.0)
    time.sleep(0.3)
    progress.update("ok", 1200.0, line="long_line")
    text = log.getvalue()
    assert "working on 'long_line' (20.0 min of audio) for 0:00:00" in text, text
    assert "left at this run's speed" in text
