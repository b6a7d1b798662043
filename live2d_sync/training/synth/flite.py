"""Flite, driven through its command line; ``-psdur`` prints each phone's end time."""
from __future__ import annotations

import subprocess
from pathlib import Path

import soundfile as sf

from .base import Phones, SynthesisError, Voice, ends_to_phones

FLITE_VOICES = ("kal", "kal16", "awb", "rms", "slt")


def flite(text: str, out_wav: Path, voice: Voice) -> Phones:
    # flite's duration_stretch is a time scale: >1 is slower, so it is the inverse of the rate.
    stretch = 100.0 / voice.rate_pct
    cmd = ["flite", "-voice", voice.name, "-psdur", "--setf", f"duration_stretch={stretch:.3f}"]
    if voice.pitch_pct != 100:
        base_f0 = 100 if voice.name in ("kal", "kal16", "awb", "rms") else 160
        cmd += ["--setf", f"int_f0_target_mean={base_f0 * voice.pitch_pct / 100:.0f}"]
    cmd += ["-t", text, "-o", str(out_wav)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True)
    except (OSError, subprocess.SubprocessError) as e:
        raise SynthesisError(f"flite failed for voice {voice.name}: {e}") from e
    ends = []
    for tok in res.stdout.split():
        phone, _, t = tok.rpartition(":")
        if phone:
            ends.append((float(t), phone))
    return ends_to_phones(ends, sf.info(str(out_wav)).duration)


