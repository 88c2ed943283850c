"""Speech features of the paper (sec. 3.3) and the frame/bin bookkeeping around them (sec. 3.1.2).

A *bin* is one 25 ms analysis window, 8 ms (HOP samples) apart: bin i is centred at i * HOP
samples, i.e. i * 8 ms. Each bin holds 13 MFCCs followed by 26 spectral subband centroids
(SSC, in kHz). A *frame* is one 30 fps animation frame: frame t is at time t / 30 s, so frame 0
is the first sample of the audio. The speech window S_t of frame t is the WINDOW_BINS bins
centred on frame t's bin, and the model reads the CONTEXT windows of frames t-2, t-1, t; the
signal is padded with silence so all of them exist even for frame 0.

Input samples are what `core.audio` returns: float32 mono at SAMPLE_RATE.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import librosa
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


@lru_cache(maxsize=1)
def _filterbank() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mel triangles (peak 1), the FFT bin frequencies in Hz and each band's own centroid in Hz."""
    bands = librosa.filters.mel(sr=SAMPLE_RATE, n_fft=N_FFT, n_mels=N_MELS, norm=None).astype(np.float64)
    freqs = librosa.fft_frequencies(sr=SAMPLE_RATE, n_fft=N_FFT)
    centres = bands @ freqs / bands.sum(axis=1)
    return bands, freqs, centres


@lru_cache(maxsize=1)
def _window_energy() -> float:
    return float(np.sum(librosa.filters.get_window("hann", WIN, fftbins=True) ** 2))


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
    spec = librosa.stft(seg, n_fft=N_FFT, hop_length=HOP, win_length=WIN, window="hann", center=False)
    return (np.abs(spec) ** 2).astype(np.float64) / _window_energy()


def _features_of_power(power: np.ndarray) -> np.ndarray:
    bands, freqs, centres = _filterbank()
    band_power = bands @ power
    log_mel = 10.0 * np.log10(np.maximum(band_power, POWER_FLOOR))
    mfcc = librosa.feature.mfcc(S=log_mel, n_mfcc=N_MFCC)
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


def _centre_bins(frames: np.ndarray) -> np.ndarray:
    """Bin nearest to each frame's time (halves round up), in exact integer arithmetic."""
    per = round(FPS * HOP)  # samples*FPS per bin; 3840 at 30 fps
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


def window_indices(n_frames: int, offset: int) -> np.ndarray:
    """(n_frames + CONTEXT - 1, WINDOW_BINS) bin indices of the windows of frames -(CONTEXT-1)..n_frames-1.

    Row r is frame r - (CONTEXT-1); its window is the bins c-32 .. c+31 around the frame's
    centre bin c. Frame t's model input is rows t .. t+CONTEXT-1.
    """
    centres = offset + _centre_bins(np.arange(1 - CONTEXT, n_frames))
    return centres[:, None] + np.arange(-_HALF, _HALF)[None, :]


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
        count, total, squares = 0, np.zeros(N_FEATURES), np.zeros(N_FEATURES)
        for feats in feature_arrays:
            centred = np.asarray(feats, np.float64) - shift
            count += centred.shape[0]
            total += centred.sum(axis=0)
            squares += (centred ** 2).sum(axis=0)
        mean = total / count
        std = np.sqrt(np.maximum(squares / count - mean ** 2, 0.0))
        return cls((mean + shift).astype(np.float32), np.maximum(std, MIN_STD).astype(np.float32))

    def apply(self, feats: np.ndarray, inplace: bool = False) -> np.ndarray:
        """Standardize (n, 39) features to zero mean and unit variance per feature."""
        if inplace and feats.dtype == np.float32:
            feats -= self.mean
            feats /= self.std
            return feats
        return ((feats - self.mean) / self.std).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, data: dict) -> FeatureStats:
        mean = np.asarray(data["mean"], np.float32)
        std = np.asarray(data["std"], np.float32)
        if mean.shape != (N_FEATURES,) or std.shape != (N_FEATURES,):
            raise ValueError(f"Feature statistics must hold {N_FEATURES} means and stds, got {mean.shape}, {std.shape}.")
        return cls(mean, std)
