"""Animation rules: small causal passes from the model's per-hop guesses to the frames shown.

Each pass is a small stateful object with ``reset()``, fed values in order and emitting final
values, so a live stream and a file run them identically. Every threshold says why it is what
it is. The passes, in order:

1. :class:`RestOnSilence` (hops): in silence the mouth rests, whatever the model says
   (:func:`silence_level` says what counts as silence, for loud and quiet voices alike).
2. :class:`NoiseFilter` (hops): a new shape is taken only once it has held for a few hops.
3. :class:`MinimumHold` (output frames): a shape, once shown, stays for a minimum time.

Resampling from 100 Hz hops to the output rate sits between 2 and 3 (in
:mod:`live2d_sync.engine.lipsync`).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

# The rest mouth is index 0 of every mouth set (Neutral, X, rest).
REST_CLASS = 0
# dB per unit of a log-energy (the natural log of a power).
DB_PER_LOG = 10.0 / np.log(10.0)
# A voice is at least this much louder than its room: a window whose loudest hop is less than
# this over its quietest holds no voice, only the room.
VOICE_OVER_FLOOR_DB = 20.0
# The noise filter decides fewer pending hops than this in a Python loop (a live push's few
# hops, where a dozen numpy calls cost more), more with arrays (a file's blocks of thousands).
_LOOP_HOPS = 64


@dataclass(frozen=True)
class TimelineConfig:
    rest_on_silence: bool = True
    # Frame energy below this (log of the summed squared samples of a 25 ms window, after
    # pre-emphasis) is below any voice: -65 dBFS RMS is quieter than breath noise on a close mic
    # and louder than digital silence, so only true silence and very quiet rooms fall under it
    # (see docs/experiments.md, silence level).
    silence_log_energy: float = float(np.log(400 * (10 ** (-65 / 20)) ** 2))
    # A quiet voice's closures and weak consonants fall under the fixed level, so where the
    # last ``voice_window_ms`` held a voice, a hop is silence only when it is also this many dB
    # under that voice's loudest hop; for voices at ordinary levels that is near the fixed
    # level. 0 keeps the fixed level alone (see docs/experiments.md, silence level).
    silence_below_voice_db: int = 55
    # The voice's level is its loudest hop over this window and the room's its quietest. Long
    # enough to hold a phrase's loudest syllable through its closures and pauses, and to span a
    # pause or a stop closure (at the room's own level) in any phrase; short enough that after
    # a few seconds of silence the fixed level alone decides again, and to follow a fan
    # switched on. The mouth's opening is read over the same room level.
    voice_window_ms: int = 3000
    # Before the model: bring the voice's level-dependent features to the level it trained at
    # (lipsync.match_voice_level). Not a timeline pass, but switched with them.
    match_voice_level: bool = True
    # Scales the closed mouth's probability before the per-hop decision, trading closure
    # recall against false closures. None: the factor stored with the model (measured for it).
    closed_gain: float | None = None
    noise_filter: bool = True
    # The paper's filter: a new viseme counts once it holds for 3 predictions (30 ms). Shorter
    # flickers are the model hesitating between neighbours, not the mouth moving.
    filter_hops: int = 3
    # Closures (M, B, P) last 40-80 ms and a missed one is what viewers notice first, so they
    # pass the filter sooner.
    closed_filter_hops: int = 2
    min_hold: bool = True
    # Shapes shorter than about 50 ms read as flicker. At 12 and 24 fps one frame already lasts
    # that long, so the hold acts at 30 fps (2 frames) and 60 fps (3). The paper's longer hold
    # (2 frames at 24 fps, 83 ms) delays the shape after every short one (see
    # docs/experiments.md, minimum hold).
    min_hold_ms: int = 50
    # A closure may cut a hold short: a lips-together frame is worth more than a steady frame.
    closed_breaks_hold: bool = True

    @property
    def filter_lookahead_hops(self) -> int:
        """Hops after a hop that the noise filter waits for before that hop is final."""
        return (self.filter_hops - 1) if self.noise_filter else 0

    def hold_frames(self, fps: int) -> int:
        return max(1, round(self.min_hold_ms * fps / 1000)) if self.min_hold else 1


def window_extremes(values: np.ndarray, w: int, fn: np.ufunc) -> np.ndarray:
    """``fn`` (``np.fmax`` or ``np.fmin``) of each run of ``w`` consecutive values:
    (m,) -> (m - w + 1,). NaN counts as no value, as in a history not filled yet.

    Van Herk / Gil-Werman: a prefix and a suffix pass over blocks of ``w``, so about 3
    comparisons per value whatever ``w`` is, where a (m, w) window view makes ``w``. Exact:
    only comparisons, so any chunking gives the same values.
    """
    n = len(values) - w + 1
    if n <= 0:
        return np.zeros(0)
    blocks = np.concatenate([values, np.full(-len(values) % w, np.nan)]).reshape(-1, w)
    prefix = fn.accumulate(blocks, axis=1).ravel()
    suffix = fn.accumulate(blocks[:, ::-1], axis=1)[:, ::-1].ravel()
    return fn(suffix[:n], prefix[w - 1:w - 1 + n])


# A stream's pushes of up to this many hops go through monotonic queues (a few Python steps a
# hop, cheaper for a live push of 2 hops than a numpy pass over each 3 s window); longer runs,
# a file's blocks, through window_extremes (see docs/experiments.md, streaming passes).
_QUEUE_HOPS = 64


class VoiceLevel:
    """Per hop, the loudest and the quietest log-energy of the ``window_hops`` hops ending there
    (of the stream so far, until that many have passed): the voice's level and the room's.
    Causal, with ``reset()``: chunking changes no value (both paths only compare)."""

    def __init__(self, window_hops: int):
        self.window_hops = max(1, window_hops)
        self.reset()

    def reset(self) -> None:
        self._hist = np.full(self.window_hops - 1, np.nan)   # the hops before the next one
        self._recent: list[float] = []                        # hops taken since _hist was updated
        self._seen = 0                                        # hops so far
        # (hop, value) of the window's candidates for its max / min, oldest first; rebuilt
        # from _hist after a long run went the array way.
        self._top: deque[tuple[int, float]] = deque()
        self._bottom: deque[tuple[int, float]] = deque()
        self._queues_current = True

    def _history(self) -> np.ndarray:
        """``_hist`` with the hops the queues took since it was last brought up to date (a
        live push's few hops skip the copy of the 3 s window: only the array way reads it)."""
        if self._recent:
            keep = self.window_hops - 1
            ext = np.concatenate([self._hist, self._recent])
            self._hist = ext[len(ext) - keep:]
            self._recent = []
        return self._hist

    def _rebuild_queues(self) -> None:
        """The queues pushing the history hop by hop would leave, from array passes (a stream
        of a server's round leaves the array way for a push now and then). A hop stays in the
        max queue when no later hop is >= it (that one pops it), in the min queue when none is
        <=; the NaN before a stream's first hops never enters, and no hop of the history has
        left the window."""
        hist = self._history()
        first = self._seen - len(hist)
        later_hi, later_lo = np.full(len(hist), np.nan), np.full(len(hist), np.nan)
        if len(hist) > 1:
            later_hi[:-1] = np.fmax.accumulate(hist[:0:-1])[::-1]   # max of hist[k + 1:], NaN ignored
            later_lo[:-1] = np.fmin.accumulate(hist[:0:-1])[::-1]
        known = hist == hist
        top = np.flatnonzero(known & ~(later_hi >= hist))
        bottom = np.flatnonzero(known & ~(later_lo <= hist))
        self._top = deque(zip((top + first).tolist(), hist[top].tolist()))
        self._bottom = deque(zip((bottom + first).tolist(), hist[bottom].tolist()))
        self._queues_current = True

    def push_values(self, values: list[float]) -> list[tuple[float, float]]:
        """The queue way on Python floats (up to ``_QUEUE_HOPS`` of them): [(peak, floor)]."""
        if not self._queues_current:
            self._rebuild_queues()
        # The monotonic queues a hop at a time, inline: a call per hop costs as much as its work.
        top, bottom, w, i = self._top, self._bottom, self.window_hops, self._seen
        pairs = []
        for v in values:
            while top and top[-1][1] <= v:
                top.pop()
            top.append((i, v))
            if top[0][0] <= i - w:
                top.popleft()
            while bottom and bottom[-1][1] >= v:
                bottom.pop()
            bottom.append((i, v))
            if bottom[0][0] <= i - w:
                bottom.popleft()
            pairs.append((top[0][1], bottom[0][1]))
            i += 1
        self._seen = i
        self._recent += values
        if len(self._recent) >= 4 * self.window_hops:
            self._history()
        return pairs

    @staticmethod
    def push_many(levels: list["VoiceLevel"], log_energy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Each of ``levels`` (the same window) pushed its row of (S, n) float64 ``log_energy``
        -> (peak (S, n), floor (S, n)), the values and state each one's own call gives (only
        comparisons). The (S, w - 1 + n) history is reduced once over the part every new hop's
        window shares (window_extremes' block passes cost far more on many short rows)."""
        peak, floor, x = VoiceLevel.window_peaks(np.array([v._history() for v in levels]), log_energy)
        n = log_energy.shape[1]
        for v, row in zip(levels, x):
            v._hist = row[n:]
            v._seen += n
            v._queues_current = False
        return peak, floor

    @staticmethod
    def window_peaks(history: np.ndarray, log_energy: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`push_many` on arrays: (S, w - 1) histories and (S, n) new hops -> (peak (S, n),
        floor (S, n), the (S, w - 1 + n) history with them; its last w - 1 columns are the next)."""
        S, n = log_energy.shape
        w = history.shape[1] + 1
        x = np.concatenate([history, log_energy], axis=1)
        # The window of new hop j is x[:, j:j + w]: all n share x[:, n - 1:w]; the rest is a
        # running max (min) from the left edge's side and from the right's.
        core_hi, core_lo = np.fmax.reduce(x[:, n - 1:w], axis=1), np.fmin.reduce(x[:, n - 1:w], axis=1)
        peak, floor = np.empty((S, n)), np.empty((S, n))
        peak[:, 0], floor[:, 0] = core_hi, core_lo
        if n > 1:
            left, right = x[:, :n - 1][:, ::-1], x[:, w:]
            lh = np.fmax.accumulate(left, axis=1)[:, ::-1]     # lh[:, j] = max x[:, j:n - 1]
            ll = np.fmin.accumulate(left, axis=1)[:, ::-1]
            rh, rl = np.fmax.accumulate(right, axis=1), np.fmin.accumulate(right, axis=1)  # x[:, w:w + j + 1]
            peak[:, 0], floor[:, 0] = np.fmax(core_hi, lh[:, 0]), np.fmin(core_lo, ll[:, 0])
            for j in range(1, n):
                hi, lo = np.fmax(core_hi, rh[:, j - 1]), np.fmin(core_lo, rl[:, j - 1])
                if j < n - 1:
                    hi, lo = np.fmax(hi, lh[:, j]), np.fmin(lo, ll[:, j])
                peak[:, j], floor[:, j] = hi, lo
        return peak, floor, x

    def __call__(self, log_energy: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(n,) log-energy -> (peak (n,), floor (n,))."""
        e = np.asarray(log_energy, dtype=np.float64)
        n, w = len(e), self.window_hops
        if n <= _QUEUE_HOPS:
            pairs = self.push_values(e.tolist())
            return np.array([p for p, _ in pairs]), np.array([f for _, f in pairs])
        ext = np.concatenate([self._history(), e])
        self._queues_current = False
        out = window_extremes(ext, w, np.fmax), window_extremes(ext, w, np.fmin)
        self._hist = ext[n:]
        self._seen += n
        return out


def voice_heard(peak: np.ndarray, floor: np.ndarray) -> np.ndarray:
    """(n,) loudest and quietest log-energy of each hop's window -> (n,) whether it held a
    voice: its loudest hop ``VOICE_OVER_FLOOR_DB`` over its quietest, not only the room."""
    return peak - floor >= VOICE_OVER_FLOOR_DB / DB_PER_LOG


def silence_level(peak: np.ndarray, floor: np.ndarray, cfg: TimelineConfig) -> np.ndarray:
    """(n,) (or any shape) loudest and quietest log-energy of each hop's window (:class:`VoiceLevel`) -> (n,)
    the log-energy under which that hop is silence: the fixed level, or lower where the window
    held a voice (its loudest hop ``VOICE_OVER_FLOOR_DB`` over its quietest) that was quiet
    (see ``TimelineConfig.silence_below_voice_db``)."""
    fixed = cfg.silence_log_energy
    if cfg.silence_below_voice_db <= 0:
        return np.full(np.shape(peak), fixed)
    return np.where(voice_heard(peak, floor), np.minimum(peak - cfg.silence_below_voice_db / DB_PER_LOG, fixed), fixed)


class RestOnSilence:
    """Silent hops (under :func:`silence_level`) show the rest mouth, whatever the model said."""

    def __init__(self, cfg: TimelineConfig):
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def __call__(self, labels: np.ndarray, silent: np.ndarray) -> np.ndarray:
        if not self.cfg.rest_on_silence:
            return labels
        out = labels.copy()
        out[silent] = REST_CLASS
        return out


class NoiseFilter:
    """Keeps the current label until a different one has held ``filter_hops`` hops.

    Labels are indices of one mouth set; ``closed_index`` is that set's closed mouth. Hop ``i``
    is final once hops up to ``i + filter_hops - 1`` are known; a run that holds long enough
    takes effect from its first hop, so the filter delays decisions, not timing.
    """

    def __init__(self, cfg: TimelineConfig, closed_index: int):
        self.cfg = cfg
        self.closed_index = closed_index
        self.reset()

    def reset(self) -> None:
        self._current = REST_CLASS
        self._pending: list[int] = []

    def _decide(self, final: bool) -> np.ndarray:
        """Labels of the pending hops that are final (at the end, of all of them)."""
        if len(self._pending) < _LOOP_HOPS:
            return np.array(self._decide_loop(final), dtype=np.int64)
        return self._decide_arrays(final)

    def _decide_loop(self, final: bool) -> list[int]:
        p, out, look = self._pending, [], self.cfg.filter_hops
        i = 0
        while i < len(p) and (len(p) - i >= look or final):
            head = p[i]
            if head != self._current:
                need = self.cfg.closed_filter_hops if head == self.closed_index else self.cfg.filter_hops
                run = 0
                for v in p[i:i + max(need, 0)]:
                    if v != head:
                        break
                    run += 1
                # At the very end a run cut short by the end of the audio still counts.
                if run >= need or (final and run == len(p) - i):
                    self._current = head
            out.append(self._current)
            i += 1
        del p[:i]
        return out

    def _decide_arrays(self, final: bool) -> np.ndarray:
        """:meth:`_decide_loop` on arrays, for the thousands of hops of a file's block."""
        p = np.array(self._pending, dtype=np.int64)
        n_all = len(p)
        n = n_all if final else min(n_all, max(0, n_all - self.cfg.filter_hops + 1))
        if not n:
            return np.zeros(0, np.int64)
        # Length of the run of equal labels starting at each hop, to the end of the pending ones.
        run_ends = np.append(np.flatnonzero(p[1:] != p[:-1]) + 1, n_all)
        i = np.arange(n)
        run = run_ends[np.searchsorted(run_ends, i, side="right")] - i
        need = np.where(p[:n] == self.closed_index, self.cfg.closed_filter_hops, self.cfg.filter_hops)
        takes = run >= need
        if final:
            takes |= run == n_all - i
        # Taking a hop's label when it already is the current one changes nothing, so the
        # label shown is that of the last hop so far that passed, or the current one.
        last = np.maximum.accumulate(np.where(takes, i, -1))
        out = np.where(last >= 0, p[np.maximum(last, 0)], self._current).astype(np.int64)
        self._current = int(out[-1])
        del self._pending[:n]
        return out

    def push(self, labels: np.ndarray) -> np.ndarray:
        if not self.cfg.noise_filter:
            return labels
        self._pending += np.asarray(labels).tolist()
        return self._decide(False)

    @staticmethod
    def push_many(filters: list["NoiseFilter"], labels: np.ndarray) -> np.ndarray:
        """Each of ``filters`` (the same settings, on, as many hops pending) pushed its row of
        (S, n) ``labels`` -> (S, k) labels made final, the values and state each one's own
        :meth:`push` gives: :meth:`_decide_loop`'s steps a hop at a time over every filter."""
        f0, S = filters[0], len(filters)
        pend = np.array([f._pending for f in filters], dtype=np.int64).reshape(S, -1)
        out, cur, rest = NoiseFilter.decide_rows(f0.cfg, f0.closed_index, pend, labels,
                                                 np.array([f._current for f in filters], dtype=np.int64))
        for f, c, r in zip(filters, cur.tolist(), rest.tolist()):
            f._current, f._pending = c, r
        return out

    @staticmethod
    def decide_rows(cfg: TimelineConfig, ci: int, pending: np.ndarray, labels: np.ndarray, cur: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """:meth:`push_many` on arrays: (S, L0) labels pending, (S, n) new ones and (S,) current
        labels -> ((S, k) labels made final, the current labels, (S, L0 + n - k) still pending)."""
        S = len(pending)
        pend = np.concatenate([pending, labels], axis=1)
        L = pend.shape[1]
        k = max(0, L - cfg.filter_hops + 1)
        out = np.empty((S, k), np.int64)
        need, need_closed = max(cfg.filter_hops, 0), max(cfg.closed_filter_hops, 0)
        # held[j][:, i]: the j hops from hop i all equal hop i's label, for every hop i < k at
        # once; a need past the known hops is not met (the loop would count a shorter run).
        head = pend[:, :k]
        held, run = [np.ones((S, k), bool)], np.ones((S, k), bool)
        for j in range(1, max(need, need_closed) + 1):
            known = min(k, max(0, L - (j - 1)))          # hops i with i + j - 1 < L
            step = np.zeros((S, k), bool)
            step[:, :known] = pend[:, j - 1:j - 1 + known] == head[:, :known]
            run = run & step
            held.append(run)
        met = np.where(head == ci, held[need_closed], held[need])
        for i in range(k):
            cur = np.where((head[:, i] != cur) & met[:, i], head[:, i], cur)
            out[:, i] = cur
        return out, cur, pend[:, k:]

    def flush(self) -> np.ndarray:
        if not self.cfg.noise_filter:
            return np.zeros(0, dtype=np.int64)
        return self._decide(True)


class MinimumHold:
    """At the output rate: after a change, the new shape stays ``hold_frames`` frames."""

    def __init__(self, cfg: TimelineConfig, fps: int):
        self.cfg = cfg
        self.hold = cfg.hold_frames(fps)
        self.reset()

    def reset(self) -> None:
        self._current = REST_CLASS
        self._age = 10 ** 9  # frames since the last change

    def push(self, labels: np.ndarray, closed: np.ndarray) -> np.ndarray:
        """``labels``: a mouth-set index per frame; ``closed``: whether it is the closed mouth."""
        if self.hold <= 1:
            return labels
        out = np.empty_like(labels)
        for i, (v, c) in enumerate(zip(labels.tolist(), closed.tolist())):
            if v != self._current and (self._age >= self.hold or (c and self.cfg.closed_breaks_hold)):
                self._current, self._age = v, 0
            self._age += 1
            out[i] = self._current
        return out
