"""Style latents: latent optimization from reference Actions, scene presets, JSON, blend and intensity."""
import json
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
import torch
from voice2face.core.head import channels
from voice2face.core.runtime import style as latent
from voice2face.core.runtime.audio import load_audio
from voice2face.core.runtime.inference import decode_offsets, generate, speech_inputs
from voice2face.weights_io import presets as wpresets

try:
    import bpy
except ImportError:  # the core tests above the Blender ones still run
    bpy = None

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "samples" / "sample_line.wav"
SMILE = [channels.FACE_CHANNELS.index("mouthSmileLeft"), channels.FACE_CHANNELS.index("mouthSmileRight")]


def split_sample():
    """Two different stretches of speech from the sample line: references and unseen audio."""
    s = load_audio(SAMPLE)
    cut = int(0.55 * len(s))
    return s[:cut], s[cut:]


# ---------------------------------------------------------------------------- core (no bpy)
def test_fast_loss_equals_the_reference_decoder_path(tiny_model):
    a, _ = split_sample()
    feats, windows = speech_inputs(a, tiny_model.stats, tiny_model.face.cfg)
    n = windows.shape[0] - 2
    target = torch.randn(n, tiny_model.face.cfg.out_dim)
    clip = latent.slice_clip(feats, windows, 5, target[5:40])
    full = decode_offsets(tiny_model.face, feats, windows, torch.zeros(4))[5:40]
    assert torch.allclose(decode_offsets(tiny_model.face, clip.feats, clip.windows, torch.zeros(4)), full, atol=1e-5)
    z = torch.tensor([0.3, -0.2, 0.5, 0.1])
    w = tiny_model.face.dec_out.weight
    prep = latent._Prepared(tiny_model.face, clip, w.T @ w)
    cond = tiny_model.face.condition(z.reshape(1, -1), torch.tensor([0]))
    with torch.no_grad():
        fast = float(prep.sq_error_sum(tiny_model.face, cond)) / len(clip.target)
        ref = float(latent.clip_mse(tiny_model.face, [clip], z))
    assert abs(fast - ref) < 1e-4 * max(1.0, ref)


def test_optimization_recovers_a_known_style_on_unseen_audio(tiny_model):
    """Targets made by the decoder at z*: the optimized z beats z = 0 there and, on other audio,
    generates closer to z*'s output than z = 0 does (the paper's NLO ablation, in miniature)."""
    a, b = split_sample()
    z_star = np.array([1.0, -0.8, 0.6, 0.9], np.float32)
    feats, windows = speech_inputs(a, tiny_model.stats, tiny_model.face.cfg)
    with torch.no_grad():
        target = decode_offsets(tiny_model.face, feats, windows, torch.from_numpy(z_star))
    clips = [latent.slice_clip(feats, windows, 0, target[:50]), latent.slice_clip(feats, windows, 50, target[50:])]
    res = latent.optimize_latent(tiny_model.face, clips, steps=120)
    assert res.mse_after < 0.5 * res.mse_zero
    fb, wb = speech_inputs(b, tiny_model.stats, tiny_model.face.cfg)
    with torch.no_grad():
        want = decode_offsets(tiny_model.face, fb, wb, torch.from_numpy(z_star))
        err_opt = float(((decode_offsets(tiny_model.face, fb, wb, torch.from_numpy(res.z)) - want) ** 2).mean())
        err_zero = float(((decode_offsets(tiny_model.face, fb, wb, torch.zeros(4)) - want) ** 2).mean())
    assert err_opt < 0.5 * err_zero
    assert all(p.requires_grad for p in tiny_model.face.parameters()), "weights must be unfrozen afterwards"


def test_cancel_stops_early_and_keeps_z(tiny_model):
    a, _ = split_sample()
    feats, windows = speech_inputs(a, tiny_model.stats, tiny_model.face.cfg)
    clip = latent.slice_clip(feats, windows, 0, torch.zeros(30, tiny_model.face.cfg.out_dim))
    res = latent.optimize_latent(tiny_model.face, [clip], steps=100, progress=lambda step, mse: step < 4)
    assert res.cancelled and res.steps == 5


def test_style_arithmetic():
    z1, z2 = np.array([1, 2, 3], np.float32), np.array([3, 2, -1], np.float32)
    assert np.array_equal(latent.style_latent(z1, z2, 0.0), z1)
    assert np.array_equal(latent.style_latent(z1, z2, 1.0), z2)
    assert np.allclose(latent.style_latent(z1, z2, 0.25), [1.5, 2, 2])
    v = np.array([[0.2, 0.6, 0.0]], np.float32)
    assert np.array_equal(latent.apply_intensity(v, 0.0), np.zeros_like(v))
    assert latent.apply_intensity(v, 1.0) is v
    assert np.allclose(latent.apply_intensity(v, 2.0), [[0.4, 1.0, 0.0]])


def test_preset_file_round_trip_and_refusals(tmp_path, tiny_model):
    from voice2face.weights_io.bundle import model_fingerprint
    fp = model_fingerprint(tiny_model)
    z = np.array([0.1, -2.5e-3, 1 / 3, 7.0], np.float32)
    path = wpresets.save_preset(wpresets.Preset("calm", z, fp), tmp_path / "calm")
    assert path.suffix == ".json"
    back = wpresets.load_preset(path, tiny_model)
    assert back.name == "calm" and back.model == fp and np.array_equal(back.z, z) and back.z.dtype == np.float32
    data = json.loads(path.read_text())
    assert data["format"] == "voice2face-preset" and data["version"] == 1
    data["model"] = "0123456789abcdef"
    (tmp_path / "other.json").write_text(json.dumps(data))
    with pytest.raises(wpresets.PresetError) as err:
        wpresets.load_preset(tmp_path / "other.json", tiny_model)
    assert "other.json" in str(err.value) and "0123456789abcdef" in str(err.value) and fp in str(err.value)
    for bad, words in (("{", "not valid JSON"), ('{"format": "x"}', "not a Voice2Face style preset"),
                       (json.dumps({**data, "z": "abc"}), "'z'")):
        (tmp_path / "bad.json").write_text(bad)
        with pytest.raises(wpresets.PresetError, match=words):
            wpresets.load_preset(tmp_path / "bad.json")
    short = wpresets.Preset("short", z[:2], fp)
    with pytest.raises(wpresets.PresetError, match="latent values"):
        wpresets.lookup(tiny_model, "short", {"short": short})


def test_choose_style_blends_and_checks(tiny_model):
    from voice2face.weights_io.bundle import model_fingerprint
    fp = model_fingerprint(tiny_model)
    other = wpresets.Preset("other", np.array([1, 0, 0, 0], np.float32), fp)
    scene = {"other": other}
    assert np.array_equal(wpresets.choose_style(tiny_model, "neutral", scene).z, tiny_model.presets["neutral"])
    assert np.array_equal(wpresets.choose_style(tiny_model, "neutral", scene, "other", 1.0).z, other.z)
    half = wpresets.choose_style(tiny_model, "neutral", scene, "other", 0.5, 0.7)
    assert np.allclose(half.z, [0.75, 0.25, 0.25, 0.25]) and half.intensity == 0.7
    with pytest.raises(wpresets.PresetError, match="does not exist"):
        wpresets.choose_style(tiny_model, "nope", scene)
    with pytest.raises(wpresets.PresetError, match="another model"):
        wpresets.choose_style(tiny_model, "x", {"x": wpresets.Preset("x", other.z, "feedfacefeedface")})


# ---------------------------------------------------------------------------- in Blender
@pytest.fixture(scope="module")
def addon():
    if bpy is None:
        pytest.skip("needs the bpy module")
    import voice2face
    voice2face.register()
    yield voice2face
    voice2face.unregister()


@pytest.fixture
def scene(addon):
    bpy.ops.wm.read_factory_settings(use_empty=True)
    sc = bpy.context.scene
    sc.render.fps, sc.render.fps_base = 30, 1.0
    return sc


@pytest.fixture
def wavs(tmp_path):
    a, b = split_sample()
    sf.write(tmp_path / "refs.wav", a, 16000)
    sf.write(tmp_path / "unseen.wav", b, 16000)
    return tmp_path / "refs.wav", tmp_path / "unseen.wav"


def _ctx(obj):
    return bpy.context.temp_override(object=obj, active_object=obj, selected_objects=[obj])


def add_head():
    bpy.ops.voice2face.add_template_head()
    return bpy.data.objects["V2F_Head"]


def add_strip(scene, path, name, start=1):
    se = scene.sequence_editor_create()
    strip = se.strips.new_sound(name, str(path), 1, start)
    se.active_strip = strip
    return strip


def generate_line(head, scene, path, name):
    add_strip(scene, path, name)
    with _ctx(head):
        assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
    return bpy.data.actions[f"V2F_{name}"]


def face_values(head, action_name=None):
    """Keyed template face values (frames x channels) of the head's current Action."""
    key = head.data.shape_keys
    act = bpy.data.actions[action_name] if action_name else key.animation_data.action
    from voice2face.operators.style_refs import face_fcurves
    curves = face_fcurves(act, {})
    n = len(next(iter(curves.values()))[0].keyframe_points)
    out = np.zeros((n, len(channels.FACE_CHANNELS)), np.float32)
    for name, (fc, scale) in curves.items():
        co = np.empty(2 * n, np.float32)
        fc.keyframe_points.foreach_get("co", co)
        out[:, channels.FACE_CHANNELS.index(name)] = co[1::2] / scale
    return out


def smile_more(action, amount=0.3):
    """What an artist does in the Graph Editor: raise both smile curves."""
    from voice2face.operators.style_refs import action_channelbags
    for cb in action_channelbags(action):
        for fc in cb.fcurves:
            if fc.data_path in ('key_blocks["mouthSmileLeft"].value', 'key_blocks["mouthSmileRight"].value'):
                for kp in fc.keyframe_points:
                    kp.co[1] = min(1.0, kp.co[1] + amount)
                    kp.handle_left[1], kp.handle_right[1] = kp.co[1], kp.co[1]
                fc.update()


def state():
    s = bpy.context.scene.voice2face
    return (sorted(a.name for a in bpy.data.actions), [(p.name, [f.value for f in p.z]) for p in s.scene_presets],
            s.style_name, [(r.frame_start, r.frame_end, r.use) for r in s.references])


def test_optimize_style_on_an_artists_edit_moves_unseen_lines_towards_it(scene, wavs, capsys):
    head = add_head()
    act = generate_line(head, scene, wavs[0], "refs")
    neutral_refs = face_values(head)
    smile_more(act)
    scene.frame_current = 10
    with _ctx(head):
        assert bpy.ops.voice2face.add_reference() == {"FINISHED"}  # one click: the head's Action + the strip
    s = scene.voice2face
    ref = s.references[0]
    assert (ref.action, ref.audio_source, ref.strip) == (act, "STRIP", "refs") and ref.use
    assert ref.frame_start == 1 and ref.frame_end == len(neutral_refs)
    with _ctx(head):
        assert bpy.ops.voice2face.optimize_style(name="smiley", steps=120) == {"FINISHED"}
    out = capsys.readouterr().out
    assert "step 120/120" in out and "MSE" in out
    preset = s.scene_presets["smiley"]
    assert s.style_name == "smiley" and s.style_preset == "smiley"
    assert len(preset.z) == 16 and preset.model
    assert 0 <= preset.mse_after < 0.8 * preset.mse_zero, (preset.mse_zero, preset.mse_after)
    assert len(preset.gain) == len(preset.bias) == len(channels.FACE_CHANNELS)
    assert preset.bias[SMILE[0]].value > 0.1 and preset.bias[SMILE[1]].value > 0.1  # the artist's +0.3
    s.style_rig_correction = False  # the paper's latent alone, for the printed comparison
    with _ctx(head):
        assert bpy.ops.voice2face.optimize_style(name="smiley_z", steps=120) == {"FINISHED"}
    z_only = s.scene_presets["smiley_z"]
    assert len(z_only.gain) == 0 and z_only.mse_after < z_only.mse_zero
    # an unseen line in each style
    add_strip(scene, wavs[1], "unseen")
    smile = {}
    for style in ("neutral", "smiley_z", "smiley"):
        s.style_name = style
        with _ctx(head):
            bpy.ops.voice2face.generate_lipsync(strip="unseen")
        smile[style] = float(face_values(head)[:, SMILE].mean())
    print(f"smile on unseen audio: neutral {smile['neutral']:.3f}, latent only {smile['smiley_z']:.3f}, "
          f"latent + rig correction {smile['smiley']:.3f}; MSE {preset.mse_zero:.4f} (z=0) -> {preset.mse_after:.4f}")
    shift = smile["smiley"] - smile["neutral"]
    assert shift > 0.1, f"smile moved by {shift:+.3f} on unseen audio"


@pytest.mark.parametrize("case", ["none_selected", "no_channels", "audio_short", "outside_action"])
def test_bad_references_say_why_and_change_nothing(scene, wavs, case):
    head = add_head()
    act = generate_line(head, scene, wavs[0], "refs")
    with _ctx(head):
        bpy.ops.voice2face.add_reference()
    ref = scene.voice2face.references[0]
    n = int(ref.frame_end)
    if case == "none_selected":
        ref.use = False
    elif case == "no_channels":
        other = bpy.data.actions.new("Blink")
        other.use_fake_user = True
        from bpy_extras import anim_utils
        slot = other.slots.new(id_type="OBJECT", name="x")
        cb = anim_utils.action_ensure_channelbag_for_slot(other, slot)
        fc = cb.fcurves.ensure("location", index=2)
        fc.keyframe_points.insert(1, 0.0)
        fc.keyframe_points.insert(n, 1.0)
        ref.action = other
    elif case == "audio_short":
        # the Action is longer than the audio: key one frame 2 s past the end, and ask for it
        from voice2face.operators.style_refs import face_fcurves
        for fc, _ in face_fcurves(act, {}).values():
            fc.keyframe_points.insert(n + 60, 0.0)
        ref.frame_end = n + 60
    else:
        ref.frame_start, ref.frame_end = 1, n + 30
    before = state()
    with pytest.raises(RuntimeError) as err:
        with _ctx(head):
            bpy.ops.voice2face.optimize_style(name="x", steps=10)
    words = {"none_selected": "No reference selected", "no_channels": "none of the model's face channels",
             "audio_short": "audio is shorter than the range", "outside_action": "outside the Action"}[case]
    assert words in str(err.value)
    assert state() == before


def _store(name, z, fp=None, correction=None):
    from voice2face.operators.style_refs import store_preset
    from voice2face.weights_io.bundle import cached_bundle, model_fingerprint
    s = bpy.context.scene.voice2face
    return store_preset(s, wpresets.Preset(name, np.asarray(z, np.float32), fp or model_fingerprint(cached_bundle()),
                                           correction=correction))


def test_preset_json_round_trip_gives_identical_z_and_curves(scene, wavs, tmp_path):
    head = add_head()
    rng = np.random.default_rng(3)
    p = len(channels.FACE_CHANNELS)
    corr = latent.RigCorrection(rng.uniform(0.8, 1.3, p).astype(np.float32), rng.uniform(-0.1, 0.2, p).astype(np.float32))
    name = _store("bright", rng.normal(0, 0.7, 16), correction=corr)
    s = scene.voice2face
    s.style_name = name
    generate_line(head, scene, wavs[1], "line")
    before = face_values(head)
    z_before = [f.value for f in s.scene_presets[name].z]
    corr_before = ([f.value for f in s.scene_presets[name].gain], [f.value for f in s.scene_presets[name].bias])
    path = tmp_path / "bright.json"
    assert bpy.ops.voice2face.export_style_preset(filepath=str(path), name=name) == {"FINISHED"}
    assert json.loads(path.read_text())["model"] == s.scene_presets[name].model
    assert bpy.ops.voice2face.remove_style_preset() == {"FINISHED"}
    assert len(s.scene_presets) == 0 and s.style_name == "neutral"
    assert bpy.ops.voice2face.import_style_preset(filepath=str(path)) == {"FINISHED"}
    assert s.style_name == "bright" and [f.value for f in s.scene_presets["bright"].z] == z_before
    assert ([f.value for f in s.scene_presets["bright"].gain], [f.value for f in s.scene_presets["bright"].bias]) \
        == corr_before
    with _ctx(head):
        bpy.ops.voice2face.generate_lipsync(strip="line")
    assert np.array_equal(face_values(head), before)


def test_preset_for_another_model_is_refused_on_import_and_on_use(scene, wavs, tmp_path):
    from voice2face.weights_io.bundle import cached_bundle, model_fingerprint
    head = add_head()
    add_strip(scene, wavs[1], "line")
    path = tmp_path / "alien.json"
    path.write_text(json.dumps({"format": "voice2face-preset", "version": 1, "name": "alien", "z": [0.0] * 16,
                                "model": "0000deadbeef0000"}))
    before = state()
    with pytest.raises(RuntimeError) as err:
        bpy.ops.voice2face.import_style_preset(filepath=str(path))
    assert "alien.json" in str(err.value) and "0000deadbeef0000" in str(err.value)
    assert model_fingerprint(cached_bundle()) in str(err.value)
    assert state() == before
    scene.voice2face.style_name = _store("alien", np.zeros(16), fp="0000deadbeef0000")
    before = state()
    with pytest.raises(RuntimeError, match="another model"):
        with _ctx(head):
            bpy.ops.voice2face.generate_lipsync()
    assert state() == before


def test_blend_and_intensity_change_the_curves_as_specified(scene, wavs):
    from voice2face.weights_io.bundle import cached_bundle
    head = add_head()
    add_strip(scene, wavs[1], "line")
    s = scene.voice2face
    model = cached_bundle()
    z2 = np.random.default_rng(5).normal(0, 0.8, 16).astype(np.float32)
    _store("other", z2)

    def run(**kw):
        for k, v in kw.items():
            setattr(s, k, v)
        with _ctx(head):
            assert bpy.ops.voice2face.generate_lipsync() == {"FINISHED"}
        return face_values(head)

    s.style_preset, s.style_blend_with = "neutral", "other"
    first = run(style_blend=0.0, intensity=1.0)
    second = run(style_blend=1.0)
    s.style_preset = "other"
    alone = run(style_blend=0.0)
    assert np.array_equal(second, alone)
    s.style_preset = "neutral"
    half = run(style_blend=0.5)
    audio = load_audio(wavs[1])
    want = generate(model, audio, 0.5 * model.presets["neutral"] + 0.5 * z2).face
    assert np.abs(half - want[:len(half)]).max() < 1e-4
    assert np.abs(half - first).max() > 1e-3 and np.abs(first - second).max() > 1e-3
    assert np.all(run(style_blend=0.0, intensity=0.0) == 0.0)  # rest
    assert np.allclose(run(intensity=0.5), 0.5 * first, atol=1e-6)
    assert np.allclose(run(intensity=2.0), np.clip(2 * first, 0, 1), atol=1e-6)


def test_presets_are_listed_renamed_deleted_and_saved_in_the_blend(scene, tmp_path):
    s = scene.voice2face
    bundled = wpresets.available_presets()
    assert "neutral" in bundled
    name = _store("neutral", np.ones(16))  # a bundled name is taken
    assert name == "neutral.001"
    from voice2face.operators.settings import preset_names
    assert preset_names(s) == bundled + ["neutral.001"]
    s.style_preset = "neutral.001"
    s.scene_presets[0].name = "warm"  # rename (as the UI list does): the selection follows
    assert s.style_name == "warm" and s.style_preset == "warm"
    s.scene_presets[0].name = bundled[0]
    assert s.scene_presets[0].name == f"{bundled[0]}.001"
    s.scene_presets[0].name = "warm"
    blend = tmp_path / "styles.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    bpy.ops.wm.read_factory_settings(use_empty=True)
    bpy.ops.wm.open_mainfile(filepath=str(blend))
    s = bpy.context.scene.voice2face
    assert [p.name for p in s.scene_presets] == ["warm"] and [f.value for f in s.scene_presets[0].z] == [1.0] * 16
    assert s.style_preset == "warm"
    assert bpy.ops.voice2face.apply_style_preset(name=bundled[-1]) == {"FINISHED"}
    assert s.style_preset == bundled[-1]
    assert bpy.ops.voice2face.remove_style_preset() == {"FINISHED"}
    assert len(s.scene_presets) == 0


class _FakeLayout:
    """Records what a panel draws and checks every property and operator it names exists."""

    def __init__(self, seen):
        self.seen = seen

    def __getattr__(self, name):
        if name in ("row", "column", "box", "grid_flow", "split"):
            return lambda *a, **k: _FakeLayout(self.seen)
        if name in ("label", "separator", "progress"):
            return lambda *a, **k: None
        raise AttributeError(name)

    def prop(self, data, name, **kw):
        assert name in data.bl_rna.properties, f"{data} has no property {name}"
        self.seen.append(name)

    def prop_search(self, data, name, search_data, search_name, **kw):
        assert name in data.bl_rna.properties and search_name in search_data.bl_rna.properties
        self.seen.append(name)

    def template_list(self, list_type, list_id, data, name, active_data, active_name, **kw):
        assert hasattr(bpy.types, list_type), list_type
        assert name in data.bl_rna.properties and active_name in active_data.bl_rna.properties
        self.seen.append(list_type)

    def operator(self, idname, **kw):
        mod, op = idname.split(".")
        assert hasattr(getattr(bpy.ops, mod), op) and getattr(getattr(bpy.ops, mod), op).idname(), idname
        self.seen.append(idname)

        class _Props:
            pass
        return _Props()


def test_style_panels_draw_the_lists_sliders_and_buttons(scene, wavs):
    head = add_head()
    generate_line(head, scene, wavs[0], "refs")
    with _ctx(head):
        bpy.ops.voice2face.add_reference()
    _store("mine", np.zeros(16))
    seen = []
    for panel in (bpy.types.VOICE2FACE_PT_style, bpy.types.VOICE2FACE_PT_references):
        fake = type("P", (), {"layout": _FakeLayout(seen)})()
        panel.draw(fake, bpy.context)
    for want in ("style_preset", "style_blend_with", "style_blend", "intensity", "VOICE2FACE_UL_style_presets",
                 "VOICE2FACE_UL_references", "voice2face.add_reference", "voice2face.optimize_style",
                 "voice2face.import_style_preset", "voice2face.export_style_preset",
                 "voice2face.remove_style_preset", "voice2face.apply_style_preset", "frame_start", "strip"):
        assert want in seen, want
    item_layout = _FakeLayout(seen)
    bpy.types.VOICE2FACE_UL_references.draw_item(None, bpy.context, item_layout, None,
                                                 scene.voice2face.references[0], 0, None, "", 0)
    bpy.types.VOICE2FACE_UL_style_presets.draw_item(None, bpy.context, item_layout, None,
                                                    scene.voice2face.scene_presets[0], 0, None, "", 0)


def test_rig_correction_fit_recovers_gain_and_offset():
    rng = np.random.default_rng(0)
    gen = rng.uniform(0, 0.6, (300, 3)).astype(np.float32)
    target = np.clip(gen * np.array([1.0, 1.4, 1.0]) + np.array([0.3, 0.0, 0.0]), 0, 1)
    c = latent.fit_rig_correction([gen[:100], gen[100:]], [target[:100], target[100:]], np.array([True, True, False]))
    assert abs(c.bias[0] - 0.3) < 0.03 and abs(c.gain[1] - 1.4) < 0.1 and c.gain[2] == 1.0 and c.bias[2] == 0.0
    assert np.abs(c.apply(gen) - target)[:, :2].max() < 0.05
    mid = latent.blend_corrections(c, None, 0.5, 3)
    assert np.allclose(mid.bias, c.bias / 2) and np.allclose(mid.gain, (c.gain + 1) / 2)


def _modal_run(head, steps, events):
    """Drive Optimize Style's UI path (invoke, then modal per event) as Blender's event loop would:
    the operator's own methods on a stand-in instance, with a window manager that records."""
    from types import SimpleNamespace

    from blender_helpers import FakeWindowManager
    from voice2face.operators.style import VOICE2FACE_OT_optimize_style as Op
    wm, status = FakeWindowManager(), []

    class Context:  # the real context, with the window-only parts a UI would have
        window, window_manager, screen = object(), wm, SimpleNamespace(areas=[])
        workspace = SimpleNamespace(status_text_set=status.append)

        def __getattr__(self, name):
            return getattr(bpy.context, name)

    class Driver:
        name, _timer, _optimizer = "modal_style", None, None
        reports = []
        _prepare, _finish, _end_modal, modal, invoke = Op._prepare, Op._finish, Op._end_modal, Op.modal, Op.invoke
        _log = staticmethod(Op._log)

        def report(self, kind, msg):
            self.reports.append((kind, msg))

    op, ctx = Driver(), Context()
    op.steps = steps
    background = bpy.app.background
    with _ctx(head):
        from unittest import mock
        with mock.patch.object(bpy, "app", SimpleNamespace(background=False)):
            results = [op.invoke(ctx, SimpleNamespace(type="LEFTMOUSE"))]
        assert background  # only the operator's check was faked
        for kind in events:
            results.append(op.modal(ctx, SimpleNamespace(type=kind)))
            if results[-1] != {"RUNNING_MODAL"} and results[-1] != {"PASS_THROUGH"}:
                break
    return results, wm.calls, status, op


def test_optimize_style_in_the_ui_shows_progress_and_esc_cancels_without_a_preset(scene, wavs):
    head = add_head()
    generate_line(head, scene, wavs[0], "refs")
    scene.frame_current = 10
    with _ctx(head):
        bpy.ops.voice2face.add_reference()
    s = scene.voice2face
    before = state()
    results, calls, status, op = _modal_run(head, 400, ["TIMER", "MOUSEMOVE", "TIMER", "ESC"])
    assert results[0] == {"RUNNING_MODAL"} and results[2] == {"PASS_THROUGH"} and results[-1] == {"CANCELLED"}
    progress = [c[1] for c in calls if isinstance(c, tuple) and c[0] == "progress"]
    assert len(progress) == 2 and 0 < progress[0] < progress[1] < 400  # two ticks, each a few steps
    assert any("Esc to cancel" in (t or "") for t in status) and status[-1] is None  # status bar cleared
    assert calls[-2:] == ["timer_remove", "progress_end"] and s.optimize_progress == -1.0
    assert "modal_style" not in s.scene_presets and state() == before  # no preset, nothing changed
    assert op.reports[-1][0] == {"WARNING"} and "cancelled" in op.reports[-1][1]
    results, calls, status, op = _modal_run(head, 30, ["TIMER"] * 200)
    assert results[-1] == {"FINISHED"} and "modal_style" in s.scene_presets  # run to the end: saved
    assert [c for c in calls if c == "timer_remove"] == ["timer_remove"]
