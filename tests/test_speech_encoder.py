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
