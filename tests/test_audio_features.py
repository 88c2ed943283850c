"""Audio decoding and speech features against answers known by construction."""
import time

import numpy as np
import pytest
import soundfile as sf
from voice2face.core.runtime import audio, features
from voice2face.core.runtime.audio import SAMPLE_RATE, AudioError
from voice2face.core.runtime.features import CONTEXT, HOP, N_FEATURES, WINDOW_BINS


def tone(freq=1000.0, seconds=1.0, rate=SAMPLE_RATE, amp=0.5, channels=1):
    t = np.arange(int(round(seconds * rate))) / rate
    x = (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)
    return np.stack([x] * channels, axis=1) if channels > 1 else x


def speechlike(seconds=1.0, seed=0):
    """Noise with a syllable-rate envelope: loud and quiet bins, all finite."""
    rng = np.random.default_rng(seed)
    n = int(seconds * SAMPLE_RATE)
    env = 0.5 + 0.5 * np.sin(2 * np.pi * 4 * np.arange(n) / SAMPLE_RATE)
    return (0.3 * env * rng.standard_normal(n)).astype(np.float32)


# --- audio -----------------------------------------------------------------------------------

@pytest.mark.parametrize("rate,channels,seconds", [(44100, 2, 1.0), (8000, 1, 1.5), (16000, 1, 0.75)])
def test_load_resamples_to_16k_mono(tmp_path, rate, channels, seconds):
    path = tmp_path / "line.wav"
    sf.write(path, tone(seconds=seconds, rate=rate, channels=channels), rate)
    x = audio.load_audio(path)
    assert x.dtype == np.float32 and x.ndim == 1
    assert abs(len(x) - seconds * SAMPLE_RATE) <= 1
    assert 0.45 < np.abs(x).max() <= 0.55  # loudness kept, not normalized


def test_flac_and_bytes_decode_alike(tmp_path):
    path = tmp_path / "line.flac"
    sf.write(path, tone(rate=22050), 22050)
    from_file = audio.load_audio(path)
    from_bytes = audio.decode_bytes(path.read_bytes(), "packed sound line.flac")
    np.testing.assert_allclose(from_file, from_bytes, atol=1e-6)


def test_dc_removed_and_clipped():
    x = audio.from_samples(np.concatenate([tone(amp=1.5), tone(amp=1.5)]) + 0.2, SAMPLE_RATE)
    assert abs(float(x.mean())) < 1e-2
    assert np.abs(x).max() <= 1.0


def test_missing_file_names_it(tmp_path):
    path = tmp_path / "nope.wav"
    with pytest.raises(AudioError, match="does not exist") as err:
        audio.load_audio(path)
    assert str(path) in str(err.value)


def test_folder_and_empty_file_named(tmp_path):
    with pytest.raises(AudioError, match="folder"):
        audio.load_audio(tmp_path)
    empty = tmp_path / "empty.wav"
    empty.touch()
    with pytest.raises(AudioError, match="empty") as err:
        audio.load_audio(empty)
    assert str(empty) in str(err.value)


def test_corrupt_file_names_it(tmp_path):
    path = tmp_path / "garbage.wav"
    path.write_bytes(np.random.default_rng(0).bytes(4000))
    with pytest.raises(AudioError, match="corrupt") as err:
        audio.load_audio(path)
    assert str(path) in str(err.value)


def test_corrupt_bytes_name_the_source():
    with pytest.raises(AudioError, match="packed sound x.wav"):
        audio.decode_bytes(b"not audio at all" * 100, "packed sound x.wav")


def test_silence_rejected():
    with pytest.raises(AudioError, match="silence"):
        audio.from_samples(np.zeros(SAMPLE_RATE, np.float32), SAMPLE_RATE, "quiet.wav")
    with pytest.raises(AudioError, match="silence"):  # a DC offset is still silence
        audio.from_samples(np.full(SAMPLE_RATE, 0.3, np.float32), SAMPLE_RATE)


def test_too_short_rejected_with_duration():
    with pytest.raises(AudioError, match=r"is 0\.10 s long; Voice2Face needs at least 0\.2 s"):
        audio.from_samples(tone(seconds=0.1), SAMPLE_RATE)


def test_too_long_rejected_before_decoding(tmp_path):
    path = tmp_path / "long.wav"
    sf.write(path, tone(seconds=3.0, rate=8000), 8000)
    with pytest.raises(AudioError, match="batch tool"):
        audio.load_audio(path, max_seconds=2.0)


def test_empty_and_nonfinite_rejected():
    with pytest.raises(AudioError, match="no audio samples"):
        audio.from_samples(np.zeros(0, np.float32), SAMPLE_RATE)
    with pytest.raises(AudioError, match="empty"):
        audio.decode_bytes(b"", "packed")  # an empty packed file
    bad = tone()
    bad[100] = np.nan
    with pytest.raises(AudioError, match="NaN"):
        audio.from_samples(bad, SAMPLE_RATE)


def test_errors_are_value_errors():
    assert issubclass(AudioError, ValueError)


@pytest.fixture
def aud_module():
    """Blender's decoder, importable once bpy is loaded."""
    pytest.importorskip("bpy")
    return pytest.importorskip("aud")


def test_aac_decodes_through_aud_at_soundfile_loudness(tmp_path, aud_module):
    wav, aac = tmp_path / "line.wav", tmp_path / "line.aac"
    sf.write(wav, tone(seconds=1.0, rate=44100, channels=2), 44100, subtype="FLOAT")
    aud_module.Sound(str(wav)).write(
        str(aac), 44100, 2, aud_module.FORMAT_FLOAT32, aud_module.CONTAINER_AAC, aud_module.CODEC_AAC, 128000, 1024
    )
    with pytest.raises(sf.SoundFileError):
        sf.info(aac)  # so this really is the fallback path
    x = audio.load_audio(aac)
    assert abs(len(x) / SAMPLE_RATE - 1.0) < 0.1  # AAC adds codec priming
    assert np.abs(x).max() == pytest.approx(np.abs(audio.load_audio(wav)).max(), rel=0.1)
    np.testing.assert_allclose(audio.decode_bytes(aac.read_bytes(), "packed sound line.aac"), x, atol=1e-6)


def test_corrupt_file_with_aud_raises_instead_of_aborting(tmp_path, aud_module):
    path = tmp_path / "garbage.m4a"
    path.write_bytes(np.random.default_rng(1).bytes(4000))
    with pytest.raises(AudioError, match="corrupt") as err:
        audio.load_audio(path)
    assert str(path) in str(err.value)


# --- features --------------------------------------------------------------------------------

def test_bin_layout_and_finite():
    x = speechlike(1.0)
    f = features.bin_features(x)
    assert f.shape == (1 + len(x) // HOP, N_FEATURES) and f.dtype == np.float32
    assert np.isfinite(f).all()
    assert np.isfinite(features.bin_features(np.zeros(SAMPLE_RATE, np.float32))).all()


def test_sine_ssc_sits_on_the_sine():
    _, _, centres = features._filterbank()
    band = int(np.argmin(np.abs(centres - 1000.0)))  # the band around 1 kHz
    ssc = features.bin_features(tone(1000.0))[20:-20, features.N_MFCC:] * 1000.0  # Hz, away from edges
    mid = np.median(ssc, axis=0)
    assert abs(mid[band] - 1000.0) < 20.0
    below, above = mid[band - 1], mid[band + 1]
    assert centres[band - 1] < below <= 1000.0 + 1  # neighbours are pulled toward 1 kHz
    assert 1000.0 - 1 <= above < centres[band + 1]


def test_silent_bands_sit_at_their_centres():
    _, _, centres = features._filterbank()
    ssc = features.bin_features(np.zeros(4000, np.float32))[:, features.N_MFCC:]
    np.testing.assert_allclose(ssc, np.broadcast_to(centres / 1000.0, ssc.shape), rtol=1e-5)


def test_loudness_moves_c0():
    noise = np.random.default_rng(0).standard_normal(SAMPLE_RATE).astype(np.float32)
    quiet = features.bin_features(0.03 * noise)[5:-5, 0].mean()
    loud = features.bin_features(0.3 * noise)[5:-5, 0].mean()
    assert loud - quiet == pytest.approx(20.0 * np.sqrt(features.N_MELS), rel=0.01)  # +20 dB in every band


@pytest.mark.parametrize("seconds,frames", [(1.0, 30), (1.01, 31), (0.2, 6), (0.5, 15), (2.0 / 30 + 1e-4, 3)])
def test_frame_count(seconds, frames):
    assert features.frame_count(int(round(seconds * SAMPLE_RATE))) == frames


def test_frame_count_at_least_one():
    assert features.frame_count(0) == 1


def test_bin_index_of_frames():
    bins = features.bin_index_of_frames(7)
    # frame t at t/30 s, bin i at 8 ms * i; frame 3 (100 ms) is halfway between bins 12 and 13
    np.testing.assert_array_equal(bins, [0, 4, 8, 13, 17, 21, 25])


def test_padded_features_match_unpadded_inside():
    x = speechlike(0.77)
    padded, offset = features.padded_bin_features(x)
    plain = features.bin_features(x)
    np.testing.assert_allclose(padded[offset:offset + len(plain)], plain, rtol=1e-4, atol=1e-3)
    silence = features.bin_features(np.zeros(4 * WINDOW_BINS * HOP, np.float32))[WINDOW_BINS]
    np.testing.assert_allclose(padded[0], silence, atol=1e-4)
    np.testing.assert_allclose(padded[-1], silence, atol=1e-4)


@pytest.mark.parametrize("seconds", [0.2, 0.77, 1.0, 1.01, 3.333])
def test_window_indices_cover_exactly_the_padded_bins(seconds):
    x = speechlike(seconds)
    padded, offset = features.padded_bin_features(x)
    n_frames = features.frame_count(len(x))
    idx = features.window_indices(n_frames, offset)
    assert idx.shape == (n_frames + CONTEXT - 1, WINDOW_BINS)
    assert idx.min() == 0 and idx.max() == len(padded) - 1
    assert np.all(np.diff(idx, axis=1) == 1)


def test_window_of_frame_zero_is_centred_on_audio_start():
    _, offset = features.padded_bin_features(speechlike(0.5))
    idx = features.window_indices(15, offset)
    frame0 = idx[CONTEXT - 1]
    assert frame0[WINDOW_BINS // 2] == offset  # bin 0 of the audio sits at the window's centre
    assert frame0[0] == offset - WINDOW_BINS // 2


def test_windows_step_one_frame_of_bins():
    idx = features.window_indices(300, features.padding_offset())
    steps = np.diff(idx[:, WINDOW_BINS // 2])
    assert set(steps.tolist()) <= {4, 5}
    # 1/30 s per frame over 8 ms per bin = 4.1667 bins per frame
    assert steps.mean() == pytest.approx(SAMPLE_RATE / features.FPS / HOP, abs=0.01)


def test_gathered_windows_start_in_silence():
    x = speechlike(0.5)
    padded, offset = features.padded_bin_features(x)
    n_frames = features.frame_count(len(x))
    windows = padded[features.window_indices(n_frames, offset)]
    assert windows.shape == (n_frames + CONTEXT - 1, WINDOW_BINS, N_FEATURES)
    # frame -2's window spans audio bins -40..23; bins up to -3 cannot hear the audio (n_fft/2 = 2 bins)
    silent = windows[0][: offset - 2, 0]
    assert np.ptp(silent) == 0.0 and windows[0][offset + 2, 0] > silent[0] + 100


def test_stats_fit_apply_roundtrip():
    arrays = [features.bin_features(speechlike(s, seed=i)) for i, s in enumerate([0.5, 1.0, 0.3])]
    stats = features.FeatureStats.fit(arrays)
    z = stats.apply(np.concatenate(arrays))
    np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=1e-3)
    np.testing.assert_allclose(z.std(axis=0), 1.0, atol=1e-3)


def test_constant_feature_does_not_divide_by_zero():
    stats = features.FeatureStats.fit([np.ones((10, N_FEATURES), np.float32)])
    assert np.isfinite(stats.apply(np.ones((2, N_FEATURES), np.float32))).all()


def test_normalize_utterance_ignores_silence():
    plain = features.bin_features(speechlike(1.0))
    silence = features.bin_features(np.zeros(WINDOW_BINS * HOP, np.float32))
    padded = np.concatenate([silence, plain, silence])
    assert not features.speech_bins(padded)[: len(silence)].any()
    normalized = features.normalize_utterance(plain)
    np.testing.assert_allclose(normalized[features.speech_bins(plain)].mean(axis=0), 0.0, atol=1e-3)
    np.testing.assert_allclose(
        features.normalize_utterance(padded)[len(silence):-len(silence)], normalized, atol=1e-4
    )


def test_sixty_seconds_is_fast():
    x = speechlike(60.0)
    features.bin_features(x[:SAMPLE_RATE])  # librosa's first-call setup is not what is measured
    start = time.perf_counter()
    f = features.bin_features(x)
    assert time.perf_counter() - start < 1.0
    assert f.shape[0] == 1 + len(x) // HOP
