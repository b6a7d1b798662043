"""Augmentation: make clean synthetic speech sound like the microphones and rooms of real users.

Each function takes 16 kHz float32 audio and a numpy Generator and returns new audio of the
same length (``speed`` changes the length and says by how much, so labels can follow).
:func:`augment` draws a random chain of them; it runs on the fly in the training data loader,
so every epoch hears a different room and microphone.
"""
from __future__ import annotations

import numpy as np
from scipy.signal import butter, fftconvolve, sosfilt

import soxr

SR = 16000


def gain_db(x: np.ndarray, db: float) -> np.ndarray:
    return x * np.float32(10.0 ** (db / 20.0))


def soft_limit(x: np.ndarray, drive_db: float) -> np.ndarray:
    """A loud, limited mic chain: drive into tanh so peaks flatten as a limiter's do."""
    g = 10.0 ** (drive_db / 20.0)
    return (np.tanh(x * g) / np.tanh(g)).astype(np.float32)


def coloured_noise(n: int, rng: np.random.Generator, exponent: float) -> np.ndarray:
    """Noise with power ~ 1 / f**exponent (0 white, 1 pink, 2 brown), unit RMS."""
    spec = np.fft.rfft(rng.standard_normal(n))
    f = np.fft.rfftfreq(n)
    f[0] = f[1] if n > 1 else 1.0
    spec /= f ** (exponent / 2.0)
    noise = np.fft.irfft(spec, n)
    return (noise / (np.sqrt(np.mean(noise ** 2)) + 1e-12)).astype(np.float32)


def add_noise(x: np.ndarray, rng: np.random.Generator, snr_db: float, exponent: float) -> np.ndarray:
    speech_rms = np.sqrt(np.mean(x ** 2)) + 1e-9
    noise = coloured_noise(len(x), rng, exponent)
    return x + noise * np.float32(speech_rms / 10.0 ** (snr_db / 20.0))


def add_hum(x: np.ndarray, rng: np.random.Generator, level_db: float) -> np.ndarray:
    """Mains hum and low rumble, as in recordings made near fans or with cheap interfaces."""
    t = np.arange(len(x)) / SR
    base = rng.choice([50.0, 60.0])
    hum = sum(np.sin(2 * np.pi * base * k * t + rng.uniform(0, 6.3)) / k for k in (1, 2, 3))
    rumble = coloured_noise(len(x), rng, 2.0)
    rms = np.sqrt(np.mean(x ** 2)) + 1e-9
    return x + (0.5 * hum + rumble).astype(np.float32) * np.float32(rms * 10.0 ** (level_db / 20.0))


def reverb(x: np.ndarray, rng: np.random.Generator, rt60_ms: float, wet: float) -> np.ndarray:
    """Convolve with a synthetic room: exponentially decaying noise with a direct path."""
    n = max(16, int(SR * rt60_ms / 1000))
    t = np.arange(n) / SR
    ir = rng.standard_normal(n) * np.exp(-6.9 * t / (rt60_ms / 1000))
    ir[0] = 0.0
    ir = ir / (np.sqrt(np.sum(ir ** 2)) + 1e-12) * wet
    ir[0] = 1.0
    y = fftconvolve(x, ir)[: len(x)]
    return (y * (np.sqrt(np.mean(x ** 2)) / (np.sqrt(np.mean(y ** 2)) + 1e-12))).astype(np.float32)


def band_limit(x: np.ndarray, low_hz: float | None, high_hz: float | None) -> np.ndarray:
    """Microphone bandwidth: phones ~300-3400 Hz, laptops ~150-7000 Hz."""
    y = x
    if low_hz:
        y = sosfilt(butter(2, low_hz, "highpass", fs=SR, output="sos"), y)
    if high_hz and high_hz < SR / 2 - 100:
        y = sosfilt(butter(4, high_hz, "lowpass", fs=SR, output="sos"), y)
    return np.asarray(y, dtype=np.float32)


def tilt(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A random broad EQ: mics and rooms boost or cut lows and highs by a few dB."""
    lo = sosfilt(butter(1, 800, "lowpass", fs=SR, output="sos"), x)
    return np.asarray(x + rng.uniform(-0.5, 0.8) * lo, dtype=np.float32)


def speed(x: np.ndarray, factor: float) -> np.ndarray:
    """Play ``factor`` times faster (pitch follows, as in tape speed perturbation)."""
    return soxr.resample(x, SR * factor, SR, quality="HQ").astype(np.float32)


def augment(x: np.ndarray, rng: np.random.Generator, strength: float = 1.0) -> np.ndarray:
    """A random chain of the above (length preserved; ``speed`` is applied by the caller)."""
    y = np.asarray(x, dtype=np.float32)
    p = min(1.0, strength)
    if rng.random() < 0.35 * p:
        y = reverb(y, rng, rng.uniform(80, 600), rng.uniform(0.2, 1.0))
    if rng.random() < 0.4 * p:
        y = tilt(y, rng)
    r = rng.random()
    if r < 0.15 * p:
        y = band_limit(y, rng.uniform(200, 400), rng.uniform(3000, 3800))  # phone
    elif r < 0.45 * p:
        y = band_limit(y, rng.uniform(60, 200), rng.uniform(5000, 7800))   # laptop / headset
    if rng.random() < 0.5 * p:
        y = add_noise(y, rng, rng.uniform(5, 40), rng.choice([0.0, 1.0, 2.0]))
    if rng.random() < 0.2 * p:
        y = add_hum(y, rng, rng.uniform(-30, 0))
    y = gain_db(y, rng.uniform(-24, 6))
    if rng.random() < 0.2 * p:
        y = soft_limit(y, rng.uniform(3, 15))
    return np.clip(y, -1.0, 1.0).astype(np.float32)
