import numpy as np
from hypothesis import given, settings, strategies as st

import pytest

from live2d_sync.engine.features import (FeatureConfig, FeatureStream, compute_features, fill_mel_gap,
                                  hop_centres_ms, mel_bands, mel_filterbank, vtlp_hz)


def _stream(audio, sizes, cfg=FeatureConfig()):
    fs = FeatureStream(cfg)
    out, i, k = [], 0, 0
    while i < len(audio):
        n = sizes[k % len(sizes)]
        out.append(fs.push(audio[i:i + n]))
        i += n
        k += 1
    out.append(fs.flush())
    return np.concatenate(out)


def test_shape_and_frame_count(speech_16k):
    """One 28-d frame per started 10 ms hop of audio."""
    f = compute_features(speech_16k)
    assert f.shape == (-(-len(speech_16k) // 160), 28)
    assert f.dtype == np.float32 and np.all(np.isfinite(f))


@settings(max_examples=25, deadline=None)
@given(st.lists(st.integers(1, 40000), min_size=1, max_size=12))
def test_any_chunking_gives_exactly_the_offline_features(speech_16k, sizes):
    """Feeding the same audio in random chunk sizes (1 sample to seconds) changes no value."""
    assert np.array_equal(_stream(speech_16k, sizes), compute_features(speech_16k))


def test_chunking_with_mean_normalisation_is_exact(speech_16k):
    """The causal cepstral mean normalisation carries its state across chunks exactly."""
    cfg = FeatureConfig(cmn_ms=2000, cmn_init=tuple([1.0] * 13))
    assert np.array_equal(_stream(speech_16k, [1, 333, 4000, 7], cfg), compute_features(speech_16k, cfg))


def test_mean_normalisation_ignores_silence_and_survives_chunking(speech_16k):
    """Silence does not move the running mean, however the stream is chunked around it."""
    cfg = FeatureConfig(cmn_ms=2000, cmn_init=tuple([1.0] * 13))
    gap = np.zeros(16000 * 3, np.float32)
    audio = np.concatenate([speech_16k, gap, speech_16k])
    offline = compute_features(audio, cfg)
    assert np.array_equal(_stream(audio, [777, 16000, 5, 40000, 3], cfg), offline)
    # The frames of the second utterance see the mean the first one left, not the silence's.
    n = len(compute_features(speech_16k, cfg))
    no_gap = compute_features(np.concatenate([speech_16k, speech_16k]), cfg)
    np.testing.assert_allclose(offline[-n // 2:, :13], no_gap[-n // 2:, :13], atol=0.2)


def test_silence_is_finite_and_low_energy():
    """Digital silence gives finite features with the lowest log-energy."""
    f = compute_features(np.zeros(16000, np.float32))
    assert np.all(np.isfinite(f))
    loud = compute_features((0.3 * np.sin(np.arange(16000) * 0.2)).astype(np.float32))
    assert f[:, 13].max() < loud[:, 13].min()


def test_reset_starts_a_new_stream(speech_16k):
    """After reset the stream computes from scratch, as a new object would."""
    fs = FeatureStream()
    fs.push(speech_16k[:5000])
    fs.reset()
    out = np.concatenate([fs.push(speech_16k), fs.flush()])
    assert np.array_equal(out, compute_features(speech_16k))


def test_hop_centres():
    assert list(hop_centres_ms(3)) == [5.0, 15.0, 25.0]
    assert FeatureConfig().lookahead_ms == 12.5 + 20


def test_vocal_tract_warp_keeps_the_band_and_raises_formants():
    """The training-only VTLP warp maps the band onto itself and moves a voice's energy up for
    alpha > 1, down for alpha < 1, leaving inference (alpha 1) untouched."""
    nyq = 8000.0
    f = np.linspace(0, nyq, 200)
    for alpha in (0.88, 1.12):
        w = vtlp_hz(f, alpha, nyq)
        assert w[0] == 0 and w[-1] == pytest.approx(nyq) and np.all(np.diff(w) > 0)
    tone = (0.3 * np.sin(2 * np.pi * 1000 * np.arange(16000) / 16000)).astype(np.float32)
    cfg = FeatureConfig()
    power = np.abs(np.fft.rfft(tone[:cfg.n_fft] * np.hanning(cfg.n_fft))) ** 2
    band = {a: int(np.argmax(mel_filterbank(cfg, a) @ power)) for a in (0.88, 1.0, 1.12)}
    assert band[0.88] < band[1.0] < band[1.12]
    assert np.array_equal(compute_features(tone, cfg, vtlp_alpha=1.0), compute_features(tone, cfg))
    assert not np.allclose(compute_features(tone, cfg, vtlp_alpha=1.1), compute_features(tone, cfg))


def test_mel_gap_smooths_over_the_masked_bands_only(speech_16k):
    """The training-only frequency mask draws a line across its bands, keeps the others, and
    leaves inference (no gap) untouched; a gap at an edge copies the band beside it."""
    rows = np.array([[0.0, 1.0, 9.0, 4.0, 3.0, 5.0]])
    fill_mel_gap(rows, 1, 4)
    np.testing.assert_allclose(rows, [[0.0, 0.75, 1.5, 2.25, 3.0, 5.0]])
    edge = np.array([[7.0, 1.0, 2.0]])
    fill_mel_gap(edge, 0, 2)
    np.testing.assert_allclose(edge, [[2.0, 2.0, 2.0]])
    x = speech_16k[:16000]
    plain = compute_features(x)
    assert np.array_equal(compute_features(x, mel_gap=None), plain)
    gapped = compute_features(x, mel_gap=(10, 18))
    assert gapped.shape == plain.shape and not np.allclose(gapped, plain)
    # Log-energy is computed from the samples, not the mel bands: the mask leaves it alone.
    from live2d_sync.engine.features import LOG_ENERGY_INDEX
    np.testing.assert_array_equal(gapped[:, LOG_ENERGY_INDEX], plain[:, LOG_ENERGY_INDEX])


def _plain_features(audio, cfg=FeatureConfig()):
    """The features written out directly, all frames at once: pre-emphasis, zero-padded windows,
    rfft, power, mel, log, DCT (matrix products on 64-row multiples, as the stream runs them),
    log-energy and deltas with the edge frames repeated."""
    x = np.asarray(audio, np.float64)
    emph = np.concatenate([[0.0] * cfg.left_pad, [x[0]], x[1:] - cfg.preemphasis * x[:-1]])
    n = -(-len(x) // cfg.hop)
    emph = np.concatenate([emph, np.zeros(max(0, (n - 1) * cfg.hop + cfg.win - len(emph)))])
    frames = np.stack([emph[i * cfg.hop:i * cfg.hop + cfg.win] for i in range(n)])

    def products(a, b):
        pad = np.zeros((-(-len(a) // 64) * 64, a.shape[1]))
        pad[:len(a)] = a
        return (pad @ b)[:len(a)]

    spec = np.fft.rfft(frames * np.hamming(cfg.win), n=cfg.n_fft, axis=1)
    power = spec.real ** 2 + spec.imag ** 2
    logmel = np.log(np.maximum(products(power, mel_filterbank(cfg).T.copy()), 1e-10))
    from live2d_sync.engine.features import dct_matrix

    static = np.concatenate([products(logmel, dct_matrix(cfg.n_mfcc, cfg.n_mels)),
                             np.log(np.maximum(np.einsum("ij,ij->i", frames, frames), 1e-10))[:, None]], axis=1)
    d = cfg.delta_frames
    at = lambda o: static[np.clip(np.arange(n) + o, 0, n - 1)]  # noqa: E731
    num = np.zeros_like(static)
    for k in range(1, d + 1):
        num += k * (at(k) - at(-k))
    return np.concatenate([static, num / (2.0 * sum(k * k for k in range(1, d + 1)))], axis=1).astype(np.float32)


def test_features_are_bit_identical_to_the_plain_formula(speech_16k):
    """Blocks, reused work arrays and in-place steps change no bit of the features."""
    assert np.array_equal(compute_features(speech_16k), _plain_features(speech_16k))
    cfg = FeatureConfig(win_ms=40)  # a window longer than the FFT is cut to it
    assert np.array_equal(compute_features(speech_16k[:20000], cfg), _plain_features(speech_16k[:20000], cfg))


@pytest.mark.parametrize("alpha", [1.0, 0.85, 1.15])
def test_mel_product_by_bands_is_the_full_product_at_a_third_of_the_work(alpha):
    """The filterbank's product, run as groups of filters over the bins they cover, gives the
    full product's values (only products with zero are left out), warped or not."""
    fb = mel_filterbank(FeatureConfig(), alpha).T
    bands = mel_bands(fb)
    assert [f.start for _, f, _ in bands] == [0, bands[0][1].stop, bands[1][1].stop]
    assert bands[-1][1].stop == fb.shape[1]
    work = sum((b.stop - b.start) * (f.stop - f.start) for b, f, _ in bands)
    assert work < fb.size / 2.5
    power = np.random.default_rng(0).random((64, fb.shape[0]))
    out = np.full((64, fb.shape[1]), np.nan)
    for b, f, block in bands:
        np.matmul(power[:, b], block, out=out[:, f])
    np.testing.assert_allclose(out, power @ fb, rtol=1e-14, atol=0)
    # One group is the whole product over the bins any filter uses.
    [(b, f, block)] = mel_bands(fb, 1)
    assert f == slice(0, fb.shape[1]) and np.array_equal(block, fb[b])


@pytest.mark.parametrize("n", [4, 6, 130])
def test_statics_of_many_streams_read_in_place_equal_their_rows_one_by_one(speech_16k, n):
    """A round's (streams, n, win) windows, views into each stream's buffer, give the statics
    their rows give as one (rows, win) array, bit for bit, whatever the blocks."""
    from live2d_sync.engine.features import buffer_rows
    cfg = FeatureConfig()
    S, m = 37, n * cfg.hop
    x = np.resize(speech_16k, S * m).reshape(S, m).astype(np.float32)   # the clip repeated
    kept = np.random.default_rng(1).standard_normal((S, cfg.win - cfg.hop))
    _, windows, got_n = buffer_rows(kept, np.zeros(S), x, cfg)
    assert got_n == n and windows.shape == (S, n, cfg.win)
    fs = FeatureStream(cfg)
    many = fs.static_features(windows)
    assert many.shape == (S, n, 14)
    assert np.array_equal(many.reshape(S * n, 14), fs.static_features(np.ascontiguousarray(windows).reshape(S * n, cfg.win)))
