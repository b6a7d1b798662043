"""ARKit blendshapes in the layout of Live Link Face's CSV recordings, for the importers that
read them (Unreal's LiveLinkFaceImporter, Blender and Maya add-ons).

Columns as the app writes them: ``Timecode``, ``BlendShapeCount`` (61: the 52 blendshapes and
the 9 head and eye rotations), the 52 ARKit blendshapes in the app's order (note JawRight before
JawLeft and MouthRight before MouthLeft), then HeadYaw ... RightEyeRoll. The mouth columns come
from the arkit rig; every other column is 0. Timecode is the app's HH:MM:SS:FF.mmm (FF the frame
within the second at the track's fps, .mmm the sub-frame part: 000, frames being exact).
"""
from __future__ import annotations

from typing import TextIO

from ..lipsync import Track
from ..rigs import RigConfig, rig_names, rig_track

BLENDSHAPES = (
    "EyeBlinkLeft", "EyeLookDownLeft", "EyeLookInLeft", "EyeLookOutLeft", "EyeLookUpLeft", "EyeSquintLeft",
    "EyeWideLeft", "EyeBlinkRight", "EyeLookDownRight", "EyeLookInRight", "EyeLookOutRight", "EyeLookUpRight",
    "EyeSquintRight", "EyeWideRight", "JawForward", "JawRight", "JawLeft", "JawOpen", "MouthClose", "MouthFunnel",
    "MouthPucker", "MouthRight", "MouthLeft", "MouthSmileLeft", "MouthSmileRight", "MouthFrownLeft",
    "MouthFrownRight", "MouthDimpleLeft", "MouthDimpleRight", "MouthStretchLeft", "MouthStretchRight",
    "MouthRollLower", "MouthRollUpper", "MouthShrugLower", "MouthShrugUpper", "MouthPressLeft", "MouthPressRight",
    "MouthLowerDownLeft", "MouthLowerDownRight", "MouthUpperUpLeft", "MouthUpperUpRight", "BrowDownLeft",
    "BrowDownRight", "BrowInnerUp", "BrowOuterUpLeft", "BrowOuterUpRight", "CheekPuff", "CheekSquintLeft",
    "CheekSquintRight", "NoseSneerLeft", "NoseSneerRight", "TongueOut")
ROTATIONS = ("HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll", "RightEyeYaw",
             "RightEyePitch", "RightEyeRoll")
HEADER = ("Timecode", "BlendShapeCount") + BLENDSHAPES + ROTATIONS
BLEND_SHAPE_COUNT = len(BLENDSHAPES) + len(ROTATIONS)  # 61, as the app writes it
DECIMALS = 6


def timecode(frame: int, fps: int) -> str:
    """Live Link Face's HH:MM:SS:FF.mmm for an output frame, counted from 00:00:00:00.000."""
    s, ff = divmod(frame, fps)
    m, s = divmod(s, 60)
    h, m = divmod(m, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{ff:02d}.000"


def write_arkit_csv(track: Track, f: TextIO, rig: str | None = None, config: RigConfig | None = None) -> None:
    rig = rig or "arkit"
    asked = rig if rig != "arkit" else config.rig if config is not None and config.rig else "arkit"
    if asked != "arkit":
        raise ValueError(f"the Live Link Face CSV carries the arkit rig, not {asked!r}")
    if config is not None and (config.names or config.ranges):
        # The columns are ARKit's own names and 0..1 weights: renaming or rescaling would break them.
        config = type(config)(**{**config.__dict__, "names": {}, "ranges": {}})
    _, values = rig_track(track, "arkit", config)
    col = {n[0].upper() + n[1:]: j for j, n in enumerate(rig_names("arkit"))}
    where = [col.get(b) for b in BLENDSHAPES]
    zero = "0"
    f.write(",".join(HEADER) + "\n")
    rot = ",".join([zero] * len(ROTATIONS))
    rows = values.round(DECIMALS) + 0.0
    for k, r in enumerate(rows.tolist()):
        cells = [f"{r[j]:.{DECIMALS}f}" if j is not None else zero for j in where]
        f.write(f"{timecode(k, track.fps)},{BLEND_SHAPE_COUNT}," + ",".join(cells) + "," + rot + "\n")
