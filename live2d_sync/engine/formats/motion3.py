"""Live2D Cubism motions (``.motion3.json``, Version 3): one parameter curve per rig channel, for
a model's motion player or Cubism Editor's animation view.

The layout is Live2D's published one (CubismSpecs FileFormats/motion3.json.md): ``Meta`` with
the counts the SDK's CubismMotionJson allocates by, and ``Curves``, each a flat ``Segments``
array: the first point (t, value), then per segment its type and its end point. Every segment
here is linear (type 0), one per kept frame; runs of equal values keep only their two ends.
Counts are the SDK's: a curve's first point is one point, a linear, stepped or inverse-stepped
segment adds one, a bezier three.
"""
from __future__ import annotations

import json
from typing import TextIO

import numpy as np

from ..lipsync import Track
from ..rigs import RigConfig, rig_track

MOTION3_RIGS = ("live2d", "vowels")
# Seconds to 4 decimals (well under a frame at 60 fps), values to 3 (a thousandth of a
# parameter's range is below what a model shows).
TIME_DECIMALS = 4
VALUE_DECIMALS = 3


def _keys(times: list[float], values: np.ndarray) -> list[tuple[float, float]]:
    """(t, value) points with the inner points of runs of equal values dropped: linear
    interpolation between the kept points gives the same curve."""
    v = np.round(values.astype(np.float64), VALUE_DECIMALS)
    n = len(v)
    keep = np.ones(n, bool)
    if n > 2:
        keep[1:-1] = ~((v[1:-1] == v[:-2]) & (v[1:-1] == v[2:]))
    vals = v.tolist()
    return [(times[k], vals[k] + 0.0) for k in np.flatnonzero(keep).tolist()]


def motion3_dict(track: Track, rig: str = "live2d", config: RigConfig | None = None) -> dict:
    if rig not in MOTION3_RIGS:
        raise ValueError(f"a Cubism motion carries the {' or '.join(MOTION3_RIGS)} rig, not {rig!r}")
    names, values = rig_track(track, rig, config)
    fps = track.fps
    duration = round(track.duration_ms / 1000.0, TIME_DECIMALS)
    n = len(values)
    # Frame k's value from its start, k / fps; the last value held to the end of the audio.
    times = [round(k / fps, TIME_DECIMALS) for k in range(n)]
    if n == 0:
        times, values = [0.0], np.zeros((1, len(names)))
    if duration > times[-1]:
        times.append(duration)
        values = np.vstack([values, values[-1:]])
    curves = []
    segments = points = 0
    for j, name in enumerate(names):
        keys = _keys(times, values[:, j])
        flat: list[float] = [keys[0][0], keys[0][1]]
        for t, v in keys[1:]:
            flat += [0, t, v]
        curves.append({"Target": "Parameter", "Id": name, "Segments": flat})
        segments += len(keys) - 1
        points += len(keys)
    # A curve needs a segment; a zero-length track gets one from 0 to 0.
    for c in curves:
        if len(c["Segments"]) == 2:
            c["Segments"] += [0, c["Segments"][0], c["Segments"][1]]
            segments += 1
            points += 1
    meta = {"Duration": max(duration, times[-1]), "Fps": float(fps), "Loop": False, "AreBeziersRestricted": True,
            "CurveCount": len(curves), "TotalSegmentCount": segments, "TotalPointCount": points,
            "UserDataCount": 0, "TotalUserDataSize": 0}
    return {"Version": 3, "Meta": meta, "Curves": curves}


def write_motion3(track: Track, f: TextIO, rig: str | None = None, config: RigConfig | None = None) -> None:
    d = motion3_dict(track, rig or (config.rig if config and config.rig else "live2d"), config)
    # One curve a line: readable, and far smaller than an indented array of numbers.
    f.write('{\n"Version": 3,\n"Meta": ' + json.dumps(d["Meta"]) + ',\n"Curves": [\n')
    f.write(",\n".join(json.dumps(c) for c in d["Curves"]))
    f.write("\n]\n}\n")
