"""Rig values per output frame (``.params.json``): ``fps``, ``rig``, ``names`` and ``frames``,
one row of values per output frame in the order of ``names`` (the avatar's names when a rig
config renames them), as :func:`~live2d_sync.engine.rigs.rig_track` computes them."""
from __future__ import annotations

import json
from typing import TextIO

from ..lipsync import Track
from ..rigs import RigConfig, rig_track

DECIMALS = 4
_ROWS_PER_WRITE = 4096


def write_params(track: Track, f: TextIO, rig: str | None = None, config: RigConfig | None = None) -> None:
    rig = rig or (config.rig if config and config.rig else "live2d")
    names, values = rig_track(track, rig, config)
    head = {"fps": track.fps, "rig": rig, "names": names, "duration": round(track.duration_ms / 1000, 3)}
    f.write(json.dumps(head)[:-1] + ', "frames": [\n')
    for a in range(0, len(values), _ROWS_PER_WRITE):
        rows = values[a:a + _ROWS_PER_WRITE].round(DECIMALS) + 0.0  # + 0.0: no -0.0
        f.write((",\n" if a else "") + ",\n".join(json.dumps(r) for r in rows.tolist()))
    f.write("\n]}\n")
