"""Recording-condition augmentation for corpus audio (numpy/scipy only, deterministic per seed).

So that a model trained on a few synthesizers does not key on their clean studio sound, a share
of utterances is passed through a random chain, in this order:

    EQ (low shelf, high shelf, a peaking band) -> band-limit (resample through 8 / 11.025 kHz,
    sometimes 8-bit quantized, as old game audio is) -> reverb (exponential-decay noise IR,
    RT60 0.1-0.5 s) -> additive noise at 15-40 dB SNR (white / pink / brown / speech-shaped /
    babble made of the utterance's own audio, reversed and shifted) -> gain +-12 dB (then limited
    to a 0.98 peak).

Length and phone timings are unchanged: the reverb keeps the direct path at t=0 and is cut at the
utterance's end; resampling round-trips to the same number of samples. `augment` returns the
audio and the parameters (json-serializable) that made it.
"""
from __future__ import annotations

import numpy as np
from scipy import signal

from ..runtime.audio import active_power

SNR_DB = (15.0, 40.0)
RT60_S = (0.1, 0.5)
GAIN_DB = (-12.0, 12.0)
NOISES = ("white", "pink", "brown", "speech", "babble")
PEAK = 0.98


def snr_db(clean: np.ndarray, noise: np.ndarray, sr: int) -> float:
    """SNR as augment defines it: active speech power over mean noise power."""
    return 10 * np.log10(active_power(clean, sr) / (np.mean(np.asarray(noise, np.float64) ** 2) + 1e-20))


# ---------------------------------------------------------------------------- parameters
def random_params(rng: np.random.Generator) -> dict:
    """One random chain; every stage has its own probability, and there is always noise or EQ."""
    p: dict = {}
    if rng.random() < 0.6:
        p["eq"] = dict(low_hz=float(rng.uniform(80, 400)), low_db=float(rng.uniform(-10, 10)),
                       high_hz=float(rng.uniform(2000, 6000)), high_db=float(rng.uniform(-12, 8)),
                       peak_hz=float(rng.uniform(300, 4000)), peak_db=float(rng.uniform(-10, 10)),
                       peak_q=float(rng.uniform(0.5, 2.0)))
    if rng.random() < 0.3:
        p["bandlimit"] = dict(rate=int(rng.choice([8000, 11025])), bits=int(rng.choice([0, 0, 8])))
    if rng.random() < 0.4:
        p["reverb"] = dict(rt60_s=float(rng.uniform(*RT60_S)), wet_db=float(rng.uniform(-12, -2)))
    if rng.random() < 0.8 or "eq" not in p:
        p["noise"] = dict(kind=str(rng.choice(NOISES)), snr_db=float(rng.uniform(*SNR_DB)))
    p["gain_db"] = float(rng.uniform(*GAIN_DB))
    return p


# ---------------------------------------------------------------------------- stages
def _biquad(kind: str, f0: float, gain_db: float, q: float, sr: int) -> np.ndarray:
    """RBJ cookbook biquad as one sos row."""
    a = 10 ** (gain_db / 40)
    w = 2 * np.pi * min(f0, 0.45 * sr) / sr
    cw, sw = np.cos(w), np.sin(w)
    if kind == "peak":
        alpha = sw / (2 * q)
        b = [1 + alpha * a, -2 * cw, 1 - alpha * a]
        den = [1 + alpha / a, -2 * cw, 1 - alpha / a]
    else:
        alpha = sw / 2 * np.sqrt(2.0)  # shelf slope 1
        sa = 2 * np.sqrt(a) * alpha
        if kind == "low":
            b = [a * ((a + 1) - (a - 1) * cw + sa), 2 * a * ((a - 1) - (a + 1) * cw), a * ((a + 1) - (a - 1) * cw - sa)]
            den = [(a + 1) + (a - 1) * cw + sa, -2 * ((a - 1) + (a + 1) * cw), (a + 1) + (a - 1) * cw - sa]
        else:
            b = [a * ((a + 1) + (a - 1) * cw + sa), -2 * a * ((a - 1) + (a + 1) * cw), a * ((a + 1) + (a - 1) * cw - sa)]
            den = [(a + 1) - (a - 1) * cw + sa, 2 * ((a - 1) - (a + 1) * cw), (a + 1) - (a - 1) * cw - sa]
    return np.concatenate([np.array(b) / den[0], np.array(den) / den[0]])


def equalize(x: np.ndarray, sr: int, eq: dict) -> np.ndarray:
    sos = np.stack([_biquad("low", eq["low_hz"], eq["low_db"], 0.707, sr),
                    _biquad("high", eq["high_hz"], eq["high_db"], 0.707, sr),
                    _biquad("peak", eq["peak_hz"], eq["peak_db"], eq["peak_q"], sr)])
    return signal.sosfilt(sos, x)


def bandlimit(x: np.ndarray, sr: int, rate: int, bits: int = 0) -> np.ndarray:
    """Resample down to `rate` and back (same length), optionally quantized to `bits` on the way."""
    g = np.gcd(int(rate), int(sr))
    low = signal.resample_poly(x, rate // g, sr // g)
    if bits:
        peak = np.max(np.abs(low)) + 1e-9
        levels = 2 ** (bits - 1)
        low = np.round(low / peak * levels) / levels * peak
    back = signal.resample_poly(low, sr // g, rate // g)
    return np.pad(back, (0, max(0, len(x) - len(back))))[: len(x)]


def reverb(x: np.ndarray, sr: int, rt60_s: float, wet_db: float, rng: np.random.Generator) -> np.ndarray:
    """Convolve with an IR: unit direct path at t=0 plus exponentially decaying noise (-60 dB at rt60),
    the tail scaled to wet_db of the direct path's energy; cut to the input's length."""
    n = max(2, int(rt60_s * sr))
    t = np.arange(n) / sr
    tail = rng.normal(0, 1, n) * np.exp(-6.9078 * t / rt60_s)
    tail[: int(0.002 * sr)] = 0.0  # a 2 ms gap before the first reflections
    tail *= np.sqrt(10 ** (wet_db / 10) / (np.sum(tail ** 2) + 1e-20))
    ir = tail
    ir[0] = 1.0
    return signal.fftconvolve(x, ir)[: len(x)]


def make_noise(kind: str, x: np.ndarray, sr: int, rng: np.random.Generator) -> np.ndarray:
    """Unit-power noise of len(x): white, pink (1/f), brown (1/f^2), speech-shaped (the signal's
    long-term spectrum with random phase) or babble (4-6 reversed, shifted copies of x)."""
    n = len(x)
    if kind == "babble":
        out = np.zeros(n)
        for _ in range(int(rng.integers(4, 7))):
            c = x[::-1] if rng.random() < 0.7 else x
            out += np.roll(c, int(rng.integers(n))) * rng.uniform(0.5, 1.0)
    else:
        spec = np.fft.rfft(rng.normal(0, 1, n))
        f = np.fft.rfftfreq(n, 1 / sr)
        f[0] = f[1] if n > 1 else 1.0
        if kind == "pink":
            spec /= np.sqrt(f)
        elif kind == "brown":
            spec /= f
        elif kind == "speech":
            mag = np.abs(np.fft.rfft(x))
            k = max(1, int(len(mag) / 200))
            spec = np.convolve(mag, np.ones(k) / k, mode="same") * np.exp(2j * np.pi * rng.random(len(mag)))
        out = np.fft.irfft(spec, n)
    return out / (np.sqrt(np.mean(out ** 2)) + 1e-20)


def apply(audio: np.ndarray, sr: int, params: dict, rng: np.random.Generator) -> np.ndarray:
    """Run the chain `params` describes over audio (float, mono); returns float32 of the same length."""
    x = np.asarray(audio, np.float64).copy()
    if "eq" in params:
        x = equalize(x, sr, params["eq"])
    if "bandlimit" in params:
        x = bandlimit(x, sr, params["bandlimit"]["rate"], params["bandlimit"].get("bits", 0))
    if "reverb" in params:
        x = reverb(x, sr, params["reverb"]["rt60_s"], params["reverb"]["wet_db"], rng)
    if "noise" in params:
        noise = make_noise(params["noise"]["kind"], x, sr, rng)
        x = x + noise * np.sqrt(active_power(x, sr) / 10 ** (params["noise"]["snr_db"] / 10))
    x *= 10 ** (params.get("gain_db", 0.0) / 20)
    peak = np.max(np.abs(x)) if len(x) else 0.0
    if peak > PEAK:
        x *= PEAK / peak
        params["limited_db"] = round(float(20 * np.log10(PEAK / peak)), 2)
    return x.astype(np.float32)


def augment(audio: np.ndarray, sr: int, seed: int | list[int]) -> tuple[np.ndarray, dict]:
    """A random chain drawn from seed, applied; returns (audio, params)."""
    rng = np.random.default_rng(seed)
    params = random_params(rng)
    return apply(audio, sr, params, rng), params
