"""The speech encoder's front end: Whisper's own log-mel, windows that tile any length, frames on the 20 ms grid."""
import numpy as np
import pytest
from voice2face.core.runtime import features, speech_encoder
from voice2face.core.runtime.audio import SAMPLE_RATE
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


@pytest.mark.parametrize("n_mel", [40, 2999, 3000, 3001, 5800, 9000, 12345])
def test_windows_tile_the_audio_once(n_mel):
    wins = speech_encoder._windows(n_mel)
    kept = np.concatenate([np.arange(a, b) for _, _, a, b in wins])
    assert np.array_equal(kept, np.arange(n_mel))
    for start, length, keep_from, keep_to in wins:
        assert length <= speech_encoder.MAX_WINDOW and start >= 0
        assert start <= keep_from and keep_to <= start + length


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


def test_long_audio_goes_in_several_windows_with_the_same_grid():
    x = np.concatenate([_speechlike(20.0, seed=s) for s in range(3)])  # 60 s: three windows
    frames = speech_encoder.encode(x)
    assert frames.shape[0] == 2 * speech_encoder.lead_frames() + len(x) // speech_encoder.HOP
    assert np.isfinite(frames).all() and np.abs(frames[-100:]).sum() > 0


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
    assert len(threads) == 1
    threads[0].join(60)
    loaded = [m for k, m in bundle._cache.items() if k[0] == str(folder.resolve())]
    assert len(loaded) == 1 and bundle.cached_bundle(folder) is loaded[0]
