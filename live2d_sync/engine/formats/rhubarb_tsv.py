"""Rhubarb Lip Sync's TSV: ``start<TAB>shape`` per cue, closed by a rest entry at the end."""
from __future__ import annotations

from typing import TextIO

from ..lipsync import Track
from ..visemes import REST
from .common import rhubarb_cues, seconds


def write_tsv(track: Track, f: TextIO) -> None:
    for s, _, v in rhubarb_cues(track):
        f.write(f"{seconds(s)}\t{v}\n")
    f.write(f"{seconds(track.duration_ms / 1000)}\t{REST[track.mouth_set]}\n")
