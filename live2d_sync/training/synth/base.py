"""What every synthesizer shares: the phone list it returns, its error, and a voice setting.

Each engine renders a sentence to a WAV file and returns the phones it spoke with their times,
``[(start_s, end_s, phone)]`` covering the file from 0 to its end, in the engines' own
lower-case radio/ARPAbet spelling (``pau``, ``ax``, ``ah``, ...), which
:mod:`live2d_sync.engine.visemes` understands.
"""
from __future__ import annotations

from dataclasses import dataclass

Phones = list[tuple[float, float, str]]


class SynthesisError(RuntimeError):
    pass


@dataclass(frozen=True)
class Voice:
    """One way of speaking: an engine, a voice of it, and a rate and pitch setting.

    ``rate_pct`` is speaking rate relative to the voice's own (100 = as shipped; 125 = faster);
    ``pitch_pct`` scales the mean pitch. Engines without a control for one ignore it.
    """

    engine: str
    name: str
    rate_pct: int = 100
    pitch_pct: int = 100

    @property
    def id(self) -> str:
        return f"{self.engine}-{self.name}-r{self.rate_pct}-p{self.pitch_pct}".replace("+", "_")


def ends_to_phones(ends: list[tuple[float, str]], duration_s: float) -> Phones:
    """Engine end-time lists -> contiguous segments from 0 to the end of the audio."""
    out: Phones = []
    start = 0.0
    for end, phone in ends:
        end = min(end, duration_s)
        if end > start:
            out.append((start, end, phone))
            start = end
    if duration_s > start:
        out.append((start, duration_s, "pau"))
    return out


