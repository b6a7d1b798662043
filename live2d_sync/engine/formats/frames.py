"""The project's own per-frame JSON: every output frame's shape, the 12 canonical probabilities
and the intensity, for rigs that blend mouths instead of swapping them."""
from __future__ import annotations

import json
from functools import lru_cache
from typing import TextIO

import numpy as np

from ..lipsync import Track
from ..visemes import CANONICAL
from .common import sound_file

# Frames per write in the frames format, so hours of audio need no big string.
_FRAMES_PER_WRITE = 4096


@lru_cache(maxsize=None)
def _spellings(decimals: int, as_repr: bool) -> list[str]:
    """q / 10 ** decimals for q in 0..10 ** decimals, written as :func:`_spelled` writes it."""
    scale = 10 ** decimals
    if as_repr:
        return [repr(round(q / scale, decimals)) for q in range(scale + 1)]
    return [f"{q / scale:.{decimals}f}" for q in range(scale + 1)]


def _spelled(values: np.ndarray, decimals: int, as_repr: bool, look_up: bool) -> list[str]:
    """Float32 values rounded to ``decimals`` places (up to 4) and written as f"{v:.Nf}" writes
    them, or with ``as_repr`` as repr(round(v, N)) does.

    Formatting the numbers one by one is most of the frames format's cost. ``look_up`` reads
    values in [0, 1] from a table instead: a float32 times 10 ** N is exact in float64 and rint
    rounds it half to even, as Python's formatting and round() do, so the strings are the same.
    The table costs as much as formatting its 10 ** N + 1 entries, so it is for long tracks.
    """
    v = np.asarray(values, np.float64).reshape(-1)
    if look_up and not np.signbit(v).any() and (v <= 1.0).all():
        table = _spellings(decimals, as_repr)
        return list(map(table.__getitem__, np.rint(v * 10.0 ** decimals).astype(np.int64).tolist()))
    if as_repr:
        return [repr(round(x, decimals)) for x in v.tolist()]
    return [f"{x:.{decimals}f}" for x in v.tolist()]


def write_frames(track: Track, f: TextIO) -> None:
    """One entry per output frame."""
    head = {"model": {"name": track.model_name, "lookahead_ms": track.lookahead_ms},
            "soundFile": sound_file(track), "duration": round(track.duration_ms / 1000, 3),
            "fps": track.fps, "mouth_set": track.mouth_set}
    f.write(json.dumps(head)[:-1] + ', "frames": [\n')
    names = [json.dumps(n) for n in track.names]
    entry = ('{"frame": %d, "t": %r, "viseme": %s, "probabilities": {'
             + ", ".join(json.dumps(c).replace("%", "%%") + ": %s" for c in CANONICAL)
             + '}, "intensity": %s}')
    per = len(CANONICAL)
    n, fps = len(track.viseme), track.fps
    viseme = track.viseme.tolist()
    look_up = n > 10 ** 4
    for a in range(0, n, _FRAMES_PER_WRITE):
        b = min(n, a + _FRAMES_PER_WRITE)
        # "{:.4f}" rounds correctly, as round(v, 4) in Frame.to_dict does, so the file's
        # numbers read back equal to a live stream's.
        probs = _spelled(track.probabilities[a:b], 4, False, look_up)
        intensity = _spelled(track.intensity[a:b], 3, True, look_up)
        f.write((",\n" if a else "") + ",\n".join(
            entry % (k, round((k + 0.5) / fps, 6), names[viseme[k]],
                     *probs[(k - a) * per:(k - a + 1) * per], intensity[k - a])
            for k in range(a, b)))
    f.write("\n]}\n")
