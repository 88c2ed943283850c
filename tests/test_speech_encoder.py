"""The speech encoder's front end: Whisper's own log-mel, windows that tile any length, frames on the 20 ms grid."""
import numpy as np
import pytest
from voice2face.core.runtime import features, speech_encoder
from voice2face.core.runtime.audio import SAMPLE_RATE, active_power, window_power
from voice2face.core.runtime.inference import raw_speech_inputs
from voice2face.core.runtime.models import encoder_config


def _speechlike(seconds: float, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * SAMPLE_RATE)) / SAMPLE_RATE
    envelope = 0.5 + 0.5 * np.sin(2 * np.pi * 3.0 * t)
    return (0.1 * envelope * (np.sin(2 * np.pi * 180 * t) + 0.3 * rng.normal(size=len(t)))).astype(np.float32)


def test_log_mel_is_whispers():
    from faster_whisper.feature_extractor import FeatureExtractor
    x = _speechlike(2.3)
    ours = speech_encoder.log_mel(x)
    theirs = FeatureExtractor(feature_size=speech_encoder.N_MELS)(x, padding=0)
    assert ours.shape == theirs.shape
    np.testing.assert_allclose(ours, theirs, atol=2e-5)


@pytest.mark.parametrize("seconds", [0.01, 5.0, 9.36, 9.4, 14.0, 31.7, 63.3])
def test_pieces_tile_the_audio_once_on_the_20_ms_grid(seconds):
    x = _speechlike(seconds)
    cut = speech_encoder.pieces(x)
    assert cut[0][0] == 0 and cut[-1][1] == len(x)
    assert all(b == c for (_, b), (c, _) in zip(cut, cut[1:]))
    for a, b in cut:
        assert b - a <= speech_encoder.max_piece() and a % speech_encoder.HOP == 0
    if len(x) > speech_encoder.max_piece():
        assert all(b - a >= speech_encoder.MIN_PIECE_S * SAMPLE_RATE for a, b in cut[:-1])


def test_long_audio_is_cut_in_its_pause():
    pause = np.zeros(int(0.8 * SAMPLE_RATE), np.float32)
    x = np.concatenate([_speechlike(6.2, seed=1), pause, _speechlike(7.0, seed=2)])
    (_, cut), _ = speech_encoder.pieces(x)
    assert 6.2 * SAMPLE_RATE < cut < 7.0 * SAMPLE_RATE


def test_encoded_frames_cover_every_frames_window():
    x = _speechlike(1.7)
    frames = speech_encoder.encode(x)
    assert frames.shape == (2 * speech_encoder.lead_frames() + len(x) // speech_encoder.HOP, 512)
    assert np.isfinite(frames).all()
    cfg = encoder_config(3, "whisper-base", 512)
    feats, windows = raw_speech_inputs(x, cfg, frames)
    assert windows.shape == (features.frame_count(len(x)) + features.CONTEXT - 1, 16)
    assert windows.min() >= 0 and windows.max() < len(feats)
    # frame t's window is centred on the encoder frame at t / 30 s (20 ms apart, after the silence lead)
    centre = windows[features.CONTEXT - 1:, 8]
    t = np.arange(len(centre)) / features.FPS
    assert np.abs((centre - speech_encoder.lead_frames()) * 0.02 - t).max() <= 0.01 + 1e-9


def test_long_audio_is_its_pieces_encoded_alone_on_one_grid():
    x = np.concatenate([_speechlike(20.0, seed=s) for s in range(3)])  # 60 s: seven pieces or more
    heard = []
    frames = speech_encoder.encode(x, on_window=lambda done, total: heard.append((done, total)))
    lead = speech_encoder.lead_frames()
    assert frames.shape[0] == 2 * lead + len(x) // speech_encoder.HOP
    cut = speech_encoder.pieces(x)
    assert heard == [(i + 1, len(cut)) for i in range(len(cut))] and len(cut) > 6
    for k in (0, 3, len(cut) - 1):
        a, b = cut[k]
        alone = speech_encoder.encode(x[a:b])
        lo, hi = (0 if k == 0 else lead), (len(alone) if k == len(cut) - 1 else lead + (b - a) // speech_encoder.HOP)
        np.testing.assert_array_equal(frames[a // speech_encoder.HOP + lo:a // speech_encoder.HOP + hi], alone[lo:hi])


def test_an_exception_from_the_window_callback_stops_the_line():
    from conftest import make_tiny_model
    from voice2face.core.runtime.lines import line_curves
    from voice2face.core.runtime.style import StyleChoice

    class Stop(Exception):
        pass

    def stop(done, total):
        heard.append(done)
        raise Stop

    heard = []
    model = make_tiny_model("whisper-base")
    with pytest.raises(Stop):
        line_curves(model, _speechlike(25.0), StyleChoice(np.zeros(model.face.cfg.z_dim, np.float32), 1.0, "test"), "none",
                    on_window=stop)
    assert heard == [1]


def test_a_model_hearing_the_encoder_generates_and_keeps_its_encoder_in_the_bundle(tmp_path):
    from conftest import make_tiny_model
    from voice2face.core.runtime.inference import generate, generate_unfolded
    from voice2face.weights_io.bundle import load_bundle, save_bundle

    model = make_tiny_model("whisper-base")
    x = _speechlike(2.0)
    fast, slow = generate(model, x, lip_seals="none"), generate_unfolded(model, x, lip_seals="none")
    assert fast.face.shape == (features.frame_count(len(x)), slow.face.shape[1])
    np.testing.assert_allclose(fast.face, slow.face, atol=1e-4)
    np.testing.assert_allclose(fast.tongue, slow.tongue, atol=1e-4)
    back = load_bundle(save_bundle(model, tmp_path / "bundle"))
    assert back.face.cfg == model.face.cfg and back.face.cfg.front_end == "whisper-base"
    np.testing.assert_array_equal(generate(back, x, lip_seals="none").face, fast.face)


def test_warm_up_loads_the_bundle_once_in_the_background(tmp_path):
    import threading

    from conftest import make_tiny_model
    from voice2face.weights_io import bundle, warm_up

    folder = bundle.save_bundle(make_tiny_model("whisper-base"), tmp_path / "warm")
    warm_up.warm_up(str(folder))
    warm_up.warm_up(str(folder))  # a second draw of the panel starts nothing
    threads = [t for t in threading.enumerate() if t.name == "voice2face-warm-up"]
    assert len(threads) == 2  # the bundle, and beside it the encoder its manifest names
    warm_up.wait()
    assert not any(t.is_alive() for t in threads)
    assert speech_encoder._load_encoder.cache_info().currsize >= 1
    loaded = [m for k, m in bundle._cache.items() if k[0] == str(folder.resolve())]
    assert len(loaded) == 1 and bundle.cached_bundle(folder) is loaded[0]


def test_an_encoder_cut_below_its_last_layer_is_its_file_less_the_upper_layers():
    import struct
    spec = speech_encoder.ENCODERS["whisper-base"]
    blob = speech_encoder.model_file(spec)
    assert speech_encoder.keep_encoder_layers(blob, 6) == blob  # nothing to cut: the same bytes
    cut = speech_encoder.keep_encoder_layers(blob, 3)
    assert b"encoder/layer_2/" in cut and b"encoder/layer_3/" not in cut and b"decoder/layer_5/" in cut
    assert struct.unpack_from("<I", cut, 0)[0] == 6 and len(cut) < len(blob)
    with pytest.raises(RuntimeError, match="binary version"):
        speech_encoder.keep_encoder_layers(struct.pack("<I", 5) + blob[4:], 3)
    x = _speechlike(1.5)
    lower, last = speech_encoder.encode(x, "whisper-base-l3"), speech_encoder.encode(x, "whisper-base")
    assert lower.shape == last.shape and np.abs(lower - last).mean() > 0.1


def _at_level(x: np.ndarray, db: float) -> np.ndarray:
    return (x * np.sqrt(10 ** (db / 10) / active_power(x))).astype(np.float32)


def _gain(x: np.ndarray) -> float:
    """The encoder's level gain for audio x, from its 20 ms window powers as `encode` measures them."""
    return speech_encoder.level_gain(window_power(x, speech_encoder.HOP))


def test_speech_inside_the_level_range_is_heard_as_it_is_and_quieter_at_its_floor():
    x = _speechlike(3.0, seed=3)
    lo, hi = speech_encoder.LEVEL_RANGE_DB
    assert _gain(_at_level(x, lo + 1)) == 1.0 == _gain(_at_level(x, hi - 1))

    def heard_apart(a: float, b: float) -> float:  # mean |difference| of the frames (int8 rounding: about 0.015)
        return float(np.abs(speech_encoder.encode(_at_level(x, a)) - speech_encoder.encode(_at_level(x, b))).mean())
    assert heard_apart(lo - 25, lo) < 0.03 and heard_apart(hi + 6, hi) < 0.03
    assert heard_apart(lo + 10, lo) > 0.1  # inside the range the level is still heard


def test_near_silence_is_not_lifted_into_speech():
    x = _at_level(_speechlike(2.0), -110.0)
    assert _gain(x) == pytest.approx(10 ** (speech_encoder.MAX_LIFT_DB / 20))
