"""Audio in, mouth out: the streaming lip-sync object and the file function built on it.

:class:`LipSync` is the whole pipeline as a stream: resample -> features -> LSTM -> timeline
passes -> output frames. Push audio of any length, get back the frames that became final.
:func:`track_file` is the same object fed a file block by block, so a file's track and a live
stream's frames are equal by construction, and memory stays flat on files of hours.
"""
from __future__ import annotations

import itertools
import math
import weakref
from collections import deque
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from .audio import SILENT_PEAK, AudioError, Resampler, as_samples, check_sample_rate, iter_file_blocks
from .features import (LOG_ENERGY_INDEX, FeatureConfig, FeatureStream, buffer_rows, deltas_around, push_static_many,
                       push_windows_many, windows_completed)
from .model import VisemeModel, load_model
from .timeline import (_QUEUE_HOPS, DB_PER_LOG, REST_CLASS, VOICE_OVER_FLOOR_DB, MinimumHold, NoiseFilter, RestOnSilence,
                       TimelineConfig, VoiceLevel, silence_level, voice_heard)
from .visemes import CANONICAL, CLOSED, MOUTH_SETS, joint_to_set_matrix, n_output_frames

SUPPORTED_FPS = (12, 24, 30, 60)
# Mouth opening follows loudness over this range below the recent peak: 40 dB spans a
# whisper to a shout on one mic, so normal speech moves the whole range.
INTENSITY_RANGE_DB = 40.0
# The recent peak decays this fast, so a loud laugh does not shrink the mouth for minutes.
PEAK_DECAY_DB_PER_S = 3.0
# Hops this close to the floor are the room, not the voice: the levels of steady noise scatter
# by a few dB above their quietest hop.
NOISE_MARGIN_DB = 4.0
# After this long below the silence level the LSTM starts afresh, as a new stream does (the
# model trains on stream starts in silence, so a fresh state there is one it knows), and
# cutting a file at its pauses lets the offline path run the pieces side by side through the
# LSTM, far cheaper than one long sequence (see docs/experiments.md, export speed).
STATE_RESET_QUIET_MS = 300
# Speech with no such pause gets a fresh state every this many hops (30 s) all the same, warmed
# up on the WARMUP_HOPS before it (after 1 s of the voice the LSTM's state is, for what the mouth
# shows, the state it had): a file's pieces are then never longer than this, so the offline path
# runs them side by side however the voice talks. A stream does the same (1/30 more LSTM steps in
# speech that never pauses). See docs/experiments.md, pause-free speech.
REFRESH_HOPS = 3000
WARMUP_HOPS = 100
# The offline path batches the pieces of this many hops of audio at a time (5 minutes: 3
# MB of features), so memory stays flat on files of hours.
BATCH_HOPS = 30000
# Pieces run side by side, up to this many at once, so a call's buffers stay small.
BATCH_ROWS = 16
# Steps per model call in the fast path: a call's gate buffer (rows x steps x 4 x units) then
# stays in cache, where 512 steps cost about a third more per step; 64 reads the same as 128
# (docs/experiments.md, int8 LSTMs). ONNX Runtime keeps memory for the largest call it has seen.
CALL_STEPS = 128


# Every voice is brought to the level the model trained at: the loudest hop of its last few
# seconds (dBFS of a 25 ms window's RMS after pre-emphasis) to the median loudest hop of the
# training voices after training's gain draws (see docs/experiments.md, voice level).
VOICE_LEVEL_DBFS = -30.0
# At most this much lift: past it the recording's own noise (16-bit quantisation alone at -96
# dBFS) would be lifted into the range of speech.
MAX_LIFT_DB = 30.0
# At most this much cut: a voice peaking at full scale needs 30.
MAX_CUT_DB = 40.0


def match_voice_level(feats: np.ndarray, peak: np.ndarray, floor: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """Brings the voice's two level-dependent features to the level the model trained at.

    (n, dim) feature frames and (n,) the loudest and quietest log-energy of each frame's
    window (:class:`~live2d_sync.engine.timeline.VoiceLevel`) -> (n, dim): ``feats`` itself when
    nothing moves, else a new array. A gain on the audio adds its dB to every log-mel band, so
    to the log-energy and (times sqrt(n_mels), the orthonormal DCT's first row) to c0, and
    leaves the other cepstra and every delta as they were: this adds exactly that, without a
    second pass over the audio. The gain is ``VOICE_LEVEL_DBFS`` minus the window's loudest
    hop, from -``MAX_CUT_DB`` to ``MAX_LIFT_DB``, and only where the window holds a voice (its
    loudest hop ``VOICE_OVER_FLOOR_DB`` over its quietest): a room with no one speaking is left
    as it is. With mean normalisation (``cmn_ms``) c0 no longer carries the level, and only the
    log-energy moves.
    """
    gain = _level_gain(peak, floor, cfg)
    if not np.count_nonzero(gain):
        return feats
    return _add_level_gain(feats, gain, cfg)


def _level_gain(peak: np.ndarray, floor: np.ndarray, cfg: FeatureConfig) -> np.ndarray:
    """:func:`match_voice_level`'s gain for each hop's window (any shape), float64."""
    # In the log-energy column's units (the log of a window's summed squares), so the work per
    # call is a handful of array operations: a live push of 2 hops pays for each.
    target = (VOICE_LEVEL_DBFS + 10.0 * math.log10(cfg.win)) / DB_PER_LOG
    gain = np.minimum(np.maximum(target - peak, -MAX_CUT_DB / DB_PER_LOG), MAX_LIFT_DB / DB_PER_LOG)
    gain[~voice_heard(peak, floor)] = 0.0
    return gain


def _mouth_opening(db: np.ndarray, peak: np.ndarray, floor_db: np.ndarray) -> np.ndarray:
    """Hops' level, their decaying recent peak and the room's floor, in dB (any shape, the
    same) -> the mouth opening, 0..1, float32 (LipSync._intensity, every stream of a round)."""
    # The peak never counts as lower than a voice over the room (VOICE_OVER_FLOOR_DB), so in
    # a long pause the decaying peak cannot sink to the room's level and let noise alone
    # open the mouth.
    peak = np.maximum(peak, floor_db + VOICE_OVER_FLOOR_DB)
    # Fully shut at the range's bottom or just over the room's noise, whichever is higher.
    bottom = np.maximum(peak - INTENSITY_RANGE_DB, floor_db + NOISE_MARGIN_DB)
    return np.clip((db - bottom) / (peak - bottom), 0.0, 1.0).astype(np.float32)


def _add_level_gain(feats: np.ndarray, gain, cfg: FeatureConfig) -> np.ndarray:
    """:func:`match_voice_level`'s last step: (n,) float64 gains (an array or a list of floats),
    not all zero, added to a copy of ``feats``."""
    gain = np.array(gain, dtype=np.float32)   # as astype from float64: the same rounding
    out = feats.copy()
    out[:, LOG_ENERGY_INDEX] += gain
    if not cfg.cmn_ms:
        out[:, 0] += np.float32(math.sqrt(cfg.n_mels)) * gain
    return out


@dataclass(frozen=True)
class Frame:
    """One output frame: frame index, its centre time, the mouth, and what the model thought."""

    frame: int
    t_ms: float
    viseme: str
    canonical: str
    probabilities: dict[str, float]
    intensity: float

    def to_dict(self) -> dict:
        return {"frame": self.frame, "t": round(self.t_ms / 1000.0, 6), "viseme": self.viseme,
                "probabilities": self.probabilities, "intensity": self.intensity}


@dataclass
class FrameBlock:
    """Frames as arrays (what files and the server's batcher pass around)."""

    start: int                      # index of the first frame
    viseme: np.ndarray              # (n,) index into the mouth set
    probabilities: np.ndarray       # (n, 12) canonical probabilities
    intensity: np.ndarray           # (n,) 0..1

    def __len__(self) -> int:
        return len(self.viseme)

    @staticmethod
    def empty(start: int = 0) -> "FrameBlock":
        return FrameBlock(start, np.zeros(0, np.int64), np.zeros((0, len(CANONICAL)), np.float32),
                          np.zeros(0, np.float32))

    @staticmethod
    def concat(blocks: list["FrameBlock"]) -> "FrameBlock":
        blocks = [b for b in blocks if len(b)]
        if not blocks:
            return FrameBlock.empty()
        return FrameBlock(blocks[0].start, np.concatenate([b.viseme for b in blocks]),
                          np.concatenate([b.probabilities for b in blocks]),
                          np.concatenate([b.intensity for b in blocks]))


def frames_of(block: FrameBlock, fps: int, mouth_set: str) -> list[Frame]:
    """Frame objects of an array block (what the server sends and ``frames`` exports hold)."""
    names = MOUTH_SETS[mouth_set]
    out = []
    for i in range(len(block)):
        k = block.start + i
        p = block.probabilities[i]
        name = names[block.viseme[i]]
        out.append(Frame(frame=k, t_ms=(k + 0.5) * 1000.0 / fps, viseme=name,
                         canonical=name if mouth_set == "canonical" else CANONICAL[int(p.argmax())],
                         probabilities={n: round(float(v), 4) for n, v in zip(CANONICAL, p)},
                         intensity=round(float(block.intensity[i]), 3)))
    return out


# The timeline streams get unless told otherwise: one object, since a round's array stages
# group streams by their settings' identity (LipSync._round_key).
_DEFAULT_TIMELINE = TimelineConfig()


class _HopQueue:
    """Per-hop values waiting for a later stage, first in, first out. A live push brings a few
    as Python values and takes a few; a file's block brings thousands as an array. Each part is
    kept as it came, so neither pays for converting the other."""
    __slots__ = ("_parts", "_len")

    def __init__(self, rows=()):
        self._parts: deque = deque()      # lists or arrays of rows, in order
        self._len = 0
        self.push(rows)

    def __len__(self) -> int:
        return self._len

    def push(self, rows) -> None:
        """Appends rows: a list (of values or tuples) or an array (rows on axis 0)."""
        if len(rows):
            self._parts.append(rows)
            self._len += len(rows)

    def take(self, n: int):
        """Removes and returns the first n rows: a list when every one came in a list, else an
        array (the lists' values converted, as np.array converts them)."""
        parts, got = self._parts, []
        n = min(n, self._len)
        self._len -= n
        while n:
            p = parts[0]
            if len(p) <= n:
                got.append(parts.popleft())
                n -= len(p)
            else:
                got.append(p[:n])
                parts[0] = p[n:]
                n = 0
        if len(got) == 1:
            return got[0]
        if all(type(g) is list for g in got):
            return [v for g in got for v in g]
        return np.concatenate([np.asarray(g) for g in got])

    def peek(self):
        """Every row, left in place: a list or an array, as :meth:`take` would give them."""
        rows = self.take(self._len)
        self.push(rows)
        return rows


class LipSync:
    """Streaming lip sync for one voice. Not thread-safe; the model it uses is shared.

    A stream at the model's sample rate pickles (a server moves one between processes): the
    model is saved as where it came from and loaded again, and the copy goes on exactly as the
    original would."""

    # The bank holding the stream's state between rounds (push_many_blocks), and its row there.
    _bank: "_Bank | None" = None
    _bank_row = 0

    def __init__(self, sample_rate: int = 16000, fps: int = 24, mouth_set: str = "canonical",
                 model: VisemeModel | str | Path | None = None, timeline: TimelineConfig = _DEFAULT_TIMELINE):
        if fps not in SUPPORTED_FPS:
            raise ValueError(f"fps {fps!r} is not supported (choose one of {', '.join(map(str, SUPPORTED_FPS))})")
        if mouth_set not in MOUTH_SETS:
            raise ValueError(f"unknown mouth set {mouth_set!r} (choose one of {', '.join(MOUTH_SETS)})")
        self.sample_rate = check_sample_rate(sample_rate)
        self.fps = fps
        self.mouth_set = mouth_set
        self.names = MOUTH_SETS[mouth_set]
        self.model = model if isinstance(model, VisemeModel) else load_model(model)
        self.timeline = timeline
        info = self.model.info
        self.features_cfg = info.features
        self._to_set = joint_to_set_matrix(mouth_set)
        self._to_canon = joint_to_set_matrix("canonical")
        self._set_is_canon = bool(np.array_equal(self._to_set, self._to_canon))
        self._closed_index = self.names.index(CLOSED[mouth_set])
        self._closed_gain = info.closed_gain if timeline.closed_gain is None else timeline.closed_gain
        self._reset_hops = STATE_RESET_QUIET_MS // info.features.hop_ms
        # The voice's and the room's level, read once per hop for what depends on them: the
        # silence that the rest pass and the pause resets share (so a quiet voice's closures cut
        # neither its mouth nor its LSTM state), the voice level the model is given, and the
        # room's floor that the mouth's opening is read over.
        self._voice = VoiceLevel(timeline.voice_window_ms // info.features.hop_ms)
        # The constants of silence_level, voice_heard and match_voice_level as Python floats
        # (the same float64 values), for a live push's hop-by-hop path (_read_level_few).
        self._voice_over = float(VOICE_OVER_FLOOR_DB / DB_PER_LOG)
        self._fixed_silence = float(timeline.silence_log_energy)
        self._below_voice = (float(timeline.silence_below_voice_db / DB_PER_LOG)
                             if timeline.silence_below_voice_db > 0 else None)
        self._target = float((VOICE_LEVEL_DBFS + 10.0 * math.log10(info.features.win)) / DB_PER_LOG)
        self._max_cut = float(-MAX_CUT_DB / DB_PER_LOG)
        self._max_lift = float(MAX_LIFT_DB / DB_PER_LOG)
        self._db_per_log = float(DB_PER_LOG)
        self._resampler = Resampler(self.sample_rate, info.features.sample_rate)
        self._same_rate = self.sample_rate == info.features.sample_rate
        self._features = FeatureStream(info.features)
        self._rest = RestOnSilence(timeline)
        self._filter = NoiseFilter(timeline, self._closed_index)
        self._hold = MinimumHold(timeline, fps)
        # What a round's array stages group streams by: their settings (by identity); None
        # where a subclass changes a step those stages stand in for, so it always takes its
        # own calls.
        self._set_round_key()
        self.reset()

    def _set_round_key(self) -> None:
        key = (id(self.model), id(self.model.info.features), id(self.timeline), self.fps, self.mouth_set,
               self._closed_gain)
        self._round_key = key if _batches_as_arrays(type(self)) else None

    @property
    def can_pickle(self) -> bool:
        """Whether the stream pickles: not when it resamples its input (soxr's state does not)."""
        return self._same_rate

    def _leave_bank(self) -> None:
        """Takes the stream's state back from its bank, before anything reads it."""
        if self._bank is not None:
            self._bank.release([self])

    def __getstate__(self) -> dict:
        self._leave_bank()
        if not self.can_pickle:
            raise TypeError(f"a stream resampling its {self.sample_rate} Hz input cannot be copied "
                            "(the resampler's state does not pickle)")
        state = self.__dict__.copy()
        state["model"] = self.model.path     # loaded again where the copy lands (load_model)
        del state["_round_key"]
        state.pop("_bank", None)      # the copy is in no bank
        state.pop("_bank_row", None)
        return state

    def __setstate__(self, state: dict) -> None:
        self.__dict__.update(state)
        self.model = load_model(state["model"])
        features = self.model.info.features
        if features != self.features_cfg:
            raise ValueError(f"model {self.model.path} no longer has the stream's feature settings")
        # The settings objects of this process, so the copy joins its rounds' array stages.
        self.features_cfg = self._features.cfg = features
        if self.timeline == _DEFAULT_TIMELINE:
            self.timeline = self._rest.cfg = self._filter.cfg = self._hold.cfg = _DEFAULT_TIMELINE
        self._set_round_key()

    @property
    def lookahead_ms(self) -> float:
        """Audio after a moment that the pipeline needs before that moment's mouth is final.

        Half a window and the deltas (features), the model's delay, the noise filter's wait,
        and what the resampler holds back when the input is not at the model's rate.
        """
        hop = self.features_cfg.hop_ms
        return round(self.features_cfg.lookahead_ms + self._resampler.delay_ms +
                     (self.model.info.delay_hops + self.timeline.filter_lookahead_hops) * hop, 3)

    def reset(self) -> None:
        """Forget the stream: the next push starts a new one at time 0."""
        self._leave_bank()
        self._resampler.reset()
        self._features.reset()
        self._voice.reset()
        self._rest.reset()
        self._filter.reset()
        self._hold.reset()
        self._state = self.model.initial_state(1)
        self._quiet_run = 0           # feature frames below the silence level, up to now
        self._since_reset = 0         # feature frames since the LSTM state last started afresh
        # The last WARMUP_HOPS model inputs, as the pushes' parts: joined only when a refresh
        # needs them or the parts pass a few times that many hops (see _warm_tail).
        self._warm_parts: list[np.ndarray] = [np.zeros((0, self.features_cfg.dim), np.float32)]
        self._warm_len = 0
        self._samples_in = 0          # at the input rate
        self._samples_model = 0       # at the model rate
        self._steps = 0               # feature frames through the model
        # (log-energy, room floor) and silence of the hops cut into pieces but not yet given
        # their prediction.
        self._level = _HopQueue()
        self._silent = _HopQueue()
        self._hop_probs: list[np.ndarray] = []  # canonical probabilities of hops not yet final
        self._hop_level = _HopQueue()           # (log-energy, room floor) of those hops
        self._hops_final = 0
        self._frames_out = 0
        self._final_labels = np.zeros(0, np.int64)
        self._final_probs = np.zeros((0, len(CANONICAL)), np.float32)
        self._final_intensity = np.zeros(0, np.float32)
        self._final_start = 0         # hop index of _final_labels[0]
        self._peak_db = None
        self._finished = False

    # --- hop level -------------------------------------------------------------------------

    def _reset_points(self, quiet: np.ndarray) -> list[int]:
        """(n,) whether each new frame is silent -> offsets before which the LSTM state is
        reset: once per pause, when it has lasted ``STATE_RESET_QUIET_MS``."""
        n = len(quiet)
        if not n:
            return []
        if n <= 64:
            # A live push's few hops: the same count, step by step, without a dozen array calls.
            run, reset, out = self._quiet_run, self._reset_hops, []
            for i, q in enumerate(quiet.tolist()):
                if run == reset:
                    out.append(i)
                run = run + 1 if q else 0
            self._quiet_run = run
            return out
        # Index of the last loud frame before each position (the carried run counts as quiet
        # frames just before this block).
        idx = np.where(~quiet, np.arange(n), -1 - self._quiet_run)
        last_loud = np.maximum.accumulate(np.concatenate([[-1 - self._quiet_run], idx]))
        run_before = np.arange(n + 1) - 1 - last_loud       # quiet frames just before step i
        self._quiet_run = int(run_before[n])
        return [int(i) for i in np.flatnonzero(run_before[:n] == self._reset_hops)]

    def _read_level(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """New feature frames -> (the model's input, whether each frame is silent). Keeps each
        hop's log-energy, room floor and silence for when its prediction arrives."""
        if len(feats) <= _QUEUE_HOPS:
            return self._read_level_few(feats)
        energy = feats[:, LOG_ENERGY_INDEX].astype(np.float64)
        peak, floor = self._voice(energy)
        silent = energy < silence_level(peak, floor, self.timeline)
        self._level.push(np.column_stack([energy, floor]))
        self._silent.push(silent)
        if self.timeline.match_voice_level:
            feats = match_voice_level(feats, peak, floor, self.features_cfg)
        return feats, silent

    def _read_level_few(self, feats: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`_read_level` for a live push's few hops: the same float64 arithmetic hop by
        hop on Python floats (silence_level, voice_heard, match_voice_level's gain), without a
        dozen array calls each on 2-4 values."""
        energy = feats[:, LOG_ENERGY_INDEX].tolist()   # float32 -> float64, as astype
        pairs = self._voice.push_values(energy)
        over, fixed, below = self._voice_over, self._fixed_silence, self._below_voice
        rows, silent, gains, lift = [], [], [], False
        match, target, lo, hi = self.timeline.match_voice_level, self._target, self._max_cut, self._max_lift
        for e, (peak, floor) in zip(energy, pairs):
            voice = peak - floor >= over
            if below is None or not voice:
                level = fixed
            else:
                level = peak - below
                level = level if level <= fixed else fixed    # np.minimum, no NaN here
            silent.append(e < level)
            rows.append((e, floor))
            if match:
                g = 0.0
                if voice:
                    g = target - peak
                    g = g if g >= lo else lo                  # np.maximum, then np.minimum
                    g = g if g <= hi else hi
                    lift = lift or g != 0.0
                gains.append(g)
        self._level.push(rows)
        self._silent.push(silent)
        silent_a = np.array(silent, dtype=bool)
        if lift:
            feats = _add_level_gain(feats, gains, self.features_cfg)
        return feats, silent_a

    def _cuts(self, n: int, resets: list[int]) -> list[tuple[int, int]]:
        """Where the state starts afresh in the next ``n`` frames: [(offset, warm-up frames)],
        the pause resets (no warm-up) and, between them, a refresh every ``REFRESH_HOPS``."""
        cuts, s, pos = [], self._since_reset, 0
        for r in resets + [n]:
            while pos + REFRESH_HOPS - s < r:     # a refresh falls before the next reset
                pos += REFRESH_HOPS - s
                cuts.append((pos, WARMUP_HOPS))
                s = 0
            s += r - pos
            pos = r
            if r < n:
                cuts.append((r, 0))
                s = 0
        self._since_reset = s
        return cuts

    def _pieces(self, feats: np.ndarray, read: tuple[np.ndarray, np.ndarray] | None = None
                ) -> list[tuple[np.ndarray, bool, int]]:
        """New feature frames -> the model's input, cut where the state starts afresh:
        [(frames, starts afresh, warm-up frames leading them)]. A refreshed piece begins with
        the WARMUP_HOPS frames before its cut, whose outputs are dropped. Every frame passes
        here once, in order, before its prediction is used. ``read``: what :meth:`_read_level`
        gives for ``feats``, when a batcher already read it (:func:`_read_level_many`)."""
        feats, silent = self._read_level(feats) if read is None else read
        cuts = self._cuts(len(feats), self._reset_points(silent))
        tail = self._warm_tail() if any(w for _, w in cuts) else None
        before = np.concatenate([tail, feats]) if tail is not None else None
        pieces = [(feats[:cuts[0][0] if cuts else len(feats)], False, 0)]
        for k, (a, warm) in enumerate(cuts):
            b = cuts[k + 1][0] if k + 1 < len(cuts) else len(feats)
            lead = before[len(tail) + a - warm:len(tail) + a] if warm else feats[:0]
            pieces.append((np.concatenate([lead, feats[a:b]]) if warm else feats[a:b], True, len(lead)))
        self._warm_parts.append(feats)
        self._warm_len += len(feats)
        if self._warm_len >= 4 * WARMUP_HOPS:
            self._warm_tail()
        return pieces

    def _warm_tail(self) -> np.ndarray:
        """The last WARMUP_HOPS model inputs (all of them, when fewer have passed)."""
        if len(self._warm_parts) > 1:
            self._warm_parts = [np.concatenate(self._warm_parts)[-WARMUP_HOPS:]]
            self._warm_len = len(self._warm_parts[0])
        return self._warm_parts[0]

    def _run_model(self, feats: np.ndarray) -> np.ndarray:
        """The model over feature frames, resetting the state at long pauses; (n, classes)."""
        return np.concatenate(self._piece_probs(self._pieces(feats)))

    def _piece_rows(self, pieces: list[tuple[np.ndarray, bool, int]]) -> list[tuple[np.ndarray, tuple]]:
        """Rows for :func:`_run_rows`: the first piece goes on from the stream's state unless it
        starts afresh; every later piece starts afresh."""
        return [(f, self._state if k == 0 and not fresh else self.model.initial_state(1))
                for k, (f, fresh, _) in enumerate(pieces)]

    def _piece_probs(self, pieces: list[tuple[np.ndarray, bool, int]]) -> list[np.ndarray]:
        """Model output of consecutive pieces of the stream, their warm-up frames' dropped. The
        first piece continues the stream's state, the others start afresh, so they are
        independent and run side by side; the last leaves its state for what follows."""
        out = _run_rows(self.model, self._piece_rows(pieces))
        if out:
            self._state = out[-1][1]
        return [p[warm:] for (p, _), (_, _, warm) in zip(out, pieces)]

    def _model_step(self, feats: np.ndarray, probs: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Feature frames -> (set labels, canonical probs, (log-energy, room floor)) of the hops
        they finish.

        ``probs``: the model's output for ``feats`` when a batcher already ran it (state updated).
        """
        d = self.model.info.delay_hops
        if not len(feats):
            return np.zeros(0, np.int64), np.zeros((0, len(CANONICAL)), np.float32), []
        if probs is None:
            probs = self._run_model(feats)
        first = self._steps
        self._steps += len(feats)
        # Step s describes hop s - d; steps before d describe nothing.
        skip = max(0, d - first)
        probs = probs[skip:]
        n = len(probs)
        level, silent = self._level.take(n), np.asarray(self._silent.take(n), dtype=bool)
        canon = probs @ self._to_canon
        # The canonical set's matrix is the canonical one: the same product, made once.
        set_probs = canon if self._set_is_canon else probs @ self._to_set
        canon = canon.astype(np.float32)          # a copy, before the gain below
        if self._closed_gain != 1.0:
            set_probs[:, self._closed_index] *= self._closed_gain
        labels = set_probs.argmax(axis=1)
        labels = self._rest(labels, silent)
        return labels, canon, level

    def _finalize_hops(self, labels, probs, level, final: bool) -> None:
        """Run the noise filter; append the hops it makes final."""
        self._hop_probs.append(probs)
        self._hop_level.push(level)
        out = self._filter.push(labels)
        if final:
            out = np.concatenate([out, self._filter.flush()])
        if not len(out):
            return
        probs_all = self._hop_probs[0] if len(self._hop_probs) == 1 else np.concatenate(self._hop_probs)
        n = len(out)
        self._hop_probs = [probs_all[n:]]
        self._append_final(out, probs_all[:n], self._intensity(self._hop_level.take(n)))

    # --- frame level -----------------------------------------------------------------------

    def _intensity(self, level) -> np.ndarray:
        """(n, 2) log-energy and room floor of final hops (an array, or a list of (log-energy,
        floor) rows, as the stream keeps them) (the quietest hop of the last 3 s, or
        of the stream so far, so a noisy room's first seconds do not read as a voice) -> (n,)
        mouth opening, 0..1."""
        if len(level) <= _QUEUE_HOPS:
            return self._intensity_few(level.tolist() if isinstance(level, np.ndarray) else level)
        level = np.asarray(level, dtype=np.float64).reshape(-1, 2)
        db = level[:, 0] * DB_PER_LOG
        if not len(db):
            return np.zeros(0, np.float32)
        decay = PEAK_DECAY_DB_PER_S * self.features_cfg.hop_ms / 1000.0

        # max(v, peak - decay) with the same arithmetic and ties, but without a builtin call
        # per hop: the recursion is a Python step per hop, so each call saved counts.
        def step(peak, v):
            return q if (q := peak - decay) > v else v

        if self._peak_db is None:
            peaks = list(itertools.accumulate(db.tolist(), step))
        else:
            peaks = list(itertools.accumulate(db.tolist(), step, initial=self._peak_db))[1:]
        self._peak_db = peaks[-1]
        return _mouth_opening(db, np.array(peaks), level[:, 1] * DB_PER_LOG)

    def _intensity_few(self, level: list) -> np.ndarray:
        """:meth:`_intensity` for a live push's few hops: the same float64 arithmetic, hop by
        hop on Python floats (np.maximum, and np.clip's comparisons, as conditionals)."""
        if not level:
            return np.zeros(0, np.float32)
        dbl = self._db_per_log
        decay = PEAK_DECAY_DB_PER_S * self.features_cfg.hop_ms / 1000.0
        over, margin, span = VOICE_OVER_FLOOR_DB, NOISE_MARGIN_DB, INTENSITY_RANGE_DB
        peak, out = self._peak_db, []
        for e, f in level:
            db = e * dbl
            if peak is None:
                peak = db
            else:
                q = peak - decay
                peak = q if q > db else db
            floor = f * dbl
            p = floor + over
            p = peak if peak >= p else p                   # np.maximum(peak, floor + over)
            bottom = floor + margin
            b = p - span
            bottom = b if b >= bottom else bottom          # np.maximum(p - span, floor + margin)
            x = (db - bottom) / (p - bottom)
            x = x if x > 0.0 else 0.0                       # np.clip(x, 0, 1)
            out.append(x if x < 1.0 else 1.0)
        self._peak_db = peak
        return np.array(out, dtype=np.float64).astype(np.float32)

    def _hop_of(self, k: np.ndarray | int):
        """The hop an output frame shows: the one its centre falls in."""
        if type(k) is int:  # the same float64 arithmetic as the array form, on one frame
            return (k + 0.5) * 1000.0 / self.fps // self.features_cfg.hop_ms
        return (np.asarray(k) + 0.5) * 1000.0 / self.fps // self.features_cfg.hop_ms

    def _append_final(self, labels: np.ndarray, probs: np.ndarray, intensity: np.ndarray) -> None:
        """Hops that became final, after the final hops still kept: their mouths, canonical
        probabilities and openings. A live push's frames leave none kept, so the new arrays
        are then kept as they are (views of the round's arrays), not copied into new ones."""
        if len(self._final_labels):
            self._final_labels = np.concatenate([self._final_labels, labels])
            self._final_probs = np.concatenate([self._final_probs, probs])
            self._final_intensity = np.concatenate([self._final_intensity, intensity])
        else:
            self._final_labels, self._final_probs, self._final_intensity = labels, probs, intensity
        self._hops_final += len(labels)

    def _emit_frames(self, n_frames_total: int | None) -> FrameBlock:
        """Output frames whose hop is final (at the end: every remaining frame up to the total)."""
        # _hop_of's int form written out (the same float64 arithmetic): a live push calls it a
        # few times per stream.
        fps, hop_ms, hops_final, k0 = self.fps, self.features_cfg.hop_ms, self._hops_final, self._frames_out
        if n_frames_total is None:
            # The first frame whose hop is not final yet: a closed-form guess, then the same
            # floor arithmetic as _hop_of decides the edge exactly.
            k_end = max(k0, math.ceil(hops_final * hop_ms * fps / 1000 - 0.5))
            while k_end > k0 and ((k_end - 1) + 0.5) * 1000.0 / fps // hop_ms >= hops_final:
                k_end -= 1
            while (k_end + 0.5) * 1000.0 / fps // hop_ms < hops_final:
                k_end += 1
        else:
            k_end = max(k0, n_frames_total)
        if k_end <= k0:
            return FrameBlock.empty(k0)
        # At the very end resampling can leave a frame centre just past the last hop.
        if k_end - k0 <= _QUEUE_HOPS:
            last, start = hops_final - 1, self._final_start
            rel_l = [min(int((k + 0.5) * 1000.0 / fps // hop_ms), last) - start for k in range(k0, k_end)]
            # One frame (most live pushes): slices, not a gather; the blocks are read, never
            # written, and the arrays they view are replaced, not changed.
            rel = slice(rel_l[0], rel_l[0] + 1) if len(rel_l) == 1 else np.array(rel_l, dtype=np.int64)
        else:
            k = np.arange(k0, k_end)
            rel = np.minimum(self._hop_of(k).astype(np.int64), hops_final - 1) - self._final_start
        shown = self._final_labels[rel]
        labels = shown if self._hold.hold <= 1 else self._hold.push(shown, shown == self._closed_index)
        block = FrameBlock(k0, labels, self._final_probs[rel], self._final_intensity[rel])
        self._frames_out = k_end
        # Keep only the hops later frames can still show.
        drop = max(0, min(int((k_end + 0.5) * 1000.0 / fps // hop_ms), hops_final) - self._final_start)
        if drop:
            self._final_labels = self._final_labels[drop:]
            self._final_probs = self._final_probs[drop:]
            self._final_intensity = self._final_intensity[drop:]
            self._final_start += drop
        return block

    # --- public ------------------------------------------------------------------------------

    def windows_for(self, samples: np.ndarray) -> np.ndarray:
        """Audio -> the analysis windows it completes (a batcher computes their features)."""
        self._leave_bank()
        if self._finished:
            raise RuntimeError("stream was flushed; call reset() to start a new one")
        x = as_samples(samples)
        self._samples_in += len(x)
        # At the model's rate the resampler passes the (float32, 1-D) samples as they are.
        y = x if self._same_rate and x.flags.c_contiguous else self._resampler.push(x)
        self._samples_model += len(y)
        return self._features.push_windows(y)

    def features_for(self, samples: np.ndarray) -> np.ndarray:
        """First half of a push: audio -> the feature frames the model must see next."""
        windows = self.windows_for(samples)
        return self._features.push_static(self._features.static_features(windows))

    def frames_from(self, feats: np.ndarray, probs: np.ndarray | None = None) -> FrameBlock:
        """Second half of a push: model output (run here unless given) -> final frames."""
        self._leave_bank()
        self._finalize_hops(*self._model_step(feats, probs), final=False)
        return self._emit_frames(None)

    def push_block(self, samples: np.ndarray) -> FrameBlock:
        return self.frames_from(self.features_for(samples))

    def flush_block(self) -> FrameBlock:
        self._leave_bank()
        if self._finished:
            return FrameBlock.empty(self._frames_out)
        tail = self._resampler.push(np.zeros(0, np.float32), last=True)
        self._samples_model += len(tail)
        n_hops = -(-self._samples_model // self.features_cfg.hop)
        # The model describes hops d steps late; the stream goes on in silence for d hops so
        # the last real hops get their prediction.
        pad = np.zeros(self.model.info.delay_hops * self.features_cfg.hop, np.float32)
        feats = np.concatenate([self._features.push(np.concatenate([tail, pad])), self._features.flush()])
        labels, probs, level = self._model_step(feats)
        keep = max(0, n_hops - self._hops_final - sum(len(p) for p in self._hop_probs))
        self._finalize_hops(labels[:keep], probs[:keep], level[:keep], final=True)
        self._finished = True
        duration_ms = self._samples_in * 1000.0 / self.sample_rate
        if self._hops_final == 0:
            return FrameBlock.empty(self._frames_out)
        return self._emit_frames(n_output_frames(duration_ms, self.fps))

    def frames(self, block: FrameBlock) -> list[Frame]:
        return frames_of(block, self.fps, self.mouth_set)

    def push(self, samples: np.ndarray) -> list[Frame]:
        """Samples at ``sample_rate``, any n -> frames that became final.

        (n,) or (n, channels) (averaged), float in [-1, 1] or signed integer PCM; NaN, infinite
        or (channels, n) samples raise :class:`AudioError`.
        """
        return self.frames(self.push_block(samples))

    def flush(self) -> list[Frame]:
        """End of stream -> the remaining frames, up to the end of the audio."""
        return self.frames(self.flush_block())

    @property
    def duration_ms(self) -> float:
        self._leave_bank()
        return self._samples_in * 1000.0 / self.sample_rate


@dataclass
class Track:
    """A whole recording's frames, as arrays (an hour at 24 fps is a few MB)."""

    fps: int
    mouth_set: str
    duration_ms: float
    viseme: np.ndarray
    probabilities: np.ndarray
    intensity: np.ndarray
    lookahead_ms: float
    model_name: str
    sound_file: str = ""

    @property
    def names(self) -> tuple[str, ...]:
        return MOUTH_SETS[self.mouth_set]

    @property
    def frames(self) -> list[Frame]:
        return frames_of(FrameBlock(0, self.viseme, self.probabilities, self.intensity), self.fps, self.mouth_set)

    def cues(self) -> list[tuple[float, float, str]]:
        """Runs of equal shape as (start_s, end_s, name), contiguous from 0 to the end."""
        n = len(self.viseme)
        if not n:
            return [(0.0, round(self.duration_ms / 1000.0, 3), self.names[0])] if self.duration_ms > 0 else []
        change = np.flatnonzero(np.diff(self.viseme)) + 1
        starts = np.concatenate([[0], change])
        # The same divisions as on Python ints (both exact in float64, the quotient rounded once).
        s = starts / float(self.fps)
        e = np.append(change / float(self.fps), self.duration_ms / 1000.0)
        names = self.names
        return list(zip(rounded(s, 3), rounded(np.maximum(s, e), 3),
                        [names[v] for v in self.viseme[starts].tolist()]))


def rounded(values: np.ndarray, places: int) -> list[float]:
    """[round(v, places) for v in values] on float64 values, without a call per value: rint of
    the scaled value is that decimal wherever it lies clear of a tie (the product's rounding
    is far smaller than the margin); the few near a tie are left to round() itself, which
    decides them on the exact binary value."""
    v = np.asarray(values, np.float64)
    scale = 10.0 ** places
    x = v * scale
    out = (np.rint(x) / scale).tolist()
    for i in np.flatnonzero(np.abs(x - np.floor(x) - 0.5) < 1e-6).tolist():
        out[i] = round(float(v[i]), places)
    return out


def _run_rows(model: VisemeModel, rows: list[tuple[np.ndarray, tuple]],
              max_rows: int = BATCH_ROWS) -> list[tuple[np.ndarray, tuple]]:
    """Independent feature sequences, each with its own starting state, through the model
    side by side -> each one's (probabilities, final state).

    Up to ``max_rows`` rows run at once; a call runs as many steps as the nearest end of a
    row (once no row waits for a place: as many as do the most work, the shorter rows waiting),
    so no row is ever padded and every row's final state is exact, and a finished row's
    place is taken by the next. ONNX Runtime's LSTM gives a row the same values whatever its
    batch and however its steps are split into calls, so this changes no value.
    """
    n_classes = len(model.info.classes)
    outs: list[list[np.ndarray]] = [[] for _ in rows]
    final = [state for _, state in rows]
    todo = [i for i, (f, _) in enumerate(rows) if len(f)]
    active: list[list] = []          # [row, offset, h, c]
    while todo or active:
        while todo and len(active) < max_rows:
            i = todo.pop(0)
            active.append([i, 0, *rows[i][1]])
        left = [min(CALL_STEPS, len(rows[a[0]][0]) - a[1]) for a in active]
        steps = min(left)
        if not todo and max(left) > steps:
            # Every row is running (a server's round): the steps that do the most rows' work
            # in one call, the rows with fewer left waiting for the next. A round's few rows of
            # 2 or 6 hops among 4-hop ones then cost one short call, not every row's call cut short.
            steps = max(sorted(set(left)), key=lambda n: n * sum(k >= n for k in left))
        run = [a for a, k in zip(active, left) if k >= steps]
        x = np.array([rows[a[0]][0][a[1]:a[1] + steps] for a in run])
        probs, (h, c) = model.run(x, (np.concatenate([a[2] for a in run], axis=1),
                                      np.concatenate([a[3] for a in run], axis=1)))
        still = [a for a, k in zip(active, left) if k < steps]
        for r, a in enumerate(run):
            outs[a[0]].append(probs[r])
            a[1] += steps
            a[2], a[3] = h[:, r:r + 1], c[:, r:r + 1]   # views: a state is only read (concatenated) later
            if a[1] < len(rows[a[0]][0]):
                still.append(a)
            else:
                final[a[0]] = (a[2], a[3])
        active = still
    return [(o[0] if len(o) == 1 else np.concatenate(o) if o else np.zeros((0, n_classes), np.float32), st)
            for o, st in zip(outs, final)]


# A round's streams in the same steady state take a stage together as arrays (_windows_many,
# _read_levels, _pieces_many, _frames_from_many) when at least this many share it; fewer take
# the per-stream way, which gathers no arrays (docs/experiments.md, a round's streams as arrays).
_MANY_STREAMS = 8
# LipSync's steps that the array stages do for many streams at once.
_BATCHED_STEPS = ("windows_for", "_read_level", "_pieces", "_cuts", "_model_step", "_finalize_hops")


@lru_cache(maxsize=None)
def _batches_as_arrays(cls: type) -> bool:
    """Whether a LipSync class keeps every step the array stages stand in for."""
    return all(getattr(cls, name) is getattr(LipSync, name) for name in _BATCHED_STEPS)


def _read_level_many(streams: list["LipSync"], feats: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray]]:
    """:meth:`LipSync._read_level` of streams sharing their settings, each with the same
    number n (<= _QUEUE_HOPS) of new frames, done on (streams, n) arrays with the array path's
    own functions (:meth:`VoiceLevel.push_many`, :func:`silence_level`, :func:`_level_gain`),
    so every stream gets exactly its own call's values and state."""
    frames = np.array(feats)                                                                # (S, n, dim)
    energy = frames[:, :, LOG_ENERGY_INDEX].astype(np.float64)                              # (S, n)
    peak, floor = VoiceLevel.push_many([ls._voice for ls in streams], energy)
    silent, lifted = _silence_and_lift(streams[0], frames, energy, peak, floor)
    rows, silent_rows = np.stack([energy, floor], axis=2).tolist(), silent.tolist()
    for i, ls in enumerate(streams):
        ls._level.push(rows[i])
        ls._silent.push(silent_rows[i])
    return list(zip(lifted, silent))


def _silence_and_lift(ls0: "LipSync", frames: np.ndarray, energy: np.ndarray, peak: np.ndarray,
                      floor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`LipSync._read_level`'s arithmetic on (S, n, dim) feature frames of streams with
    ``ls0``'s settings, their (S, n) log-energy and voice and room levels -> ((S, n) silence,
    the (S, n, dim) model input): match_voice_level on every stream at once, where a stream
    with no gain keeps its frames."""
    silent = energy < silence_level(peak, floor, ls0.timeline)
    if ls0.timeline.match_voice_level:
        gains = _level_gain(peak, floor, ls0.features_cfg)
        lift = np.count_nonzero(gains, axis=1) > 0
        if lift.any():
            moved = _add_level_gain(frames.reshape(-1, frames.shape[2]), gains.reshape(-1), ls0.features_cfg)
            return silent, np.where(lift[:, None, None], moved.reshape(frames.shape), frames)
    return silent, frames


def _quiet_runs(run: np.ndarray, since_reset: np.ndarray, silent: np.ndarray, reset_hops: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`LipSync._reset_points` and :meth:`LipSync._cuts`' refresh test on every stream:
    (S,) quiet runs and hops since the state last started afresh, and the push's (S, n)
    silence -> (the quiet runs after it, whether the push cuts the stream's LSTM state)."""
    n = silent.shape[1]
    cuts = REFRESH_HOPS - since_reset < n       # a refresh falls in this push
    for j in range(n):
        cuts |= run == reset_hops
        run = np.where(silent[:, j], run + 1, 0)
    return run, cuts


def _windows_many(streams: list[tuple["LipSync", np.ndarray]]) -> list[np.ndarray]:
    """Each stream's :meth:`LipSync.windows_for` of its audio. Streams at the model's rate,
    given float32 blocks of one length with as many samples carried over, buffer and
    pre-emphasise theirs as one (streams, samples) array when at least _MANY_STREAMS
    share that: the same float64 operations on each row."""
    out: list = [None] * len(streams)
    groups: dict[tuple, list[int]] = {}
    for i, (ls, x) in enumerate(streams):
        fs = ls._features
        if (ls._round_key is not None and type(x) is np.ndarray and x.dtype == np.float32 and x.ndim == 1
                and len(x) and ls._same_rate and not ls._finished and not fs.finished):
            # Settings by identity: hashing a frozen dataclass per stream costs more than the
            # grouping saves, and a server's streams share their model's settings object.
            groups.setdefault((len(x), len(fs._buf), id(fs.cfg)), []).append(i)
    for (m, _, _), idx in groups.items():
        if len(idx) < _MANY_STREAMS:
            continue
        x = np.array([streams[i][1] for i in idx])                        # (S, m) float32
        if not np.isfinite(x).all():
            continue                                                      # each says which of them is bad
        views = push_windows_many([streams[i][0]._features for i in idx], x)
        for i, v in zip(idx, views):
            ls = streams[i][0]
            ls._samples_in += m
            ls._samples_model += m
            out[i] = v
    return [w if w is not None else ls.windows_for(x) for w, (ls, x) in zip(out, streams)]


def _pieces_many(streams: list["LipSync"], reads: list) -> list[list[tuple[np.ndarray, bool, int]] | None]:
    """:meth:`LipSync._pieces` of the streams whose level was read together (``reads[i]`` not
    None), for those whose push neither resets nor refreshes the LSTM state (one piece that goes
    on from the state): the silent-run count of :meth:`LipSync._reset_points` a hop at a time
    over every stream. None where the stream cuts its own pieces (a pause reset or a refresh
    falls in this push, or fewer than _MANY_STREAMS share the group)."""
    out: list = [None] * len(streams)
    groups: dict[tuple, list[int]] = {}
    for i, (ls, r) in enumerate(zip(streams, reads)):
        if r is not None and ls._round_key is not None:
            groups.setdefault((len(r[0]), ls._reset_hops), []).append(i)
    for (n, reset), idx in groups.items():
        if len(idx) < _MANY_STREAMS:
            continue
        run, cuts = _quiet_runs(np.array([streams[i]._quiet_run for i in idx], dtype=np.int64),
                                np.array([streams[i]._since_reset for i in idx], dtype=np.int64),
                                np.array([reads[i][1] for i in idx]), reset)
        for s, i in enumerate(idx):
            if cuts[s]:
                continue
            ls, f = streams[i], reads[i][0]
            ls._quiet_run = int(run[s])
            ls._since_reset += n
            ls._warm_parts.append(f)
            ls._warm_len += n
            if ls._warm_len >= 4 * WARMUP_HOPS:
                ls._warm_tail()
            out[i] = [(f, False, 0)]
    return out


def _read_levels(streams: list["LipSync"], feats: list[np.ndarray]) -> list[tuple[np.ndarray, np.ndarray] | None]:
    """For each stream, its new frames' :meth:`LipSync._read_level` when a group of at least
    _MANY_STREAMS streams with the same settings and frame count read it together, else
    None (the stream reads its own)."""
    out: list = [None] * len(streams)
    groups: dict[tuple, list[int]] = {}
    for i, (ls, f) in enumerate(zip(streams, feats)):
        if 0 < len(f) <= _QUEUE_HOPS and ls._round_key is not None:
            groups.setdefault((len(f), ls._round_key), []).append(i)
    for idx in groups.values():
        if len(idx) >= _MANY_STREAMS:
            for i, r in zip(idx, _read_level_many([streams[i] for i in idx], [feats[i] for i in idx])):
                out[i] = r
    return out


def push_many(streams: list[tuple["LipSync", np.ndarray]]) -> list[list[Frame]]:
    """Push audio to many streams sharing one model, batching their features and LSTM steps;
    each stream gets exactly the frames its own ``push`` would give (see :func:`_run_rows`).
    """
    return [ls.frames(b) for (ls, _), b in zip(streams, push_many_blocks(streams))]


def push_many_blocks(streams: list[tuple["LipSync", np.ndarray]]) -> list[FrameBlock]:
    """:func:`push_many` as array blocks, one per stream (what its ``push_block`` would give):
    the server encodes its events from these without making a Frame per frame.

    Streams in the steady state of a live push keep their state in a bank between rounds
    (:class:`_Bank`), so a round of them is array operations with no step per stream; the
    others, and a banked stream whose push is not the bank's, take the stages one by one."""
    out: list[FrameBlock | None] = [None] * len(streams)
    pre: dict[int, tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]] = {}
    banks: dict[int, tuple[_Bank, list[int]]] = {}
    for i, (ls, _) in enumerate(streams):
        if ls._bank is not None:
            banks.setdefault(id(ls._bank), (ls._bank, []))[1].append(i)
    for bank, idx in banks.values():
        bank.round(streams, idx, out, pre)
    staged = [i for i, b in enumerate(out) if b is None]      # every stream no bank finished
    if staged:
        sub = [streams[i] for i in staged]
        for i, b in zip(staged, _push_staged(sub, {k: pre[i] for k, i in enumerate(staged) if i in pre})):
            out[i] = b
        _join_banks(sub)
    return out


def _push_staged(streams: list[tuple["LipSync", np.ndarray]],
                 pre: dict[int, tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]]) -> list[FrameBlock]:
    """The round's stages one by one over their streams; ``pre``: streams whose features and
    level a bank already read this push (index -> (features, the level read))."""
    todo = [i for i in range(len(streams)) if i not in pre]
    sub = [streams[i] for i in todo]
    windows = _windows_many(sub)
    # One feature computation for every stream's new windows (rows are independent).
    feats: list[np.ndarray] = [np.zeros((0, 0))] * len(streams)
    by_config: dict[object, list[int]] = {}
    for j, (ls, _) in enumerate(sub):
        by_config.setdefault(id(ls.features_cfg), []).append(j)
    for idx in by_config.values():
        fs = sub[idx[0]][0]._features
        static = fs.static_features(np.concatenate([windows[j] for j in idx]))
        parts, start = [], 0
        for j in idx:
            n = len(windows[j])
            parts.append(static[start:start + n])
            start += n
        n = len(windows[idx[0]])
        stacked = static.reshape(len(idx), n, -1) if n and all(len(p) == n for p in parts) else None
        # Their deltas too: one pass over the rows of every stream with as many new frames.
        for j, f in zip(idx, push_static_many([sub[j][0]._features for j in idx], parts, stacked)):
            feats[todo[j]] = f
    reads: list = [None] * len(streams)
    for i, r in zip(todo, _read_levels([ls for ls, _ in sub], [feats[i] for i in todo])):
        reads[i] = r
    for i, (f, r) in pre.items():
        feats[i], reads[i] = f, r
    out: list[FrameBlock | None] = [None] * len(streams)
    by_model: dict[int, list[int]] = {}
    for i, (ls, _) in enumerate(streams):
        by_model.setdefault(id(ls.model), []).append(i)
    cut = _pieces_many([ls for ls, _ in streams], reads)
    for idx in by_model.values():
        # Every stream's pieces (cut at its pauses) are rows of one batched run.
        rows, owner, warm = [], [], []
        for i in idx:
            pieces = cut[i] if cut[i] is not None else streams[i][0]._pieces(feats[i], reads[i])
            rows += streams[i][0]._piece_rows(pieces)
            owner += [i] * len(pieces)
            warm += [w for _, _, w in pieces]
        # All at once: a round is a few hops per stream, and one call serves every stream.
        results = _run_rows(streams[idx[0]][0].model, rows, max_rows=max(1, len(rows)))
        probs: dict[int, list[np.ndarray]] = {i: [] for i in idx}
        for i, (p, state), w in zip(owner, results, warm):
            probs[i].append(p[w:])
            streams[i][0]._state = state      # the stream's last piece leaves its state
        got = [(streams[i][0], feats[i], p[0] if len(p) == 1 else np.concatenate(p)) for i, p in probs.items()]
        for i, b in zip(probs, _frames_from_many(got)):
            out[i] = b
    return out


def _frames_from_many(items: list[tuple["LipSync", np.ndarray, np.ndarray]]) -> list[FrameBlock]:
    """[(stream, new feature frames, the model's output for them)] -> each stream's
    :meth:`LipSync.frames_from`. Streams in the steady state of a live push (past their
    first hops, as many new hops and hops waiting in the noise filter, the same settings)
    take the decision and filter steps together when at least _MANY_STREAMS share them
    (_finish_many); the others, and every stream's output frames, go one by one."""
    out: list = [None] * len(items)
    groups: dict[tuple, list[int]] = {}
    for k, (ls, f, p) in enumerate(items):
        n = len(p)
        if (ls._round_key is not None and 0 < n and n + len(ls._filter._pending) <= _QUEUE_HOPS and n == len(f)
                and ls._peak_db is not None and len(ls._hop_probs) == 1 and ls.timeline.noise_filter
                and ls._steps >= ls.model.info.delay_hops):
            key = (n, len(ls._filter._pending), len(ls._hop_probs[0]), ls._round_key)
            groups.setdefault(key, []).append(k)
    done = set()
    for idx in groups.values():
        if len(idx) >= _MANY_STREAMS:
            _finish_many([items[k][0] for k in idx], [items[k][2] for k in idx])
            done.update(idx)
    for k, (ls, f, p) in enumerate(items):
        out[k] = ls._emit_frames(None) if k in done else ls.frames_from(f, p)
    return out


def _decide_rows(ls0: "LipSync", P: np.ndarray, silent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`LipSync._model_step`'s decision on (S, n, joint) model outputs of streams with
    ``ls0``'s settings and their (S, n) silence -> (canonical probabilities (S, n, 12) float32,
    mouth-set labels (S, n)). matmul over a stack runs the product slice by slice (bit-equal
    to one stream's)."""
    canon = np.matmul(P, ls0._to_canon)
    set_probs = canon if ls0._set_is_canon else np.matmul(P, ls0._to_set)
    canon = canon.astype(np.float32)
    if ls0._closed_gain != 1.0:
        set_probs[:, :, ls0._closed_index] *= ls0._closed_gain
    labels = set_probs.argmax(axis=2)                                    # (S, n)
    if ls0.timeline.rest_on_silence:
        labels[silent] = REST_CLASS
    return canon, labels


def _openings_rows(ls0: "LipSync", lv: np.ndarray, peak: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:meth:`LipSync._intensity_few` over every stream: (S, k, 2) float64 (log-energy, room
    floor) of final hops and (S,) recent peaks in dB -> ((S, k) mouth openings, the new peaks):
    the peak's decay a hop at a time, then the opening."""
    S, k = lv.shape[:2]
    db, floor = lv[:, :, 0] * DB_PER_LOG, lv[:, :, 1] * DB_PER_LOG
    decay = PEAK_DECAY_DB_PER_S * ls0.features_cfg.hop_ms / 1000.0
    peaks = np.empty((S, k))
    for i in range(k):
        q = peak - decay
        peak = np.where(q > db[:, i], q, db[:, i])
        peaks[:, i] = peak
    return _mouth_opening(db, peaks, floor), peak


def _finish_many(streams: list["LipSync"], probs: list[np.ndarray]) -> None:
    """:meth:`LipSync._model_step` then :meth:`LipSync._finalize_hops` (not final) of streams
    that share their settings, each with n new model outputs, n hops to decide and L0 hops
    waiting in the noise filter, on (streams, hops) arrays. The same operations as one stream's
    calls on each row: matmul over a stack runs the product slice by slice (bit-equal to one
    stream's), argmax, :meth:`NoiseFilter.push_many`, and the peak's decay with np.where for
    the conditionals before :func:`_mouth_opening`."""
    ls0, n = streams[0], len(probs[0])
    # _model_step (every stream past its first d steps: no output is skipped).
    levels, silent = [], []
    for ls in streams:
        ls._steps += n
        levels.append(ls._level.take(n))
        silent.append(ls._silent.take(n))
    canon, labels = _decide_rows(ls0, np.array(probs), np.array(silent, dtype=bool))
    # _finalize_hops: the noise filter, then the mouth opening of the hops it made final.
    decided = NoiseFilter.push_many([ls._filter for ls in streams], labels)     # (S, k)
    S, k = decided.shape
    before = np.array([ls._hop_probs[0] for ls in streams])              # (S, L0', classes)
    probs_all = np.concatenate([before, canon], axis=1)
    for ls, lv in zip(streams, levels):
        ls._hop_level.push(lv)
    if not k:
        for s, ls in enumerate(streams):
            ls._hop_probs = [probs_all[s]]
        return
    opening, peak = _openings_rows(ls0, np.array([ls._hop_level.take(k) for ls in streams], dtype=np.float64
                                                 ).reshape(S, k, 2),
                                   np.array([ls._peak_db for ls in streams], dtype=np.float64))
    for s, (ls, pk) in enumerate(zip(streams, peak.tolist())):
        ls._peak_db = pk
        ls._hop_probs = [probs_all[s, k:]]
        ls._append_final(decided[s], probs_all[s, :k], opening[s])


# Final hops a bank keeps per stream for the frames still to show (a frame at 12 fps spans 8.3
# hops; a round makes a few final).
_BANK_FINAL_HOPS = 16
# The banks of this process by their streams' settings and steady state: one is found again
# while any stream holds it.
_BANKS: "weakref.WeakValueDictionary[tuple, _Bank]" = weakref.WeakValueDictionary()
# A bank's arrays with a row per stream, and the axis the rows are on.
_BANK_ROWS = (("buf", 0), ("prev", 0), ("hist", 0), ("vhist", 0), ("level", 0), ("silent", 0), ("quiet", 0),
              ("since", 0), ("steps", 0), ("count", 0), ("h", 1), ("c", 1), ("hop_probs", 0), ("hop_level", 0),
              ("pend", 0), ("cur", 0), ("peak", 0), ("hops_final", 0), ("frames_out", 0), ("fin_labels", 0),
              ("fin_probs", 0), ("fin_intensity", 0), ("warm", 0), ("warm_rounds", 0))


def _bank_key(ls: "LipSync", x) -> tuple | None:
    """The bank a stream joins after its push of ``x``, when it is in the steady state of a live
    push at the model's rate (past its first hops, its deltas and noise filter filled, no hold
    pass, nothing to resample); None when it takes the stages one by one."""
    fs = ls._features
    if (ls._round_key is None or ls._bank is not None or type(x) is not np.ndarray or x.dtype != np.float32
            or x.ndim != 1 or not len(x) or not ls._same_rate or ls._finished or fs.finished or not fs.steady()
            or ls._hold.hold > 1 or not ls.timeline.noise_filter or ls._peak_db is None
            or ls._steps < ls.model.info.delay_hops or len(ls._hop_probs) != 1
            or len(ls._hop_level) != len(ls._hop_probs[0]) or len(ls._level) != len(ls._silent)
            or len(ls._final_labels) > _BANK_FINAL_HOPS or ls._final_start + len(ls._final_labels) != ls._hops_final
            or not windows_completed(len(fs._buf), len(x), fs.cfg)):
        return None
    return (ls._round_key, len(x), len(fs._buf), len(ls._level), len(ls._filter._pending), len(ls._hop_probs[0]))


def _join_banks(streams: list[tuple["LipSync", np.ndarray]]) -> None:
    """After a round taken stage by stage: streams now in a steady state join the bank of their
    key, or found one when at least _MANY_STREAMS share it."""
    joining: dict[tuple, list["LipSync"]] = {}
    for ls, x in streams:
        key = _bank_key(ls, x)
        if key is not None:
            joining.setdefault(key, []).append(ls)
    for key, members in joining.items():
        bank = _BANKS.get(key)
        if bank is not None and bank.members:
            bank.add(members)
        elif len(members) >= _MANY_STREAMS:
            _BANKS[key] = _Bank(key, members)


class _Bank:
    """Streams in the steady state of a live push (the same settings, pushes of m samples, the
    same queue lengths), their state as arrays with a row per stream between rounds: a round of
    them is the array stages' operations once, with no step per stream but the output blocks,
    so each gets exactly what its own pushes give. A stream's own fields are stale while it is
    here; anything that reads them first lets it go (:meth:`release`), writing them back."""

    def __init__(self, key: tuple, members: list["LipSync"]):
        ls0 = members[0]
        self.key, self.ls0, self.m = key, ls0, key[1]
        cfg = ls0.features_cfg
        self.n = windows_completed(key[2], self.m, cfg)                # hops a push finishes
        # Per-push steps of the counters in `count`: FeatureStream's samples, statics done, frames
        # emitted, first kept static; VoiceLevel's hops seen; LipSync's samples in and at the model rate.
        self.count_step = np.array([self.m, self.n, self.n, self.n, self.n, self.m, self.m], np.int64)
        # The model inputs of the last `ring` pushes (at least WARMUP_HOPS hops), a ring with
        # the next push's place at `pos`: a refresh's warm-up reads them once the stream leaves.
        self.ring, self.pos = -(-WARMUP_HOPS // self.n), 0
        self.members: list[LipSync] = []
        for name, _ in _BANK_ROWS:
            setattr(self, name, None)
        self.add(members)

    # --- members ---------------------------------------------------------------------------

    def add(self, members: list["LipSync"]) -> None:
        """Gathers the streams' state into new rows."""
        S, Q = len(members), _BANK_FINAL_HOPS
        fss = [ls._features for ls in members]
        fin_labels = np.zeros((S, Q), np.int64)
        fin_probs = np.zeros((S, Q, len(CANONICAL)), np.float32)
        fin_intensity = np.zeros((S, Q), np.float32)
        for r, ls in enumerate(members):
            k = len(ls._final_labels)
            if k:
                fin_labels[r, Q - k:], fin_probs[r, Q - k:] = ls._final_labels, ls._final_probs
                fin_intensity[r, Q - k:] = ls._final_intensity
        rows = dict(
            buf=np.array([fs._buf for fs in fss]), prev=np.array([fs._prev for fs in fss], np.float64),
            hist=np.array([fs._hist for fs in fss]), vhist=np.array([ls._voice._history() for ls in members]),
            level=np.array([ls._level.peek() for ls in members], np.float64).reshape(S, -1, 2),
            silent=np.array([ls._silent.peek() for ls in members], bool).reshape(S, -1),
            quiet=np.array([ls._quiet_run for ls in members], np.int64),
            since=np.array([ls._since_reset for ls in members], np.int64),
            steps=np.array([ls._steps for ls in members], np.int64),
            count=np.array([(fs._samples_in, fs._static_done, fs._emitted, fs._hist_start, ls._voice._seen,
                             ls._samples_in, ls._samples_model) for fs, ls in zip(fss, members)], np.int64),
            h=np.concatenate([ls._state[0] for ls in members], axis=1),
            c=np.concatenate([ls._state[1] for ls in members], axis=1),
            hop_probs=np.array([ls._hop_probs[0] for ls in members]),
            hop_level=np.array([ls._hop_level.peek() for ls in members], np.float64).reshape(S, -1, 2),
            pend=np.array([ls._filter._pending for ls in members], np.int64).reshape(S, -1),
            cur=np.array([ls._filter._current for ls in members], np.int64),
            peak=np.array([ls._peak_db for ls in members], np.float64),
            hops_final=np.array([ls._hops_final for ls in members], np.int64),
            frames_out=np.array([ls._frames_out for ls in members], np.int64),
            fin_labels=fin_labels, fin_probs=fin_probs, fin_intensity=fin_intensity,
            warm=np.zeros((S, self.ring, self.n, members[0].features_cfg.dim), np.float32),
            warm_rounds=np.zeros(S, np.int64))
        for name, axis in _BANK_ROWS:
            have = getattr(self, name)
            setattr(self, name, np.concatenate([have, rows[name]], axis=axis) if self.members else rows[name])
        for ls in members:
            ls._bank, ls._bank_row = self, len(self.members)
            self.members.append(ls)

    def release(self, members: list["LipSync"]) -> None:
        """Writes the streams' state back to them and drops their rows."""
        gone = set()
        for ls in members:
            if ls._bank is self:
                self._write_back(ls._bank_row, ls)
                gone.add(ls._bank_row)
        if not gone:
            return
        keep = np.array([r for r in range(len(self.members)) if r not in gone], np.int64)
        self._keep(keep)

    def _keep(self, keep: np.ndarray) -> None:
        """Keeps only the rows ``keep`` (in order), renumbering their streams."""
        for name, axis in _BANK_ROWS:
            setattr(self, name, np.take(getattr(self, name), keep, axis=axis))
        self.members = [self.members[r] for r in keep.tolist()]
        for r, ls in enumerate(self.members):
            ls._bank_row = r

    def _write_back(self, r: int, ls: "LipSync") -> None:
        """Row r's state into its stream's own fields, as its own pushes would have left them."""
        fs, v, Q = ls._features, ls._voice, _BANK_FINAL_HOPS
        (fs._samples_in, fs._static_done, fs._emitted, fs._hist_start, v._seen,
         ls._samples_in, ls._samples_model) = self.count[r].tolist()
        fs._buf, fs._prev, fs._hist = self.buf[r].copy(), float(self.prev[r]), self.hist[r].copy()
        v._hist, v._recent, v._queues_current = self.vhist[r].copy(), [], False
        ls._level, ls._silent = _HopQueue(self.level[r].tolist()), _HopQueue(self.silent[r].tolist())
        ls._quiet_run, ls._since_reset, ls._steps = int(self.quiet[r]), int(self.since[r]), int(self.steps[r])
        ls._state = (self.h[:, r:r + 1].copy(), self.c[:, r:r + 1].copy())
        ls._hop_probs, ls._hop_level = [self.hop_probs[r].copy()], _HopQueue(self.hop_level[r].tolist())
        ls._filter._pending, ls._filter._current = self.pend[r].tolist(), int(self.cur[r])
        ls._peak_db = float(self.peak[r])
        hops_final, frames_out = int(self.hops_final[r]), int(self.frames_out[r])
        ls._hops_final, ls._frames_out = hops_final, frames_out
        # The hops later frames can still show (what _emit_frames keeps), at most the bank's.
        start = max(hops_final - Q, min(int(ls._hop_of(frames_out)), hops_final))
        k = hops_final - start
        ls._final_start = start
        ls._final_labels = self.fin_labels[r, Q - k:].copy()
        ls._final_probs = self.fin_probs[r, Q - k:].copy()
        ls._final_intensity = self.fin_intensity[r, Q - k:].copy()
        # The pushes' model inputs, after those the stream had when it joined (all of them
        # once the ring has gone round: it holds the WARMUP_HOPS a refresh needs).
        rounds = int(self.warm_rounds[r])
        if rounds:
            got = min(rounds, self.ring)
            tail = self.warm[r, [(self.pos - got + j) % self.ring for j in range(got)]].reshape(got * self.n, -1)
            if rounds > self.ring:
                ls._warm_parts, ls._warm_len = [tail], len(tail)
            else:
                ls._warm_parts.append(tail)
                ls._warm_len += len(tail)
            if ls._warm_len >= 4 * WARMUP_HOPS:
                ls._warm_tail()
        ls._bank = None

    # --- a round ---------------------------------------------------------------------------

    def round(self, streams: list[tuple["LipSync", np.ndarray]], idx: list[int], out: list,
              pre: dict[int, tuple[np.ndarray, tuple[np.ndarray, np.ndarray]]]) -> None:
        """The push of the round's streams ``idx`` that are this bank's: fills ``out[i]`` for
        those it finishes. A stream absent from the round, or whose push is not m float32
        samples, is let go first (it takes the stages one by one); one whose push cuts its LSTM
        state (a pause, a refresh) is let go after its features and level, given in ``pre``."""
        m = self.m
        here: dict[int, int] = {}                                       # row -> round index
        for i in idx:
            x = streams[i][1]
            if type(x) is np.ndarray and x.dtype == np.float32 and x.ndim == 1 and len(x) == m:
                here[streams[i][0]._bank_row] = i
        if len(here) < _MANY_STREAMS:
            self.release(list(self.members))
            return
        rows = sorted(here)
        x = np.array([streams[here[r]][1] for r in rows])               # (S, m) float32
        good = np.isfinite(x).all(axis=1)                               # the others say what is wrong
        if len(rows) < len(self.members) or not good.all():
            # One release for the absent and the bad; the rows left keep their order.
            keep = {r for r, g in zip(rows, good.tolist()) if g}
            self.release([ls for r, ls in enumerate(self.members) if r not in keep])
            rows, x = sorted(keep), x[good]
            if len(rows) < _MANY_STREAMS:
                self.release(list(self.members))
                return
        order = [here[r] for r in rows]                                 # round index of each row now
        feats, lifted, silent = self._front(x)
        n = self.n
        run, cuts = _quiet_runs(self.quiet, self.since, silent, self.ls0._reset_hops)
        if cuts.any():
            cut_rows = np.flatnonzero(cuts).tolist()
            for r in cut_rows:
                pre[order[r]] = (feats[r], (lifted[r], silent[r]))
            self.release([self.members[r] for r in cut_rows])
            keep = ~cuts
            order = [i for i, c in zip(order, cuts.tolist()) if not c]
            feats, lifted, silent, run = feats[keep], lifted[keep], silent[keep], run[keep]
            if not order:
                return
        self.quiet = run
        self.since = self.since + n
        self.warm[:, self.pos] = lifted
        self.pos = (self.pos + 1) % self.ring
        self.warm_rounds = self.warm_rounds + 1
        for i, b in zip(order, self._back(lifted)):
            out[i] = b

    def _front(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(S, m) float32 samples -> (features (S, n, dim), the model's input (S, n, dim), silence
        (S, n)): push_windows_many, the features, push_static_many and _read_level_many on the rows."""
        ls0, S, n = self.ls0, len(x), self.n
        cfg = ls0.features_cfg
        buf, windows, _ = buffer_rows(self.buf, self.prev, x, cfg)
        self.prev = x[:, -1].astype(np.float64)
        self.buf = buf[:, n * cfg.hop:]
        static = ls0._features.static_features(windows)
        around = np.concatenate([self.hist, static], axis=1)
        self.hist = around[:, n:]
        feats = deltas_around(around, n, cfg.delta_frames, cfg.dim)
        self.count = self.count + self.count_step
        # The voice's and the room's level, the silence, and the level the model is given.
        energy = feats[:, :, LOG_ENERGY_INDEX].astype(np.float64)
        peak, floor, history = VoiceLevel.window_peaks(self.vhist, energy)
        self.vhist = history[:, n:]
        silent, lifted = _silence_and_lift(ls0, feats, energy, peak, floor)
        self.level = np.concatenate([self.level, np.stack([energy, floor], axis=2)], axis=1)
        self.silent = np.concatenate([self.silent, silent], axis=1)
        return feats, lifted, silent

    def _back(self, lifted: np.ndarray) -> list[FrameBlock]:
        """The model's input (S, n, dim) -> each row's frame block: the LSTM from the rows'
        states, _finish_many's steps, then _emit_frames."""
        ls0, n = self.ls0, self.n
        probs, (self.h, self.c) = ls0.model.run(lifted, (self.h, self.c))
        self.steps = self.steps + n
        new_level, new_silent = self.level[:, :n], self.silent[:, :n]
        self.level, self.silent = self.level[:, n:], self.silent[:, n:]
        canon, labels = _decide_rows(ls0, probs, new_silent)
        decided, self.cur, self.pend = NoiseFilter.decide_rows(ls0._filter.cfg, ls0._filter.closed_index,
                                                               self.pend, labels, self.cur)
        k = decided.shape[1]
        probs_all = np.concatenate([self.hop_probs, canon], axis=1)
        level_all = np.concatenate([self.hop_level, new_level], axis=1)
        self.hop_probs, self.hop_level = probs_all[:, k:], level_all[:, k:]
        if k:
            opening, self.peak = _openings_rows(ls0, level_all[:, :k], self.peak)
            self.fin_labels = np.concatenate([self.fin_labels[:, k:], decided], axis=1)
            self.fin_probs = np.concatenate([self.fin_probs[:, k:], probs_all[:, :k]], axis=1)
            self.fin_intensity = np.concatenate([self.fin_intensity[:, k:], opening], axis=1)
            self.hops_final = self.hops_final + k
        return self._emit()

    def _emit(self) -> list[FrameBlock]:
        """_emit_frames on every row: the frames whose hop is now final (the same float64
        arithmetic on arrays), read from the rows' last final hops."""
        fps, hop_ms, Q = self.ls0.fps, self.ls0.features_cfg.hop_ms, _BANK_FINAL_HOPS
        hf, k0 = self.hops_final, self.frames_out
        k_end = np.maximum(k0, np.ceil(hf * hop_ms * fps / 1000 - 0.5).astype(np.int64))
        while True:
            back = (k_end > k0) & (((k_end - 1) + 0.5) * 1000.0 / fps // hop_ms >= hf)
            if not back.any():
                break
            k_end = k_end - back
        while True:
            on = (k_end + 0.5) * 1000.0 / fps // hop_ms < hf
            if not on.any():
                break
            k_end = k_end + on
        count = k_end - k0
        self.frames_out = k_end
        starts = k0.tolist()
        total = int(count.sum())
        if not total:
            return [FrameBlock.empty(k) for k in starts]
        row = np.repeat(np.arange(len(k0)), count)
        first = np.cumsum(count) - count
        k = k0[row] + (np.arange(total) - first[row])
        rel = np.minimum(((k + 0.5) * 1000.0 / fps // hop_ms).astype(np.int64), hf[row] - 1) - (hf[row] - Q)
        labels, probs, intensity = self.fin_labels[row, rel], self.fin_probs[row, rel], self.fin_intensity[row, rel]
        ends = np.cumsum(count).tolist()
        out, a = [], 0
        for k0_s, b in zip(starts, ends):
            out.append(FrameBlock(k0_s, labels[a:b], probs[a:b], intensity[a:b]))
            a = b
        return out



def track_samples(samples: np.ndarray, sample_rate: int = 16000, fps: int = 24, mouth_set: str = "canonical",
                  model=None, timeline: TimelineConfig = TimelineConfig(), name: str = "") -> Track:
    """Track of in-memory audio, in any form :meth:`LipSync.push` takes."""
    ls = LipSync(sample_rate, fps, mouth_set, model, timeline)
    return _track(ls, FrameBlock.concat(_offline_blocks(ls, [samples])), name)


def _offline_blocks(ls: LipSync, blocks) -> list[FrameBlock]:
    """Feed audio blocks through ``ls`` as a stream would, but run the LSTM over up to
    ``BATCH_HOPS`` of features at a time, the pieces between long pauses side by side; gives
    exactly the stream's frames (the tests hold it to that)."""
    out: list[FrameBlock] = []
    parts: list[tuple[list[np.ndarray], bool]] = []   # pieces, each still in block-sized parts
    pending = 0
    for b in blocks:
        feats = ls.features_for(b)
        for k, (f, fresh, warm) in enumerate(ls._pieces(feats)):
            if k == 0 and parts:
                parts[-1][0].append(f)                 # the piece goes on from the last block
            else:
                parts.append(([f], fresh, warm))
        pending += len(feats)
        if pending >= BATCH_HOPS:
            out += _run_parts(ls, parts)
            parts, pending = [], 0
    out += _run_parts(ls, parts)
    out.append(ls.flush_block())
    return out


def _run_parts(ls: LipSync, parts) -> list[FrameBlock]:
    pieces = [(np.concatenate(fs), fresh, warm) for fs, fresh, warm in parts]
    return [ls.frames_from(f[warm:], p) for (f, _, warm), p in zip(pieces, ls._piece_probs(pieces))]


def _track(ls: LipSync, block: FrameBlock, name: str) -> Track:
    return Track(ls.fps, ls.mouth_set, ls.duration_ms, block.viseme, block.probabilities, block.intensity,
                 ls.lookahead_ms, ls.model.info.name, name)


def track_file(path: str | Path, fps: int = 24, mouth_set: str = "canonical", model=None,
               timeline: TimelineConfig = TimelineConfig(), check_silent: bool = True) -> Track:
    """Track of an audio file, decoded and processed block by block."""
    rate, blocks = iter_file_blocks(path)
    ls = LipSync(rate, fps, mouth_set, model, timeline)
    return _track(ls, FrameBlock.concat(_offline_blocks(ls, checked_blocks(path, blocks, ls, check_silent))), str(path))


def checked_blocks(path, blocks, ls: LipSync, check_silent: bool = True):
    """A file's blocks passed through; once they end, an AudioError naming ``path`` if they held
    no samples, less than one output frame, or (with ``check_silent``) no voice."""
    peak = 0.0
    for b in blocks:
        if len(b):
            peak = max(peak, float(b.max()), -float(b.min()))  # max |b| without a copy
        yield b
    if ls.duration_ms == 0:
        raise AudioError(f"{path}: contains no audio samples")
    # Before the silence check: one sample is too short to say anything of, silent or not.
    if n_output_frames(ls.duration_ms, ls.fps) == 0:
        raise AudioError(f"{path}: too short: {ls.duration_ms:.3g} ms of audio; one frame at "
                         f"{ls.fps} fps needs more than {500 / ls.fps:.1f} ms")
    if check_silent and peak < SILENT_PEAK:
        raise AudioError(f"{path}: is silent (peak {20 * np.log10(max(peak, 1e-12)):.0f} dBFS); "
                         "there is no voice to follow")
