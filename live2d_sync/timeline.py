"""Animation rules: small causal passes from the model's per-hop guesses to the frames shown.

Each pass is a small stateful object with ``reset()``, fed values in order and emitting final
values, so a live stream and a file run them identically. Every threshold says why it is what
it is. The passes, in order:

1. :class:`RestOnSilence` (hops): below the noise floor the mouth rests, whatever the model says.
2. :class:`NoiseFilter` (hops): a new shape is taken only once it has held for a few hops.
3. :class:`MinimumHold` (output frames): a shape, once shown, stays for a minimum time.

Resampling from 100 Hz hops to the output rate sits between 2 and 3 (in :mod:`lipsync`).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

# The rest mouth is index 0 of every mouth set (Neutral, X, rest).
REST_CLASS = 0


@dataclass(frozen=True)
class TimelineConfig:
    rest_on_silence: bool = True
    # Frame energy below this (log of the summed squared samples of a 25 ms window, after
    # pre-emphasis) is below any voice: -65 dBFS RMS is quieter than breath noise on a close mic
    # and louder than digital silence, so only true silence and very quiet rooms fall under it.
    # At -60 it scored lower on real speech on every measure (README: post-processing).
    silence_log_energy: float = float(np.log(400 * (10 ** (-65 / 20)) ** 2))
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
    # that long, so the hold acts at 30 fps (2 frames) and 60 fps (3). The paper's 2 frames at
    # 24 fps (83 ms) cost 4 points of strict accuracy on real speech here
    # (README: post-processing), delaying the shape after every short one.
    min_hold_ms: int = 50
    # A closure may cut a hold short: a lips-together frame is worth more than a steady frame.
    closed_breaks_hold: bool = True

    @property
    def filter_lookahead_hops(self) -> int:
        """Hops after a hop that the noise filter waits for before that hop is final."""
        return (self.filter_hops - 1) if self.noise_filter else 0

    def hold_frames(self, fps: int) -> int:
        return max(1, round(self.min_hold_ms * fps / 1000)) if self.min_hold else 1


class RestOnSilence:
    def __init__(self, cfg: TimelineConfig):
        self.cfg = cfg

    def reset(self) -> None:
        pass

    def __call__(self, labels: np.ndarray, log_energy: np.ndarray) -> np.ndarray:
        if not self.cfg.rest_on_silence:
            return labels
        out = labels.copy()
        out[log_energy < self.cfg.silence_log_energy] = REST_CLASS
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
        self._pending: deque[int] = deque()

    def _need(self, label: int) -> int:
        return self.cfg.closed_filter_hops if label == self.closed_index else self.cfg.filter_hops

    def _decide(self, final: bool) -> list[int]:
        out = []
        look = self.cfg.filter_hops
        while self._pending and (len(self._pending) >= look or final):
            head = self._pending[0]
            if head != self._current:
                need = self._need(head)
                run = 0
                for v in self._pending:
                    if v != head or run >= need:
                        break
                    run += 1
                # At the very end a run cut short by the end of the audio still counts.
                if run >= need or (final and run == len(self._pending)):
                    self._current = head
            out.append(self._current)
            self._pending.popleft()
        return out

    def push(self, labels: np.ndarray) -> np.ndarray:
        if not self.cfg.noise_filter:
            return labels
        self._pending.extend(int(v) for v in labels)
        return np.array(self._decide(False), dtype=np.int64)

    def flush(self) -> np.ndarray:
        if not self.cfg.noise_filter:
            return np.zeros(0, dtype=np.int64)
        return np.array(self._decide(True), dtype=np.int64)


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
