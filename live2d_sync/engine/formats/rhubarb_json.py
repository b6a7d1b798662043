"""Rhubarb Lip Sync's JSON: metadata, then contiguous ``mouthCues`` with times in seconds."""
from __future__ import annotations

import json
from typing import TextIO

from ..lipsync import Track
from ..visemes import REST
from .common import rhubarb_cues, seconds, sound_file


def write_json(track: Track, f: TextIO) -> None:
    f.write("{\n  \"metadata\": {\n")
    f.write(f"    \"soundFile\": {json.dumps(sound_file(track))},\n")
    f.write(f"    \"duration\": {seconds(track.duration_ms / 1000)}\n  }},\n  \"mouthCues\": [\n")
    cues = rhubarb_cues(track) or [(0.0, 0.0, REST[track.mouth_set])]
    names = {v: json.dumps(v) for v in {c[2] for c in cues}}
    f.write(",\n".join(f"    {{ \"start\": {s:.2f}, \"end\": {e:.2f}, \"value\": {names[v]} }}"
                       for s, e, v in cues))
    f.write("\n  ]\n}\n")
