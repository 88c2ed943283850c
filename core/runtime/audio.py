"""Decode speech into the one format the rest of Voice2Face reads: float32 mono at 16 kHz.

Loudness is deliberately left alone (it drives how far the jaw opens); the signal is only
made mono, resampled, DC-free and clipped to [-1, 1]. Every way in (file, packed bytes,
samples in memory) runs the same `validate`, so errors read the same wherever they start.
"""
from __future__ import annotations

import io
import os
import tempfile

import numpy as np
import soundfile as sf

SAMPLE_RATE = 16000
MIN_SECONDS = 0.2
MAX_SECONDS = 30 * 60.0
SILENCE_PEAK = 10 ** (-60 / 20)  # -60 dBFS: below this there is nothing to lip-sync
MAX_PEAK = 1000.0  # +60 dBFS: float files may clip past ±1 (and are clipped), but not by this much


POWER_BLOCK = 6000  # windows squared in float64 at a time: 6000 x 20 ms windows is 15 MB


def window_power(samples: np.ndarray, win: int) -> np.ndarray:
    """Mean power of each whole window of `win` samples, in float64 a block of windows at a time: an hour's
    samples in float64 would be half a GB."""
    x = np.asarray(samples)
    n = len(x) // win
    p = np.empty(n, np.float64)
    for lo in range(0, n, POWER_BLOCK):
        hi = min(n, lo + POWER_BLOCK)
        p[lo:hi] = np.mean(x[lo * win:hi * win].astype(np.float64).reshape(hi - lo, win) ** 2, axis=1)
    return p


def speech_power(power: np.ndarray) -> float:
    """Mean of the window powers within 35 dB of the loudest, so a line's pauses do not count as quiet speech."""
    return float(np.mean(power[power >= power.max() * 10 ** (-35 / 10)]) + 1e-20)


def active_power(samples: np.ndarray, sr: int = SAMPLE_RATE, win_s: float = 0.02) -> float:
    """Mean power of the speech-active part: `speech_power` of the windows of `win_s`."""
    p = window_power(samples, max(1, int(win_s * sr)))
    if not len(p):
        return float(np.mean(np.asarray(samples, np.float64) ** 2) + 1e-20)
    return speech_power(p)


class AudioError(ValueError):
    """Audio that Voice2Face cannot use; the message names the source and what to do."""


def load_audio(path: str | os.PathLike, max_seconds: float = MAX_SECONDS) -> np.ndarray:
    """Decode a sound file to float32 mono 16 kHz, via soundfile or, inside Blender, `aud`."""
    source = os.fspath(path)
    if os.path.isdir(source):
        raise AudioError(f"'{source}' is a folder, not a sound file. Choose the sound file itself.")
    if not os.path.isfile(source):
        raise AudioError(f"Audio file '{source}' does not exist. Check the path or re-link the sound.")
    if os.path.getsize(source) == 0:
        raise AudioError(f"Audio file '{source}' is empty (0 bytes). Re-export or re-link the sound.")
    try:
        samples, rate = _read_soundfile(source, max_seconds)
    except sf.SoundFileError as err:
        samples, rate = _read_with_aud(source, source, max_seconds, err)
    return _normalize(samples, rate, source, max_seconds)


def decode_bytes(data: bytes, source: str = "packed sound", max_seconds: float = MAX_SECONDS) -> np.ndarray:
    """Decode an encoded file held in memory (a packed sound) to float32 mono 16 kHz."""
    if not data:
        raise AudioError(f"'{source}' is empty. Re-pack or re-link the sound.")
    try:
        samples, rate = _read_soundfile(io.BytesIO(data), max_seconds, source)
    except sf.SoundFileError as err:
        samples, rate = _read_bytes_with_aud(data, source, max_seconds, err)
    return _normalize(samples, rate, source, max_seconds)


def from_samples(
    samples: np.ndarray, rate: int, source: str = "audio samples", max_seconds: float = MAX_SECONDS
) -> np.ndarray:
    """Normalize samples already in memory, shaped (n,) or (n, channels), to float32 mono 16 kHz."""
    if rate <= 0:
        raise AudioError(f"'{source}' has sample rate {rate}; it must be positive.")
    return _normalize(np.asarray(samples), int(rate), source, max_seconds)


def validate(
    samples: np.ndarray, source: str, rate: int = SAMPLE_RATE, max_seconds: float = MAX_SECONDS
) -> None:
    """Raise AudioError unless mono `samples` are finite speech of usable length and level."""
    if samples.size == 0:
        raise AudioError(f"'{source}' contains no audio samples. Choose a sound with speech in it.")
    if not np.all(np.isfinite(samples)):
        raise AudioError(f"'{source}' contains NaN or infinite samples; the file is damaged. Re-export it.")
    _check_duration(samples.shape[0] / rate, source, max_seconds)
    lo, hi = float(samples.min()), float(samples.max())
    if max(hi, -lo) > MAX_PEAK:
        raise AudioError(f"'{source}' holds samples of magnitude {max(hi, -lo):.3g}, where speech is within ±1; "
                         "the file is damaged. Re-export it.")
    mean = float(samples.mean(dtype=np.float64))
    peak = max(hi - mean, mean - lo)  # max |x - mean| without a copy of x
    if peak < SILENCE_PEAK:
        raise AudioError(
            f"'{source}' contains only silence (peak {_dbfs(peak)} dBFS). "
            "Check that the right sound is chosen and that it is not muted."
        )


def _check_duration(seconds: float, source: str, max_seconds: float) -> None:
    """Length limits, also used before decoding a long file in full."""
    if seconds < MIN_SECONDS:
        raise AudioError(
            f"'{source}' is {seconds:.2f} s long; Voice2Face needs at least {MIN_SECONDS} s of speech."
        )
    if seconds > max_seconds:
        raise AudioError(
            f"'{source}' is {seconds / 60:.1f} minutes long; the limit is {max_seconds / 60:.0f} minutes. "
            "Split the line into shorter clips or use the batch tool."
        )


def _dbfs(peak: float) -> str:
    return "-inf" if peak <= 0 else f"{20 * np.log10(peak):.0f}"


def _read_soundfile(file, max_seconds: float, source: str | None = None) -> tuple[np.ndarray, int]:
    """Read with soundfile, refusing over-long audio before decoding all of it."""
    with sf.SoundFile(file) as f:
        if f.frames > 0:
            _check_duration(f.frames / f.samplerate, source or os.fspath(file), max_seconds)
        return f.read(dtype="float32", always_2d=True), f.samplerate


def _read_with_aud(path: str, source: str, max_seconds: float, cause: Exception) -> tuple[np.ndarray, int]:
    """Fall back on Blender's decoder (ffmpeg: aac, mp4, mkv, ...) when running inside Blender.

    Channels are read as they are and averaged by `_normalize`: aud's own `rechannel(1)` sums
    stereo, which would make the same line twice as loud as from soundfile.
    """
    try:
        import aud
    except ImportError:
        raise AudioError(
            f"Cannot read '{source}': {_reason(cause)} It is corrupt or in a format only Blender decodes; "
            "convert it to WAV or FLAC, or run inside Blender."
        ) from cause
    sound = aud.Sound(path)
    try:
        rate, _ = sound.specs  # probe first: data() on an unreadable file aborts the whole process
        length = sound.length
    except aud.error as err:
        raise AudioError(f"Cannot read '{source}': it is corrupt or not audio ({err}). Re-export it.") from err
    if length > 0:
        _check_duration(length / rate, source, max_seconds)
    return np.asarray(sound.data(), dtype=np.float32), int(rate)


def _reason(err: Exception) -> str:
    """libsndfile's own words ("Format not recognised."), without the path it repeats."""
    return getattr(err, "error_string", None) or str(err)


def _read_bytes_with_aud(data: bytes, source: str, max_seconds: float, cause: Exception) -> tuple[np.ndarray, int]:
    """`aud` only decodes files, so packed bytes soundfile rejects go through a temporary one."""
    fd, tmp = tempfile.mkstemp(prefix="v2f-packed-")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        return _read_with_aud(tmp, source, max_seconds, cause)
    finally:
        os.remove(tmp)


def resample(mono: np.ndarray, rate: int) -> np.ndarray:
    """float32 mono at `rate` -> SAMPLE_RATE with libsoxr's high quality filter, ceil(n * ratio) samples.

    This is librosa.resample(res_type="soxr_hq") without importing librosa (seconds of numba and scipy
    start-up in a fresh Blender): the same soxr call and the same length fix."""
    import soxr  # small; only needed for audio not at 16 kHz
    out = soxr.resample(mono, rate, SAMPLE_RATE, quality="soxr_hq").astype(np.float32, copy=False)
    n = int(np.ceil(len(mono) * SAMPLE_RATE / rate))
    return out[:n] if len(out) >= n else np.pad(out, (0, n - len(out)))


def _normalize(samples: np.ndarray, rate: int, source: str, max_seconds: float) -> np.ndarray:
    """Mono (mean of channels), validated, 16 kHz, DC removed, clipped."""
    mono = samples.astype(np.float32, copy=False)
    if mono.ndim == 2:
        mono = mono[:, 0] if mono.shape[1] == 1 else mono.mean(axis=1)  # a mono file: no copy
    elif mono.ndim != 1:
        raise AudioError(f"'{source}' has shape {samples.shape}; expected (samples,) or (samples, channels).")
    validate(mono, source, rate, max_seconds)
    if rate != SAMPLE_RATE:
        mono = resample(mono, rate)
    mono = mono - np.float32(mono.mean(dtype=np.float64))
    return np.clip(mono, -1.0, 1.0, out=mono).astype(np.float32, copy=False)  # in place: hour-long lines
