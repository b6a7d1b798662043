"""Track files in the formats animation tools read, one small writer per format (a module each).

Rhubarb's formats (``json``, ``tsv``, ``xml``) and Moho's switch data (``dat``) follow those
tools' own writers: times in seconds with two decimals, cues contiguous from 0 to the end of
the audio, a closing rest entry in TSV and DAT, 1-based frames in DAT. ``frames`` is the
project's own per-frame JSON for rigs that blend mouths instead of swapping them.

``motion3`` (a Live2D Cubism motion), ``params`` (rig values per frame as JSON) and ``csv``
(ARKit blendshapes in Live Link Face's CSV layout) carry a rig's values (engine/rigs.py,
docs/rigs.md): their writers take the rig and an optional per-avatar config.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Callable, TextIO

from ..lipsync import Track
from ..rigs import RigConfig
from .arkit_csv import write_arkit_csv
from .frames import write_frames
from .moho_dat import write_dat
from .motion3 import MOTION3_RIGS, write_motion3
from .params import write_params
from .rhubarb_json import write_json
from .rhubarb_tsv import write_tsv
from .rhubarb_xml import write_xml

FORMATS = ("json", "tsv", "xml", "dat", "frames", "motion3", "params", "csv")
EXTENSIONS = {"json": ".json", "tsv": ".tsv", "xml": ".xml", "dat": ".dat", "frames": ".frames.json",
              "motion3": ".motion3.json", "params": ".params.json", "csv": ".csv"}
# The formats that carry a rig's values, the rigs each can carry, and the rig each defaults to.
RIG_FORMATS = {"motion3": MOTION3_RIGS, "params": ("live2d", "vowels", "ovr", "arkit"), "csv": ("arkit",)}
DEFAULT_RIGS = {"motion3": "live2d", "params": "live2d", "csv": "arkit"}


def format_for(path: str | Path | None) -> str:
    """The format an output file's name asks for (``x.tsv`` -> tsv, ``x.frames.json`` ->
    frames); json for any other name, or none, as Rhubarb's default is."""
    name = Path(path).name.lower() if path else ""
    for fmt in sorted(FORMATS, key=lambda f: -len(EXTENSIONS[f])):  # .frames.json before .json
        if name.endswith(EXTENSIONS[fmt]):
            return fmt
    return "json"


WRITERS: dict[str, Callable[[Track, TextIO], None]] = {
    "json": write_json, "tsv": write_tsv, "xml": write_xml, "dat": write_dat, "frames": write_frames,
    "motion3": write_motion3, "params": write_params, "csv": write_arkit_csv}


def rig_for(fmt: str, rig: str | None = None, config: RigConfig | None = None) -> str | None:
    """The rig a format writes: ``rig`` if given, else the config's, else the format's default;
    None for the formats that carry no rig. ValueError if the format cannot carry that rig, or
    the config is for another."""
    if fmt not in RIG_FORMATS:
        return None
    chosen = rig or (config.rig if config is not None and config.rig else DEFAULT_RIGS[fmt])
    if chosen not in RIG_FORMATS[fmt]:
        raise ValueError(f"the {fmt} format carries the {' or '.join(RIG_FORMATS[fmt])} rig, not {chosen!r}")
    if config is not None:
        config.check(chosen)
    return chosen


def _write(track: Track, f: TextIO, fmt: str, rig: str | None, rig_config: RigConfig | None) -> None:
    if fmt in RIG_FORMATS:
        WRITERS[fmt](track, f, rig_for(fmt, rig, rig_config), rig_config)
    else:
        WRITERS[fmt](track, f)


def format_track(track: Track, fmt: str, rig: str | None = None, rig_config: RigConfig | None = None) -> str:
    """``rig`` and ``rig_config`` are for the rig formats (RIG_FORMATS); the others ignore them."""
    import io

    if fmt not in WRITERS:
        raise ValueError(f"unknown format {fmt!r} (choose one of {', '.join(FORMATS)})")
    buf = io.StringIO()
    _write(track, buf, fmt, rig, rig_config)
    return buf.getvalue()


def write_track(track: Track, path: str | Path, fmt: str, rig: str | None = None,
                rig_config: RigConfig | None = None) -> None:
    """Write atomically: a crash or Ctrl-C never leaves a half-written track behind."""
    if fmt not in WRITERS:
        raise ValueError(f"unknown format {fmt!r} (choose one of {', '.join(FORMATS)})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            _write(track, f, fmt, rig, rig_config)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
