"""Speech features of the paper (sec. 3.3) and the frame/bin bookkeeping around them (sec. 3.1.2).

A *bin* is one 25 ms analysis window, 8 ms (HOP samples) apart: bin i is centred at i * HOP
samples, i.e. i * 8 ms. Each bin holds 13 MFCCs followed by 26 spectral subband centroids
(SSC, in kHz). A *frame* is one 30 fps animation frame: frame t is at time t / 30 s, so frame 0
is the first sample of the audio. The speech window S_t of frame t is the WINDOW_BINS bins
centred on frame t's bin, and the model reads the CONTEXT windows of frames t-2, t-1, t; the
signal is padded with silence so all of them exist even for frame 0.

Input samples are what `core.audio` returns: float32 mono at SAMPLE_RATE.

The STFT, the mel filterbank (Slaney mel scale, librosa's default) and the MFCC's orthonormal DCT-II
are written here in numpy, equal to librosa 0.11's to float32 rounding (tests/test_extension.py compares
them on speech and noise). Why not librosa: importing it pulls scipy.signal, scipy.stats and numba, which
compiles its ufuncs at import: 5-8 s before the first line in a fresh Blender, and ~110 MB of wheels
(librosa, numba, llvmlite, scipy, ...) in the extension zip, for five small functions.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from .audio import SAMPLE_RATE

HOP = 128  # 8 ms
WIN = 400  # 25 ms
N_FFT = 512
N_MFCC = 13
N_SSC = 26
N_MELS = N_SSC  # one 26-band mel filterbank serves MFCC and SSC
N_FEATURES = N_MFCC + N_SSC
WINDOW_BINS = 64
CONTEXT = 3
FPS = 30.0

# Band-power floor: about -90 dB relative to full-scale white noise, so digital silence (the
# padding) looks like a very quiet room, not like an infinitely deep hole.
POWER_FLOOR = 1e-9
SPEECH_RANGE_DB = 35.0  # bins within this of the loudest bin count as speech
MIN_STD = 1e-4

_HALF = WINDOW_BINS // 2


def _hz_to_mel(hz: np.ndarray) -> np.ndarray:
    """Slaney's mel scale (Auditory Toolbox): linear below 1 kHz, logarithmic above."""
    hz = np.asarray(hz, np.float64)
    f_sp, min_log_hz, logstep = 200.0 / 3, 1000.0, math.log(6.4) / 27.0
    mel = hz / f_sp
    log = hz >= min_log_hz
    return np.where(log, min_log_hz / f_sp + np.log(np.maximum(hz, min_log_hz) / min_log_hz) / logstep, mel)


def _mel_to_hz(mel: np.ndarray) -> np.ndarray:
    mel = np.asarray(mel, np.float64)
    f_sp, min_log_hz, logstep = 200.0 / 3, 1000.0, math.log(6.4) / 27.0
    min_log_mel = min_log_hz / f_sp
    return np.where(mel >= min_log_mel, min_log_hz * np.exp(logstep * (mel - min_log_mel)), f_sp * mel)


def mel_triangles(n_fft: int, n_mels: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(n_mels, n_fft//2+1) mel triangles of peak 1, the FFT bin frequencies and the n_mels + 2 band edges in
    Hz: librosa.filters.mel(SAMPLE_RATE, n_fft, n_mels, norm=None) before its float32 rounding, Slaney-mel-spaced
    from 0 Hz to Nyquist. Whisper's log-mel uses them too (area-normalized)."""
    freqs = np.fft.rfftfreq(n_fft, 1.0 / SAMPLE_RATE)
    edges = _mel_to_hz(np.linspace(_hz_to_mel(0.0), _hz_to_mel(SAMPLE_RATE / 2.0), n_mels + 2))
    ramps = np.subtract.outer(edges, freqs)
    fdiff = np.diff(edges)
    bands = np.maximum(0, np.minimum(-ramps[:-2] / fdiff[:-1, None], ramps[2:] / fdiff[1:, None]))
    return bands, freqs, edges


@lru_cache(maxsize=1)
def _filterbank() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mel triangles (peak 1), the FFT bin frequencies in Hz and each band's own centroid in Hz."""
    bands, freqs, _ = mel_triangles(N_FFT, N_MELS)
    bands = bands.astype(np.float32).astype(np.float64)  # built in float32, as librosa builds them
    centres = bands @ freqs / bands.sum(axis=1)
    return bands, freqs, centres


@lru_cache(maxsize=1)
def _window() -> np.ndarray:
    """The periodic Hann window of WIN samples, centred in N_FFT (librosa's stft window)."""
    hann = 0.5 - 0.5 * np.cos(2.0 * np.pi * np.arange(WIN) / WIN)
    left = (N_FFT - WIN) // 2
    return np.pad(hann, (left, N_FFT - WIN - left))


@lru_cache(maxsize=1)
def _window_energy() -> float:
    return float(np.sum(_window() ** 2))


@lru_cache(maxsize=1)
def _dct_matrix() -> np.ndarray:
    """(N_MFCC, N_MELS) orthonormal DCT-II rows: the MFCCs of a log-mel column (scipy's dct, norm='ortho')."""
    n, k = np.arange(N_MELS), np.arange(N_MFCC)[:, None]
    m = np.cos(np.pi * k * (2 * n + 1) / (2 * N_MELS)) * math.sqrt(2.0 / N_MELS)
    m[0] /= math.sqrt(2.0)
    return m


BIN_CHUNK = 8192  # bins (65 s) analysed at once: bounds the STFT's memory on hour-long audio, same result


def _power_spectrum(samples: np.ndarray, first_centre: int, n_bins: int) -> np.ndarray:
    """(N_FFT//2+1, n_bins) power of the bins centred at samples first_centre + i*HOP.

    Samples outside the signal are zeros (the signal is never copied into a padded buffer).
    Scaled so white noise of variance v reads about v per FFT bin. For first_centre = 0 and
    n_bins = 1 + len//HOP this is librosa's center=True STFT with constant padding.
    """
    lo = first_centre - N_FFT // 2
    hi = lo + (n_bins - 1) * HOP + N_FFT
    a, b = max(lo, 0), min(hi, len(samples))
    seg = np.zeros(hi - lo, np.float32)
    if b > a:
        seg[a - lo:b - lo] = samples[a:b]
    frames = np.lib.stride_tricks.sliding_window_view(seg, N_FFT)[::HOP]  # (n_bins, N_FFT), no copy
    spec = np.fft.rfft(frames * _window(), axis=1).astype(np.complex64).T  # librosa's complex64 STFT
    return (np.abs(spec) ** 2).astype(np.float64) / _window_energy()


def _features_of_power(power: np.ndarray) -> np.ndarray:
    bands, freqs, centres = _filterbank()
    band_power = bands @ power
    log_mel = 10.0 * np.log10(np.maximum(band_power, POWER_FLOOR))
    mfcc = _dct_matrix() @ log_mel
    # The floor term pulls a band with no energy to its own centre instead of dividing 0 by 0.
    weighted = bands @ (freqs[:, None] * power) + POWER_FLOOR * centres[:, None]
    ssc_khz = weighted / (band_power + POWER_FLOOR) / 1000.0
    return np.concatenate([mfcc, ssc_khz], axis=0).T.astype(np.float32)


def _bin_features_at(samples: np.ndarray, first_centre: int, n_bins: int, chunk: int | None = None) -> np.ndarray:
    """Features of n_bins bins centred at first_centre + i*HOP, analysed `chunk` bins at a time.

    Every bin only sees its own 25 ms of signal, so chunking gives the same values.
    """
    samples = np.asarray(samples, dtype=np.float32)
    chunk = chunk or BIN_CHUNK
    out = np.empty((n_bins, N_FEATURES), np.float32)
    for lo in range(0, n_bins, chunk):
        m = min(chunk, n_bins - lo)
        out[lo:lo + m] = _features_of_power(_power_spectrum(samples, first_centre + lo * HOP, m))
    return out


def bin_features(samples: np.ndarray, chunk: int | None = None) -> np.ndarray:
    """(1 + len(samples)//HOP, 39) float32: 13 MFCCs then 26 SSCs (kHz) per bin, one STFT for both."""
    return _bin_features_at(samples, 0, 1 + len(samples) // HOP, chunk)


def frame_count(n_samples: int) -> int:
    """Number of 30 fps frames covering the audio: frames t = 0, 1, ... at t/30 s while t/30 < duration."""
    return max(1, math.ceil(n_samples * FPS / SAMPLE_RATE))


def _centre_bins(frames: np.ndarray, hop: int = HOP) -> np.ndarray:
    """Bin (of `hop` samples) nearest to each frame's time (halves round up), in exact integer arithmetic."""
    per = round(FPS * hop)  # samples*FPS per bin; 3840 at 30 fps
    return (2 * np.asarray(frames, dtype=np.int64) * SAMPLE_RATE + per) // (2 * per)


def bin_index_of_frames(n_frames: int) -> np.ndarray:
    """Centre bin of frames 0..n_frames-1: round(t/30 s / 8 ms), relative to the audio's bin 0."""
    return _centre_bins(np.arange(n_frames))


def padding_offset() -> int:
    """Silence bins put before the audio's bin 0 so that frame -(CONTEXT-1)'s window starts at bin 0."""
    return _HALF - int(_centre_bins(np.array([1 - CONTEXT]))[0])


def padded_bin_features(samples: np.ndarray, chunk: int | None = None) -> tuple[np.ndarray, int]:
    """Bin features of the audio with silence around it, and the index of the audio's bin 0.

    Exactly the bins that `window_indices(frame_count(len(samples)), offset)` reaches are
    returned: the first is the start of frame -(CONTEXT-1)'s window, the last the end of the
    last frame's window. Bins overlapping the audio equal `bin_features(samples)`.
    """
    offset = padding_offset()
    last_centre = int(bin_index_of_frames(frame_count(len(samples)))[-1])
    n_bins = offset + last_centre + _HALF
    return _bin_features_at(samples, -offset * HOP, n_bins, chunk), offset


def window_indices(n_frames: int, offset: int, hop: int = HOP, window: int = WINDOW_BINS) -> np.ndarray:
    """(n_frames + CONTEXT - 1, window) bin indices of the windows of frames -(CONTEXT-1)..n_frames-1.

    Row r is frame r - (CONTEXT-1); its window is the bins c-32 .. c+31 around the frame's
    centre bin c (for the 8 ms bins; `hop` and `window` give another front end's). Frame t's model
    input is rows t .. t+CONTEXT-1.
    """
    centres = offset + _centre_bins(np.arange(1 - CONTEXT, n_frames), hop)
    return centres[:, None] + np.arange(-(window // 2), window - window // 2)[None, :]


def speech_bins(feats: np.ndarray) -> np.ndarray:
    """Boolean mask of raw-feature bins within SPEECH_RANGE_DB of the loudest (by MFCC c0)."""
    mean_db = feats[:, 0] / math.sqrt(N_MELS)  # orthonormal DCT: c0 = sqrt(N) * mean log-mel
    return mean_db >= mean_db.max() - SPEECH_RANGE_DB


def normalize_utterance(feats: np.ndarray, inplace: bool = False) -> np.ndarray:
    """Subtract the utterance's own mean over its speech bins (from raw, not yet standardized, features).

    This removes a recording's channel colouring and overall level; silence bins are left out
    of the mean so that long pauses do not shift it. `inplace` (float32 input) saves a copy on
    hour-long audio; the values are the same.
    """
    mean = feats[speech_bins(feats)].mean(axis=0)
    if inplace and feats.dtype == np.float32:
        feats -= mean
        return feats
    return (feats - mean).astype(np.float32)


@dataclass(frozen=True)
class FeatureStats:
    """Per-feature mean and std of the training corpus; stored with the model so inference matches."""

    mean: np.ndarray
    std: np.ndarray

    @classmethod
    def fit(cls, feature_arrays: Sequence[np.ndarray]) -> FeatureStats:
        """Statistics over all bins of all arrays, accumulated without concatenating them."""
        shift = np.asarray(feature_arrays[0], np.float64).mean(axis=0)  # keeps sums of squares precise
        count, total, squares = 0, np.zeros_like(shift), np.zeros_like(shift)
        for feats in feature_arrays:
            centred = np.asarray(feats, np.float64) - shift
            count += centred.shape[0]
            total += centred.sum(axis=0)
            squares += (centred ** 2).sum(axis=0)
        mean = total / count
        std = np.sqrt(np.maximum(squares / count - mean ** 2, 0.0))
        return cls((mean + shift).astype(np.float32), np.maximum(std, MIN_STD).astype(np.float32))

    def apply(self, feats: np.ndarray, inplace: bool = False) -> np.ndarray:
        """Standardize (n, F) features to zero mean and unit variance per feature."""
        if inplace and feats.dtype == np.float32:
            feats -= self.mean
            feats /= self.std
            return feats
        return ((feats - self.mean) / self.std).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}
