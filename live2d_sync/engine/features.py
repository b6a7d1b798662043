"""Features: 13 MFCC + log-energy and their deltas (28 values) every 10 ms, computed as a stream.

There is one implementation, :class:`FeatureStream`; the offline :func:`compute_features` is the
stream fed everything at once. Every per-frame operation is row-independent and the recursive
parts (pre-emphasis, mean normalisation) carry their state explicitly, so chunking the input
never changes a value: training, files and live streams compute the same numbers.

Frame ``i`` describes hop ``i``, the 10 ms from ``i * hop_ms`` to ``(i + 1) * hop_ms``; its
25 ms analysis window is centred on the middle of that hop (the stream starts with
``win - hop / 2`` of zero padding, so the first hop has a full window).
"""
from __future__ import annotations

import json
import math
import threading
from dataclasses import asdict, dataclass, field

import numpy as np

N_STATIC = 14  # 13 MFCC + log-energy
LOG_ENERGY_INDEX = 13
# Floors keep log() finite on digital silence (-100 dB of a full-scale frame's energy).
POWER_FLOOR = 1e-10
# Frames per block of the static features: a cache-sized block (any size from 64 to 512 costs
# the same), and 128 keeps a thread's working arrays (:class:`_Scratch`) at 1.3 MB.
_BLOCK_FRAMES = 128
# BLAS picks different kernels (and summation orders) for one row and for many, which would
# make a value depend on the chunk it was computed in; matrix products therefore always run on
# a multiple of this many rows, zero-padded, so every call stays on the same kernels.
_MATMUL_ROWS = 64
# Groups of neighbouring mel filters whose product runs over only the FFT bins they cover
# (:func:`mel_bands`): 3 take a third of the full product's multiply-adds.
_MEL_BANDS = 3
# rfft's ``out`` argument arrived in numpy 2.0; without it each block allocates its spectrum.
_RFFT_OUT = int(np.__version__.split(".")[0]) >= 2


@dataclass(frozen=True)
class FeatureConfig:
    """Feature settings; saved in the model's metadata so inference computes what training did."""

    sample_rate: int = 16000
    win_ms: int = 25
    hop_ms: int = 10
    n_fft: int = 512
    n_mels: int = 40
    n_mfcc: int = 13
    # The band below 100 Hz carries room rumble and mains hum, not mouth shape (some real
    # recordings are louder there in pauses than in speech); above 7.6 kHz phone mics roll off.
    fmin_hz: int = 100
    fmax_hz: int = 7600
    preemphasis: float = 0.97
    # Half-width of the delta regression: each frame's deltas need this many later frames, so
    # it is part of the algorithmic lookahead.
    delta_frames: int = 2
    # Causal cepstral mean normalisation time constant (0 = off): removes the microphone's and
    # room's fixed colouring, which synthetic training voices do not share.
    cmn_ms: int = 0
    # Starting point of the running mean (the training data's mean cepstrum), per MFCC.
    cmn_init: tuple[float, ...] = field(default_factory=tuple)
    # Only frames louder than this (window RMS, dBFS) update the running mean: a streamer's
    # minute of silence must not pull it to the room's noise, which would make their first
    # words after it look like a different microphone.
    cmn_gate_dbfs: int = -55

    @property
    def win(self) -> int:
        return self.sample_rate * self.win_ms // 1000

    @property
    def hop(self) -> int:
        return self.sample_rate * self.hop_ms // 1000

    @property
    def dim(self) -> int:
        return 2 * (self.n_mfcc + 1)

    @property
    def left_pad(self) -> int:
        """Zero samples before the audio so window ``i`` is centred on the middle of hop ``i``."""
        return self.win // 2 - self.hop // 2

    @property
    def lookahead_ms(self) -> float:
        """Audio after a hop's centre that its feature vector needs: half a window plus deltas."""
        return self.win_ms / 2 + self.delta_frames * self.hop_ms

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, s: str) -> "FeatureConfig":
        d = json.loads(s)
        d["cmn_init"] = tuple(d.get("cmn_init", ()))
        return cls(**d)


def vtlp_hz(f_hz: np.ndarray, alpha: float, nyquist_hz: float) -> np.ndarray:
    """Vocal tract length perturbation's frequency warp (Jaitly & Hinton 2013), Hz -> Hz.

    Below a knee frequencies scale by ``alpha``; above it a second line takes the rest of the
    band to Nyquist, so the band neither overflows nor leaves a gap. 4.8 kHz (scaled down when
    ``alpha`` > 1) keeps the knee above the third formant of every voice.
    """
    f = np.asarray(f_hz, dtype=np.float64)
    knee = 4800.0 * min(alpha, 1.0) / alpha
    return np.where(f <= knee, alpha * f,
                    nyquist_hz - (nyquist_hz - alpha * knee) / (nyquist_hz - knee) * (nyquist_hz - f))


def mel_filterbank(cfg: FeatureConfig, vtlp_alpha: float = 1.0) -> np.ndarray:
    """(n_mels, n_fft // 2 + 1) triangular filters, HTK mel scale, float64.

    ``vtlp_alpha`` != 1 (training only) reads each bin at its warped frequency, which is what
    the filters would see of a voice whose formants sit ``alpha`` times higher: another vocal
    tract length at the same pitch and tempo.
    """
    def hz_to_mel(f):
        return 2595.0 * np.log10(1.0 + np.asarray(f, dtype=np.float64) / 700.0)

    def mel_to_hz(m):
        return 700.0 * (10.0 ** (np.asarray(m) / 2595.0) - 1.0)

    edges = mel_to_hz(np.linspace(hz_to_mel(cfg.fmin_hz), hz_to_mel(cfg.fmax_hz), cfg.n_mels + 2))
    bins = np.fft.rfftfreq(cfg.n_fft, 1.0 / cfg.sample_rate)
    if vtlp_alpha != 1.0:
        bins = vtlp_hz(bins, vtlp_alpha, cfg.sample_rate / 2)
    fb = np.zeros((cfg.n_mels, len(bins)))
    for m in range(cfg.n_mels):
        lo, mid, hi = edges[m], edges[m + 1], edges[m + 2]
        up = (bins - lo) / (mid - lo)
        down = (hi - bins) / (hi - mid)
        fb[m] = np.maximum(0.0, np.minimum(up, down))
    return fb


def mel_bands(fb: np.ndarray, n_bands: int = _MEL_BANDS
              ) -> tuple[tuple[slice, slice, np.ndarray], ...]:
    """(n_bins, n_mels) filterbank -> its product split by consecutive filters: for each
    group, (its bins, its filters, that (bins, filters) block), the split doing the fewest
    multiply-adds. ``power @ fb`` is then the groups' ``power[:, bins] @ block`` side by side:
    each triangle covers a few neighbouring bins, and only products with zero are left out.
    """
    n_bins, n_mels = fb.shape
    nz = fb != 0
    used = nz.any(axis=0)
    first = np.where(used, nz.argmax(axis=0), n_bins)                # an empty filter needs no bins
    end = np.where(used, n_bins - nz[::-1].argmax(axis=0), 0)
    # The bins filters a..b-1 cover, for every a < b, and that group's multiply-adds: (a, b).
    j = np.arange(n_mels)
    in_group = j[None, :] >= j[:, None]
    lo = np.zeros((n_mels + 1, n_mels + 1), np.int64)
    hi = np.zeros_like(lo)
    lo[:-1, 1:] = np.minimum.accumulate(np.where(in_group, first, n_bins), axis=1)
    hi[:-1, 1:] = np.maximum.accumulate(np.where(in_group, end, 0), axis=1)
    lo, hi = np.where(lo < hi, lo, 0), np.where(lo < hi, hi, 0)
    cost = np.full(lo.shape, np.inf)
    cost[:-1, 1:] = np.where(in_group, (hi - lo)[:-1, 1:] * (j[None, :] + 1 - j[:, None]), np.inf)
    # The fewest multiply-adds of filters 0..b-1 in g + 1 groups, and where its last group starts.
    best, starts = cost[0], []
    for _ in range(1, max(1, min(n_bands, n_mels))):
        total = best[:, None] + cost
        starts.append(total.argmin(axis=0))
        best = total.min(axis=0)
    cuts = [n_mels]
    for start in reversed(starts):
        cuts.insert(0, int(start[cuts[0]]))
    cuts.insert(0, 0)
    out = []
    for a, b in zip(cuts[:-1], cuts[1:]):
        lo_, hi_ = int(lo[a, b]), int(hi[a, b])
        block = np.ascontiguousarray(fb[lo_:hi_, a:b])
        block.flags.writeable = False
        out.append((slice(lo_, hi_), slice(a, b), block))
    return tuple(out)


def dct_matrix(n_mfcc: int, n_mels: int) -> np.ndarray:
    """(n_mels, n_mfcc) orthonormal DCT-II basis."""
    n = np.arange(n_mels)[:, None]
    k = np.arange(n_mfcc)[None, :]
    m = np.cos(np.pi / n_mels * (n + 0.5) * k) * np.sqrt(2.0 / n_mels)
    m[:, 0] /= np.sqrt(2.0)
    return m


class _Scratch:
    """Working arrays for one block of frames, reused from block to block.

    Arrays allocated afresh for every block come from the kernel page by page (the allocator
    hands large freed blocks back to it), and those page faults cost more than the arithmetic
    (see docs/experiments.md, feature extraction speed). One set per thread, not per stream,
    so a server with a hundred streams keeps a few.
    """

    def __init__(self, win: int, n_fft: int, n_mels: int, n_mfcc: int):
        rows = -(-_BLOCK_FRAMES // _MATMUL_ROWS) * _MATMUL_ROWS
        n_bins = n_fft // 2 + 1
        self.padded = np.zeros((rows, n_fft))        # columns from win on stay zero: the FFT's padding
        self.spec = np.empty((rows, n_bins), np.complex128)
        self.power = np.empty((rows, n_bins))
        self.mel = np.empty((rows, n_mels))
        self.mfcc = np.empty((rows, n_mfcc))


_scratch = threading.local()


def _scratch_for(cfg: "FeatureConfig") -> _Scratch:
    key = (cfg.win, cfg.n_fft, cfg.n_mels, cfg.n_mfcc)
    sets = getattr(_scratch, "sets", None)
    if sets is None:
        sets = _scratch.sets = {}
    s = sets.get(key)
    if s is None:
        s = sets[key] = _Scratch(*key)
    return s


_shared_matrices: dict[str, tuple[np.ndarray, tuple, np.ndarray]] = {}


def _analysis_matrices(cfg: FeatureConfig, vtlp_alpha: float) -> tuple[np.ndarray, tuple, np.ndarray]:
    """(window (win,), the mel filterbank (n_fft // 2 + 1, n_mels) as :func:`mel_bands`, DCT
    (n_mels, n_mfcc)) for the settings: read-only and shared by every stream without warping
    (a server's hundred streams keep one set), made afresh for each warp (training draws a new
    one per utterance)."""
    key = cfg.to_json() if vtlp_alpha == 1.0 else None
    got = _shared_matrices.get(key) if key else None
    if got is None:
        got = (np.hamming(cfg.win).astype(np.float64), mel_bands(mel_filterbank(cfg, vtlp_alpha).T),
               dct_matrix(cfg.n_mfcc, cfg.n_mels))
        for a in (got[0], got[2]):
            a.flags.writeable = False
        if key:
            _shared_matrices[key] = got
    return got


class FeatureStream:
    """Incremental feature extractor: push 16 kHz samples, get the feature frames that are final.

    A frame is final once the audio its window and its deltas need has arrived; ``flush`` ends
    the stream, zero-padding the last window and repeating the last frame for the deltas.
    """

    def __init__(self, cfg: FeatureConfig = FeatureConfig(), vtlp_alpha: float = 1.0,
                 mel_gap: tuple[int, int] | None = None):
        self.cfg = cfg
        # Training augmentation only (see :func:`fill_mel_gap`); inference never masks.
        self._gap = mel_gap
        self._vtlp_alpha = vtlp_alpha
        self._window, self._mel, self._dct = _analysis_matrices(cfg, vtlp_alpha)
        if cfg.cmn_ms:
            alpha = 1.0 - np.exp(-cfg.hop_ms / cfg.cmn_ms)
            self._cmn_b, self._cmn_a = np.array([alpha]), np.array([1.0, alpha - 1.0])
            # The gate's level in the log-energy column's units (log of a window's summed squares).
            self._cmn_gate = np.log(cfg.win * (10.0 ** (cfg.cmn_gate_dbfs / 20.0)) ** 2)
        self.reset()

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        del state["_window"], state["_mel"], state["_dct"]   # made again from the settings
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self._window, self._mel, self._dct = _analysis_matrices(self.cfg, self._vtlp_alpha)

    def reset(self) -> None:
        cfg = self.cfg
        self._prev = 0.0                                      # last raw sample, for pre-emphasis
        self._buf = np.zeros(cfg.left_pad, dtype=np.float64)  # pre-emphasised, not yet framed
        self._samples_in = 0
        self._static_done = 0                                 # static frames computed
        self._emitted = 0                                     # feature frames returned
        self._hist = np.zeros((0, N_STATIC))                  # statics still needed for deltas
        self._hist_start = 0                                  # frame index of _hist[0]
        if cfg.cmn_ms:
            init = np.asarray(cfg.cmn_init or np.zeros(cfg.n_mfcc), dtype=np.float64)
            self._cmn_zi = ((1.0 - self._cmn_b[0]) * init)[None, :]  # (filter order 1, n_mfcc)
            # The mean itself, kept rather than recomputed from the filter state so that quiet
            # frames get bit-identical values however the stream is chunked.
            self._cmn_mean = init[None, :]
        self.finished = False

    @property
    def frames_emitted(self) -> int:
        return self._emitted

    def _static_into(self, frames: np.ndarray, out: np.ndarray) -> None:
        """(n, win) pre-emphasised samples, or (streams, n, win), at most _BLOCK_FRAMES frames
        in all -> MFCC + log-energy into (frames, 14) ``out``, a C-contiguous block."""
        cfg, s = self.cfg, _scratch_for(self.cfg)
        lead = frames.shape[:-1]
        n = math.prod(lead)
        rows = -(-n // _MATMUL_ROWS) * _MATMUL_ROWS
        energy = out[:, LOG_ENERGY_INDEX]
        if len(lead) == 1:
            np.einsum("ij,ij->i", frames, frames, out=energy)
        else:  # the streams' rows read where they lie in their buffer, not copied out first
            np.einsum("sij,sij->si", frames, frames, out=out.reshape(*lead, N_STATIC)[..., LOG_ENERGY_INDEX])
        np.log(np.maximum(energy, POWER_FLOOR, out=energy), out=energy)
        padded = s.padded[:n]
        k = min(cfg.win, cfg.n_fft)  # a window longer than the FFT is cut to it, as rfft's n= does
        np.multiply(frames[..., :k], self._window[:k], out=padded.reshape(*lead, cfg.n_fft)[..., :k])
        if _RFFT_OUT:
            spec = np.fft.rfft(padded, axis=1, out=s.spec[:n])
        else:
            spec = np.fft.rfft(padded, axis=1)
        # real ** 2 + imag ** 2, squaring the spectrum in place (it is not needed after).
        parts = spec.view(np.float64)
        np.square(parts, out=parts)
        power = s.power[:rows]
        np.add(parts[:, 0::2], parts[:, 1::2], out=power[:n])
        power[n:] = 0.0
        mel = s.mel[:rows]
        for bins, filters, block in self._mel:
            np.matmul(power[:, bins], block, out=mel[:, filters])
        np.log(np.maximum(mel, POWER_FLOOR, out=mel), out=mel)
        if self._gap:
            fill_mel_gap(mel[:n], *self._gap)
        mel[n:] = 0.0
        mfcc = s.mfcc[:rows]
        np.matmul(mel, self._dct, out=mfcc)
        out[:, :cfg.n_mfcc] = mfcc[:n]

    def static_features(self, windows: np.ndarray) -> np.ndarray:
        """(n, win) windows -> (n, 14) statics, or (streams, n, win) -> (streams, n, 14), in
        cache-sized blocks.

        An FFT over minutes of frames at once runs far slower per frame than in blocks; rows
        are independent, so neither the blocks nor which stream a row came from change values
        (a batcher may stack many streams' windows into one call).
        """
        if windows.ndim == 3:
            S, n = windows.shape[:2]
            if not 0 < n <= _BLOCK_FRAMES:
                return self.static_features(windows.reshape(S * n, windows.shape[2])).reshape(S, n, N_STATIC)
            out = np.empty((S, n, N_STATIC))
            flat, per = out.reshape(S * n, N_STATIC), _BLOCK_FRAMES // n     # whole streams per block
            for i in range(0, S, per):
                self._static_into(windows[i:i + per], flat[i * n:(i + per) * n])
            return out
        out = np.empty((len(windows), N_STATIC))
        for i in range(0, len(windows), _BLOCK_FRAMES):
            self._static_into(windows[i:i + _BLOCK_FRAMES], out[i:i + _BLOCK_FRAMES])
        return out

    def _windows_from_buffer(self, n_total_frames: int) -> np.ndarray:
        """Take the windows of frames up to ``n_total_frames`` out of the buffer: (n, win) view."""
        cfg = self.cfg
        n_new = n_total_frames - self._static_done
        if n_new <= 0:
            return np.zeros((0, cfg.win))
        # A strided view, copied block by block later: a copy of minutes of overlapping windows
        # at once would be 2.5x the audio's size.
        # (sliding_window_view(buf, win)[::hop][:n_new], built directly: its checks cost more
        # than a stream's few windows.)
        buf = self._buf
        assert buf.ndim == 1 and len(buf) >= (n_new - 1) * cfg.hop + cfg.win
        if buf.flags.c_contiguous:
            # The same view from the array constructor (as_strided's Python wrapper costs more
            # than a live push's few windows).
            windows = np.ndarray((n_new, cfg.win), np.float64, buf, 0, (cfg.hop * buf.itemsize, buf.itemsize))
            windows.flags.writeable = False
        else:
            windows = np.lib.stride_tricks.as_strided(buf, shape=(n_new, cfg.win),
                                                      strides=(cfg.hop * buf.strides[0], buf.strides[0]),
                                                      writeable=False)
        self._buf = self._buf[n_new * cfg.hop:]
        self._static_done = n_total_frames
        return windows

    def _deltas_upto(self, new_static: np.ndarray, n_final: int, n_known: int | None) -> np.ndarray:
        """Append statics; return feature rows for frames [emitted, n_final).

        ``n_known`` is the total frame count once the stream has ended (for edge repetition).
        """
        cfg, d = self.cfg, self.cfg.delta_frames
        self._hist = np.concatenate([self._hist, new_static]) if len(new_static) else self._hist
        if n_final <= self._emitted:
            return np.zeros((0, cfg.dim), dtype=np.float32)
        n_rows = n_final - self._emitted
        last = (n_known if n_known is not None else self._static_done) - 1
        # Frames emitted - d .. n_final - 1 + d, the stream's first and last frames repeated
        # past its ends; frame i + offset is then row d + offset of a slice, not a gather.
        # np.minimum/maximum: np.clip's argument checks cost more than the work on 2 rows.
        lo, hi = self._emitted - d, n_final + d
        if lo >= 0 and hi - 1 <= last and lo >= self._hist_start:
            # No edge to repeat (every live push after the first): the rows are a slice.
            around = self._hist[lo - self._hist_start:hi - self._hist_start]
        else:
            j = np.minimum(np.maximum(np.arange(lo, hi), 0), last) - self._hist_start
            around = self._hist[j]

        def at(offset):
            return around[d + offset:d + offset + n_rows]

        num = np.zeros((n_rows, N_STATIC))
        for n in range(1, d + 1):
            num += n * (at(n) - at(-n))
        delta = num / (2.0 * sum(n * n for n in range(1, d + 1))) if d else np.zeros_like(num)
        static = at(0)
        if cfg.cmn_ms:
            static = static.copy()
            from scipy.signal import lfilter  # only for mean normalisation: scipy is slow to import

            loud = static[:, N_STATIC - 1] >= self._cmn_gate
            mean = np.repeat(self._cmn_mean, len(static), axis=0)
            if loud.any():
                m, self._cmn_zi = lfilter(self._cmn_b, self._cmn_a, static[loud, :cfg.n_mfcc], axis=0,
                                          zi=self._cmn_zi)
                # Quiet frames keep the mean of the last loud frame before them.
                last = np.cumsum(loud) - 1
                mean[last >= 0] = m[last[last >= 0]]
                self._cmn_mean = m[-1:]
            static[:, :cfg.n_mfcc] -= mean
        self._emitted = n_final
        keep_from = max(0, n_final - d - self._hist_start)
        self._hist = self._hist[keep_from:]
        self._hist_start += keep_from
        out = np.empty((n_rows, cfg.dim), np.float32)
        out[:, :N_STATIC] = static
        out[:, N_STATIC:] = delta
        return out

    def _delta_rows(self, new_static: np.ndarray) -> tuple[np.ndarray, int] | None:
        """:meth:`push_static` for :func:`push_static_many`: the statics appended and the stream
        advanced as push_static does, and (the rows its deltas read, the new frames) returned
        for the arithmetic; None, with nothing done, where push_static must run itself (an
        edge to repeat, mean normalisation, no new frame)."""
        d = self.cfg.delta_frames
        n_final = max(self._emitted, self._static_done - d)
        lo, hi = self._emitted - d, n_final + d
        if self.cfg.cmn_ms or not d or n_final <= self._emitted or lo < max(0, self._hist_start) \
                or hi > self._static_done:
            return None
        self._hist = np.concatenate([self._hist, new_static]) if len(new_static) else self._hist
        around = self._hist[lo - self._hist_start:hi - self._hist_start]
        self._emitted = n_final
        keep_from = max(0, n_final - d - self._hist_start)
        self._hist = self._hist[keep_from:]
        self._hist_start += keep_from
        return around, n_final - lo - d

    def steady(self, n: int = 0) -> bool:
        """Past its first frames, without mean normalisation: keeps exactly the 2 * delta_frames
        statics around its next frame, and n statics past them whose frames are due (what a
        round's array ways read as one array)."""
        d = self.cfg.delta_frames
        return (not self.cfg.cmn_ms and d > 0 and self._hist_start == self._emitted - d >= 0
                and len(self._hist) == 2 * d and self._static_done - d - self._emitted == n)

    def push(self, samples: np.ndarray) -> np.ndarray:
        """(n,) float32 at ``cfg.sample_rate`` -> (m, 28) float32 feature frames now final."""
        return self.push_static(self.static_features(self.push_windows(samples)))

    def push_windows(self, samples: np.ndarray) -> np.ndarray:
        """First half of ``push``: buffer the samples, return the windows now complete."""
        if self.finished:
            raise RuntimeError("stream was flushed; call reset() to start a new one")
        cfg = self.cfg
        x = np.asarray(samples).reshape(-1)
        if x.dtype != np.float32:
            x = np.asarray(x, dtype=np.float64)
        if not len(x):
            return np.zeros((0, cfg.win))
        # Pre-emphasis straight into the new buffer, in float64 (the ufuncs cast float32
        # exactly): one pass over the block instead of a converted copy, a product, a
        # difference and a concatenation.
        kept = len(self._buf)
        buf = np.empty(kept + len(x))
        buf[:kept] = self._buf
        emph = buf[kept:]
        emph[0] = float(x[0]) - cfg.preemphasis * self._prev
        np.multiply(x[:-1], cfg.preemphasis, out=emph[1:], dtype=np.float64)
        np.subtract(x[1:], emph[1:], out=emph[1:], dtype=np.float64)
        self._prev = float(x[-1])
        self._buf = buf
        self._samples_in += len(x)
        return self._windows_from_buffer(self._static_done + windows_completed(len(self._buf), 0, cfg))

    def push_static(self, static: np.ndarray) -> np.ndarray:
        """Second half of ``push``: the statics of those windows -> feature frames now final."""
        return self._deltas_upto(static, max(self._emitted, self._static_done - self.cfg.delta_frames), None)

    def flush(self) -> np.ndarray:
        """End of stream: the remaining frames, one per started hop of audio."""
        if self.finished:
            return np.zeros((0, self.cfg.dim), dtype=np.float32)
        cfg = self.cfg
        n_total = -(-self._samples_in // cfg.hop)
        need = (n_total - self._static_done - 1) * cfg.hop + cfg.win
        if need > len(self._buf):
            self._buf = np.concatenate([self._buf, np.zeros(need - len(self._buf))])
        new = self.static_features(self._windows_from_buffer(n_total))
        out = self._deltas_upto(new, n_total, n_total)
        self.finished = True
        return out


def windows_completed(kept: int, m: int, cfg: FeatureConfig) -> int:
    """Windows that ``kept`` buffered samples and ``m`` new ones complete: those ending at or
    before the buffer's end."""
    return max(0, (kept + m - cfg.win) // cfg.hop + 1)


def buffer_rows(kept: np.ndarray, prev: np.ndarray, samples: np.ndarray, cfg: FeatureConfig
                ) -> tuple[np.ndarray, np.ndarray, int]:
    """:meth:`FeatureStream.push_windows` on rows: (S, k) pre-emphasised samples kept, (S,)
    last raw samples and (S, m) new float32 samples (m > 0) -> (the (S, k + m) buffer, its
    (S, n, win) read-only windows, n); the same float64 pre-emphasis on each row as one
    stream's call. A row's next buffer is ``buffer[:, n * hop:]``."""
    S, k, m = samples.shape[0], kept.shape[1], samples.shape[1]
    buf = np.empty((S, k + m))
    buf[:, :k] = kept
    emph = buf[:, k:]
    emph[:, 0] = samples[:, 0].astype(np.float64) - cfg.preemphasis * prev
    np.multiply(samples[:, :-1], cfg.preemphasis, out=emph[:, 1:], dtype=np.float64)
    np.subtract(samples[:, 1:], emph[:, 1:], out=emph[:, 1:], dtype=np.float64)
    n = windows_completed(k, m, cfg)
    # as_strided's view from the array constructor (its Python wrapper costs more than the
    # buffering): buf is a new C-contiguous array.
    windows = np.ndarray((S, n, cfg.win), np.float64, buf, 0, (buf.strides[0], cfg.hop * buf.itemsize, buf.itemsize))
    windows.flags.writeable = False
    return buf, windows, n


def push_windows_many(streams: list[FeatureStream], samples: np.ndarray) -> np.ndarray:
    """:meth:`FeatureStream.push_windows` of streams with the same settings and as many samples
    buffered, each given its row of (S, m) float32 ``samples`` (m > 0) -> (S, windows, win)
    read-only views, the same float64 pre-emphasis on each row as its own call."""
    cfg, m = streams[0].cfg, samples.shape[1]
    buf, windows, n_new = buffer_rows(np.array([fs._buf for fs in streams]),
                                      np.array([fs._prev for fs in streams]), samples, cfg)
    for fs, row, last in zip(streams, buf, samples[:, -1].tolist()):
        fs._prev = last
        fs._samples_in += m
        fs._buf = row[n_new * cfg.hop:]
        fs._static_done += n_new
    return windows


def push_static_many(streams: list[FeatureStream], statics: list[np.ndarray],
                     stacked: np.ndarray | None = None) -> list[np.ndarray]:
    """:meth:`FeatureStream.push_static` of many streams (a server's round): the delta
    arithmetic of the streams with the same number of new frames runs once on all their rows
    (the same element-wise operations in the same order as ``_deltas_upto``, so the same
    values), instead of a dozen array calls per stream on 2-4 rows.

    ``stacked``: the statics as one (S, n, 14) array, when every stream has n. If the streams
    (the same settings) are then all past their first pushes, their kept statics are read as
    one (S, 2 * delta_frames, 14) array, without a call per stream."""
    if stacked is not None and _all_steady(streams, stacked.shape[1]):
        cfg, n = streams[0].cfg, stacked.shape[1]
        around = np.concatenate([np.array([fs._hist for fs in streams]), stacked], axis=1)
        for fs, row in zip(streams, around):
            # What _delta_rows leaves: the last 2 * d statics, the frames emitted.
            fs._hist = row[n:]
            fs._emitted += n
            fs._hist_start += n
        return list(deltas_around(around, n, cfg.delta_frames, cfg.dim))
    out: list[np.ndarray | None] = [None] * len(streams)
    groups: dict[tuple[int, int, int], list[tuple[int, np.ndarray]]] = {}
    for k, (fs, st) in enumerate(zip(streams, statics)):
        got = fs._delta_rows(st)
        if got is None:
            out[k] = fs.push_static(st)
        else:
            groups.setdefault((got[1], fs.cfg.delta_frames, fs.cfg.dim), []).append((k, got[0]))
    for (n_rows, d, dim), items in groups.items():
        res = deltas_around(np.array([a for _, a in items]), n_rows, d, dim)
        for s, (k, _) in enumerate(items):
            out[k] = res[s]
    return out


def _all_steady(streams: list[FeatureStream], n: int) -> bool:
    """Whether every stream (one settings object) is :meth:`FeatureStream.steady` with n new
    statics."""
    cfg = streams[0].cfg
    return n > 0 and all(fs.cfg is cfg and fs.steady(n) for fs in streams)


def deltas_around(around: np.ndarray, n_rows: int, d: int, dim: int) -> np.ndarray:
    """(S, n_rows + 2d, 14) statics around each stream's new frames -> (S, n_rows, dim)
    float32 feature rows: ``_deltas_upto``'s arithmetic on every stream at once."""
    def at(offset):
        return around[:, d + offset:d + offset + n_rows]

    num = np.zeros((len(around), n_rows, N_STATIC))
    for n in range(1, d + 1):
        num += n * (at(n) - at(-n))
    delta = num / (2.0 * sum(n * n for n in range(1, d + 1)))
    res = np.empty((len(around), n_rows, dim), np.float32)
    res[:, :, :N_STATIC] = at(0)
    res[:, :, N_STATIC:] = delta
    return res


def fill_mel_gap(log_mel: np.ndarray, lo: int, hi: int) -> None:
    """In place: bands ``lo..hi-1`` of (n, n_mels) log-mel rows become a straight line between
    their neighbours (the edge band's value at either end).

    A frequency mask for training (SpecAugment's, filled smoothly rather than with a constant,
    so no artificial edge enters the cepstrum): the model may not rely on the detail of any one
    band, as a synthetic voice's spectrum invites and a real voice or microphone does not honour.
    """
    n_mels = log_mel.shape[1]
    lo, hi = max(0, lo), min(n_mels, hi)
    if hi <= lo or (lo == 0 and hi == n_mels):  # nothing masked, or nothing to draw from
        return
    left = log_mel[:, lo - 1] if lo > 0 else log_mel[:, hi]
    right = log_mel[:, hi] if hi < n_mels else left
    w = (np.arange(lo, hi) - (lo - 1)) / (hi - (lo - 1))
    log_mel[:, lo:hi] = left[:, None] * (1 - w) + right[:, None] * w


def compute_features(audio: np.ndarray, cfg: FeatureConfig = FeatureConfig(),
                     vtlp_alpha: float = 1.0, mel_gap: tuple[int, int] | None = None) -> np.ndarray:
    """(n,) float32 samples at ``cfg.sample_rate`` -> (ceil(n / hop), 28) float32 features.

    ``vtlp_alpha`` and ``mel_gap``: training augmentation only (see :func:`mel_filterbank` and
    :func:`fill_mel_gap`); inference uses neither.
    """
    fs = FeatureStream(cfg, vtlp_alpha, mel_gap)
    a = fs.push(audio)
    b = fs.flush()
    return np.concatenate([a, b]) if len(a) else b


def hop_centres_ms(n: int, cfg: FeatureConfig = FeatureConfig()) -> np.ndarray:
    """Time each feature frame describes: the middle of its hop."""
    return (np.arange(n) + 0.5) * cfg.hop_ms
