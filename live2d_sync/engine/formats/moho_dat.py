"""Moho (Anime Studio) switch data: ``MohoSwitch1``, then a ``frame shape`` line per change."""
from __future__ import annotations

from typing import TextIO

from ..lipsync import Track
from ..visemes import REST


def write_dat(track: Track, f: TextIO) -> None:
    """Moho switch data: a line per change, ``frame shape``, frames 1-based at the track's fps."""
    f.write("MohoSwitch1\n")
    names, v = track.names, track.viseme
    last = None
    for k in range(len(v)):
        if k == 0 or v[k] != v[k - 1]:
            f.write(f"{k + 1} {names[v[k]]}\n")
            last = k + 1
    end = len(v) + 1
    if last is not None and end == last:
        end += 1
    f.write(f"{end} {REST[track.mouth_set]}\n")
