"""Rhubarb Lip Sync's XML: ``<rhubarbResult>`` with metadata and ``<mouthCue>`` elements."""
from __future__ import annotations

from typing import TextIO

from ..lipsync import Track
from ..visemes import REST
from .common import escape_xml, rhubarb_cues, seconds, sound_file


def write_xml(track: Track, f: TextIO) -> None:
    f.write('<?xml version="1.0" encoding="utf-8"?>\n<rhubarbResult>\n  <metadata>\n')
    f.write(f"    <soundFile>{escape_xml(sound_file(track))}</soundFile>\n")
    f.write(f"    <duration>{seconds(track.duration_ms / 1000)}</duration>\n  </metadata>\n  <mouthCues>\n")
    for s, e, v in rhubarb_cues(track) or [(0.0, 0.0, REST[track.mouth_set])]:
        f.write(f'    <mouthCue start="{seconds(s)}" end="{seconds(e)}">{escape_xml(v)}</mouthCue>\n')
    f.write("  </mouthCues>\n</rhubarbResult>\n")
