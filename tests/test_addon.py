"""The add-on in Blender (bpy, background mode): registration, template head, Generate Lip Sync."""
import json
import os
import sys
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from blender_helpers import add_head, add_strip, generate, keyed

bpy = pytest.importorskip("bpy")

import voice2face  # noqa: E402
from voice2face.core.head import channels
from voice2face.core.training import metrics  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"


pytestmark = pytest.mark.usefixtures("addon")


def face_rig_from_keys(head, rig):
    """Template face rig values per keyed frame, read back from the generated keys."""
    shape = keyed(head.data.shape_keys)
    jaw = keyed(rig)[('pose.bones["jaw"].rotation_euler', 0)]
    frames = jaw[0]
    values = np.zeros((len(frames), len(channels.FACE_CHANNELS)), np.float32)
    for i, name in enumerate(channels.FACE_CHANNELS):
        if name == channels.JAW_CHANNEL:
            values[:, i] = jaw[1] / channels.JAW_MAX_ANGLE
        else:
            values[:, i] = shape[(f'key_blocks["{name}"].value', 0)][1]
    return frames, values


def snapshot():
    """What a refused operation must leave untouched."""
    def action_of(idb):
        ad = getattr(idb, "animation_data", None)
        return ad.action.name if ad and ad.action else None
    return (
        sorted(o.name for o in bpy.data.objects),
        sorted((a.name, a.use_fake_user) for a in bpy.data.actions),
        {o.name: action_of(o) for o in bpy.data.objects},
        {k.name: ([b.value for b in k.key_blocks], action_of(k)) for k in bpy.data.shape_keys},
        {o.name: [(tuple(b.rotation_euler), b.rotation_mode) for b in o.pose.bones]
         for o in bpy.data.objects if o.type == "ARMATURE"},
    )


def test_register_unregister_register_leaves_nothing_behind():
    voice2face.unregister()
    assert not hasattr(bpy.types.Scene, "voice2face")
    assert not hasattr(bpy.types, "VOICE2FACE_OT_generate_lipsync")
    assert not hasattr(bpy.types, "VOICE2FACE_PT_main")
    voice2face.register()
    bpy.ops.wm.read_factory_settings(use_empty=True)
    assert bpy.ops.voice2face.add_template_head() == {"FINISHED"}


def test_template_head_becomes_the_active_target(scene):
    head = add_head()
    s = scene.voice2face
    assert bpy.context.view_layer.objects.active == head
    assert (s.head, s.tongue.name, s.rig.name) == (head, "V2F_Tongue", "V2F_Rig")
    assert {"lip_upper_center", "lip_lower_center"} <= set(head.vertex_groups.keys())
    assert set(channels.FACE_SHAPE_KEYS) <= set(head.data.shape_keys.key_blocks.keys())
    assert set(channels.TONGUE_CHANNELS) <= set(s.tongue.data.shape_keys.key_blocks.keys())


@pytest.mark.parametrize("fps,fps_base", [(24, 1.0), (25, 1.0), (30, 1.0), (60, 1.0), (30000, 1001.0)])
def test_keys_cover_the_trimmed_strip_at_the_scene_rate_and_match_the_model(scene, fps, fps_base):
    from voice2face.core.runtime.audio import load_audio
    from voice2face.core.runtime.inference import generate as model_generate
    from voice2face.core.runtime.retime import curves_at_times
    from voice2face.weights_io.bundle import cached_bundle
    scene.render.fps, scene.render.fps_base = fps, fps_base
    head = add_head()
    strip = add_strip(scene, SAMPLE, start=11)
    strip.frame_final_start = 11 + int(0.5 * fps / fps_base)  # trim the first half second
    assert generate(head) == {"FINISHED"}
    frames, values = face_rig_from_keys(head, scene.voice2face.rig)
    assert frames[0] == strip.frame_final_start and frames[-1] == strip.frame_final_end - 1
    assert np.all(np.diff(frames) == 1)
    times = (frames - strip.frame_start) * fps_base / fps
    model = cached_bundle()
    curves = model_generate(model, load_audio(SAMPLE), model.presets["neutral"])
    expected = curves_at_times(curves.face, times)
    assert np.abs(values - expected).max() < 1e-4
    tongue = keyed(scene.voice2face.tongue.data.shape_keys)
    assert len(tongue) == len(channels.TONGUE_CHANNELS)
    assert all(len(f) == len(frames) for f, _ in tongue.values())
    action = head.data.shape_keys.animation_data.action
    assert action.name == "V2F_line"
    assert scene.voice2face.rig.animation_data.action == action


def test_english_lip_seals_key_what_the_english_recognizer_seals(scene):
    from voice2face.core.runtime.audio import load_audio
    from voice2face.core.runtime.inference import generate as model_generate
    from voice2face.core.runtime.retime import curves_at_times
    from voice2face.weights_io.bundle import cached_bundle
    scene.render.fps = 30
    head = add_head()
    add_strip(scene, SAMPLE, start=1)
    scene.voice2face.lip_seals = "ENGLISH_WORDS"
    assert generate(head) == {"FINISHED"}
    frames, values = face_rig_from_keys(head, scene.voice2face.rig)
    model = cached_bundle()
    curves = model_generate(model, load_audio(SAMPLE), model.presets["neutral"], "english_words")
    assert np.abs(values - curves_at_times(curves.face, (frames - 1) / 30)).max() < 1e-4
    alone = model_generate(model, load_audio(SAMPLE), model.presets["neutral"])
    assert not np.array_equal(curves.seal, alone.seal)  # the choice did reach the seals


def test_a_scene_saved_with_the_removed_phone_recognizer_generates_with_the_model_alone(scene):
    from voice2face.core.runtime.audio import load_audio
    from voice2face.core.runtime.inference import generate as model_generate
    from voice2face.core.runtime.retime import curves_at_times
    from voice2face.weights_io.bundle import cached_bundle
    scene.render.fps = 30
    head = add_head()
    add_strip(scene, SAMPLE, start=1)
    scene.voice2face["lip_seals"] = 1  # what a .blend saved with "Phone Recognizer" holds
    assert generate(head) == {"FINISHED"}
    frames, values = face_rig_from_keys(head, scene.voice2face.rig)
    model = cached_bundle()
    alone = model_generate(model, load_audio(SAMPLE), model.presets["neutral"], "none")
    assert np.abs(values - curves_at_times(alone.face, (frames - 1) / 30)).max() < 1e-4


def test_a_strips_transcript_keys_what_its_aligned_seals_give(scene):
    from voice2face.core.runtime.audio import load_audio
    from voice2face.core.runtime.inference import generate as model_generate
    from voice2face.core.runtime.retime import curves_at_times
    from voice2face.weights_io.bundle import cached_bundle
    scene.render.fps = 30
    head = add_head()
    text = json.loads(SAMPLE.with_suffix(".json").read_text())["text"]
    add_strip(scene, SAMPLE, start=1).voice2face_transcript = text
    assert generate(head) == {"FINISHED"}
    frames, values = face_rig_from_keys(head, scene.voice2face.rig)
    model = cached_bundle()
    curves = model_generate(model, load_audio(SAMPLE), model.presets["neutral"], transcript=text)
    assert np.abs(values - curves_at_times(curves.face, (frames - 1) / 30)).max() < 1e-4
    assert (curves.seal == -1).any()  # the transcript, not a recognizer, made the seals


def test_lips_come_together_on_bilabials_and_open_on_vowels(scene):
    """Read back from the keys: each /p b m/ pulls the lips far closer than the vowels around it.

    The bundled model does not yet press them to the closure metric's 1 mm on every /p b m/
    (bench/eval_lipsync.py reports that); this guards what it does deliver.
    """
    scene.render.fps = 30
    head = add_head()
    add_strip(scene, SAMPLE, start=1)
    generate(head)
    frames, values = face_rig_from_keys(head, scene.voice2face.rig)
    gap = metrics.lip_gap(values)
    phones = [(p["start"], p["end"], p["phone"]) for p in json.loads(SAMPLE.with_suffix(".json").read_text())["phones"]]
    t = (frames - 1) / 30
    closest = np.array([gap[(t >= s - 1 / 60) & (t < e + 1 / 60)].min() for s, e, p in phones if p in "pbm"])
    vowels = np.array([gap[np.argmin(np.abs(t - (s + e) / 2))] for s, e, p in phones
                       if p in ("aa", "ae", "ao", "ey", "uw", "eh", "er")])
    assert np.median(vowels) > 0.005, f"vowels should open the mouth: median gap {np.median(vowels) * 1e3:.1f} mm"
    assert np.median(closest) < 0.5 * np.median(vowels)
    assert (closest < 0.003).mean() >= 0.5, f"lip gap at /p b m/ (mm): {np.round(closest * 1e3, 1)}"


def test_a_users_head_finds_its_armature_and_tongue(scene):
    head = add_head()
    for obj, name in ((head, "MyHead"), (scene.voice2face.tongue, "MyTongue"), (scene.voice2face.rig, "MyRig")):
        obj.name = name
    s = scene.voice2face
    s.head = s.tongue = s.rig = None  # nothing set in the panel: found from the Armature modifier
    add_strip(scene, SAMPLE)
    assert generate(head) == {"FINISHED"}
    assert ('pose.bones["jaw"].rotation_euler', 0) in keyed(bpy.data.objects["MyRig"])
    assert len(keyed(bpy.data.objects["MyTongue"].data.shape_keys)) == len(channels.TONGUE_CHANNELS)


def test_an_arkit_head_without_bones_gets_its_jaw_on_the_jawopen_shape_key(scene):
    bpy.ops.mesh.primitive_monkey_add()
    head = bpy.context.active_object
    head.shape_key_add(name="Basis")
    for name in ("jawOpen", "mouthClose", "mouthSmileLeft"):
        head.shape_key_add(name=name)
    add_strip(scene, SAMPLE)
    assert generate(head) == {"FINISHED"}
    curves = keyed(head.data.shape_keys)
    assert {p for p, _ in curves} == {f'key_blocks["{n}"].value' for n in ("jawOpen", "mouthClose", "mouthSmileLeft")}
    jaw = curves[('key_blocks["jawOpen"].value', 0)][1]
    assert 0 <= jaw.min() and jaw.max() <= 1 and jaw.max() > jaw.min()


def test_second_run_replaces_only_its_own_action(scene):
    head = add_head()
    key = head.data.shape_keys
    mine = bpy.data.actions.new("MyFaceTake")  # the user's own take, assigned to the face
    key.animation_data_create().action = mine
    other = bpy.data.actions.new("Unrelated")
    other.use_fake_user = True
    add_strip(scene, SAMPLE)
    generate(head)
    first = {a.name for a in bpy.data.actions}
    generate(head)
    assert {a.name for a in bpy.data.actions} == first == {"MyFaceTake", "Unrelated", "V2F_line"}
    assert bpy.data.actions["MyFaceTake"].use_fake_user, "the user's take must survive saving"
    assert key.animation_data.action.name == "V2F_line"


def test_generate_is_undoable():
    assert "UNDO" in bpy.types.VOICE2FACE_OT_generate_lipsync.bl_options
    assert "UNDO" in bpy.types.VOICE2FACE_OT_add_template_head.bl_options


def _corrupt(path):
    path.write_bytes(b"RIFF\x10\x00\x00\x00WAVEfmt garbage" + os.urandom(64))


@pytest.mark.parametrize("case", ["no_strip", "color_strip", "no_head", "head_without_channels",
                                  "corrupt_audio", "missing_audio", "silent_audio", "unknown_transcript_word",
                                  "english_seals_without_whisper"])
def test_refused_inputs_say_why_and_change_nothing(scene, tmp_path, monkeypatch, case):
    head = add_head()
    wav = tmp_path / "line.wav"
    sf.write(wav, sf.read(SAMPLE)[0], 16000)
    target = head
    if case == "color_strip":
        se = scene.sequence_editor_create()
        se.active_strip = se.strips.new_effect("color", "COLOR", 1, 1, length=20)
    elif case != "no_strip":
        add_strip(scene, wav).voice2face_transcript = "Zorblax brought a map" if case == "unknown_transcript_word" else ""
    if case == "no_head":
        bpy.context.view_layer.objects.active = None
        scene.voice2face.head = None
        target = None
    elif case == "head_without_channels":
        bpy.ops.mesh.primitive_cube_add()
        target = bpy.context.active_object
        scene.voice2face.head, scene.voice2face.tongue, scene.voice2face.rig = target, None, None
    elif case == "corrupt_audio":
        _corrupt(wav)
    elif case == "missing_audio":
        wav.unlink()
    elif case == "silent_audio":
        sf.write(wav, np.zeros(32000, np.float32), 16000)
    elif case == "english_seals_without_whisper":
        from voice2face.core.runtime import whisper_words as english_words
        scene.voice2face.lip_seals = "ENGLISH_WORDS"
        monkeypatch.setitem(sys.modules, "faster_whisper", None)  # as if not installed
        english_words._model.cache_clear()
    before = snapshot()
    with pytest.raises(RuntimeError) as err:
        generate(target)
    words = {"no_strip": "sound strip", "color_strip": "not a sound strip", "no_head": "No head",
             "head_without_channels": "none of the model's channels", "corrupt_audio": "line.wav",
             "missing_audio": "does not exist", "silent_audio": "silence",
             "unknown_transcript_word": "zorblax", "english_seals_without_whisper": "extension zip"}[case]
    assert words in str(err.value)
    assert snapshot() == before
