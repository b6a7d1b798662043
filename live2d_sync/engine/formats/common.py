"""What the Rhubarb-style writers share: its time format and its cue list."""
from __future__ import annotations

from pathlib import Path

from ..lipsync import Track, rounded


def seconds(t: float) -> str:
    """Rhubarb's duration format: seconds with two decimals."""
    return f"{t:.2f}"


def escape_xml(text: str) -> str:
    """XML character data, as xml.sax.saxutils.escape writes it (importing that module pulls in
    urllib, http.client and ssl, which every export would pay for at start-up)."""
    return text.replace("&", "&amp;").replace(">", "&gt;").replace("<", "&lt;")


def sound_file(track: Track) -> str:
    return str(Path(track.sound_file).resolve()) if track.sound_file else ""


def rhubarb_cues(track: Track):
    # Rhubarb cues are on a 10 ms grid; rounding our frame boundaries to it can make a
    # one-frame cue at 60 fps collapse, so empty cues are merged away.
    cues = track.cues()
    if not cues:
        return []
    starts, ends, values = zip(*cues)
    out = []
    for s2, e2, v in zip(rounded(starts, 2), rounded(ends, 2), values):
        if out and (e2 <= s2 or out[-1][2] == v):
            last = out[-1]
            if e2 > last[1]:
                out[-1] = (last[0], e2, last[2])
            continue
        out.append((s2, e2, v))
    out[0] = (0.0, out[0][1], out[0][2])
    return out
