"""Augmentation: make clean synthetic speech sound like the microphones and rooms of real users.

Each function takes 16 kHz float32 audio and a numpy Generator and returns new audio of the
same length (``speed`` changes the length and says by how much, so labels can follow).
:func:`augment` draws a random chain of them; it runs on the fly in the training data loader,
so every epoch hears a different room and microphone. :func:`revoice` is the exception: too slow
for the loader, it runs once per rendering when a corpus is made (``corpus revoice``).
"""
from __future__ import annotations

import numpy as np
from scipy.signal import butter, fftconvolve, sosfilt

import soxr

SR = 16000
# WORLD's analysis step for revoice: 5 ms is its usual rate, fine enough that pitch and
# envelope follow a stop's release.
WORLD_FRAME_MS = 5.0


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


def revoice(x: np.ndarray, sample_rate: int, f0_ratio: float, formant_ratio: float,
            f0_range: float = 1.0) -> np.ndarray:
    """Another speaker's voice on the same timing: pitch and formants moved apart. (n,) -> (n,).

    ``f0_ratio`` scales the pitch, ``f0_range`` its excursions around the utterance's mean (in
    log frequency: 1.5 is livelier intonation, 0.6 flatter), ``formant_ratio`` moves the
    spectral envelope up in frequency (a shorter vocal tract). WORLD (``pyworld``) analyses the
    audio every 5 ms and resynthesises it from the changed pitch, envelope and aperiodicity,
    frame for frame, so every phone stays where the labels put it. Needs the ``train`` extra.
    """
    pyworld = import_pyworld()
    s = np.ascontiguousarray(x, dtype=np.float64)
    f0, t = pyworld.dio(s, sample_rate, frame_period=WORLD_FRAME_MS)
    f0 = pyworld.stonemask(s, f0, t, sample_rate)
    envelope = pyworld.cheaptrick(s, f0, t, sample_rate)
    aperiodicity = pyworld.d4c(s, f0, t, sample_rate)
    voiced = f0 > 0
    log_f0 = np.log(np.where(voiced, f0, 1.0))
    mean = log_f0[voiced].mean() if voiced.any() else 0.0
    new_f0 = np.where(voiced, np.exp(mean + np.log(f0_ratio) + f0_range * (log_f0 - mean)), 0.0)
    y = pyworld.synthesize(new_f0, _warp_bins(envelope, formant_ratio), _warp_bins(aperiodicity, formant_ratio),
                           sample_rate, frame_period=WORLD_FRAME_MS)
    y = y[:len(s)] if len(y) >= len(s) else np.pad(y, (0, len(s) - len(y)))
    # The same loudness as the original, so the corpus keeps its voices' levels.
    y *= np.sqrt(np.mean(s ** 2) / max(float(np.mean(y ** 2)), 1e-20))
    return np.clip(y, -1.0, 1.0).astype(np.float32)


def import_pyworld():
    """pyworld, without the deprecation warning its ``import pkg_resources`` prints every time."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="pkg_resources is deprecated", category=UserWarning)
        import pyworld
    return pyworld


def _warp_bins(spec: np.ndarray, ratio: float) -> np.ndarray:
    """(frames, bins) -> the same with every feature moved ``ratio`` times up in frequency."""
    n = spec.shape[1]
    src = np.clip(np.arange(n) / ratio, 0, n - 1)
    i = np.floor(src).astype(np.int64)
    j = np.minimum(i + 1, n - 1)
    w = src - i
    return np.ascontiguousarray(spec[:, i] * (1 - w) + spec[:, j] * w)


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
