"""Track files in the formats animation tools read, one small writer per format, and batch export.

Rhubarb's formats (``json``, ``tsv``, ``xml``) and Moho's switch data (``dat``) follow those
tools' own writers: times in seconds with two decimals, cues contiguous from 0 to the end of
the audio, a closing rest entry in TSV and DAT, 1-based frames in DAT. ``frames`` is the
project's own per-frame JSON for rigs that blend mouths instead of swapping them.
"""
from __future__ import annotations

import json
import os
import time
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path
from typing import Callable, TextIO

import numpy as np

from .lipsync import Track
from .visemes import CANONICAL, REST

FORMATS = ("json", "tsv", "xml", "dat", "frames")
EXTENSIONS = {"json": ".json", "tsv": ".tsv", "xml": ".xml", "dat": ".dat", "frames": ".frames.json"}


def format_for(path: str | Path | None) -> str:
    """The format an output file's name asks for (``x.tsv`` -> tsv, ``x.frames.json`` ->
    frames); json for any other name, or none, as Rhubarb's default is."""
    name = Path(path).name.lower() if path else ""
    for fmt in sorted(FORMATS, key=lambda f: -len(EXTENSIONS[f])):  # .frames.json before .json
        if name.endswith(EXTENSIONS[fmt]):
            return fmt
    return "json"


AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".oga", ".opus", ".mp3", ".m4a", ".aac", ".aif", ".aiff",
                    ".wma", ".webm", ".mka")


def _s(t: float) -> str:
    """Rhubarb's duration format: seconds with two decimals."""
    return f"{t:.2f}"


def _escape(text: str) -> str:
    """XML character data, as xml.sax.saxutils.escape writes it (importing that module pulls in
    urllib, http.client and ssl: 13 ms CPU of every export's start-up)."""
    return text.replace("&", "&amp;").replace(">", "&gt;").replace("<", "&lt;")


def _sound_file(track: Track) -> str:
    return str(Path(track.sound_file).resolve()) if track.sound_file else ""


def _cues(track: Track):
    # Rhubarb cues are on a 10 ms grid; rounding our frame boundaries to it can make a
    # one-frame cue at 60 fps collapse, so empty cues are merged away.
    out = []
    for s, e, v in track.cues():
        s2, e2 = round(s, 2), round(e, 2)
        if out and (e2 <= s2 or out[-1][2] == v):
            last = out[-1]
            if e2 > last[1]:
                out[-1] = (last[0], e2, last[2])
            continue
        out.append((s2, e2, v))
    if out:
        out[0] = (0.0, out[0][1], out[0][2])
    return out


def write_json(track: Track, f: TextIO) -> None:
    f.write("{\n  \"metadata\": {\n")
    f.write(f"    \"soundFile\": {json.dumps(_sound_file(track))},\n")
    f.write(f"    \"duration\": {_s(track.duration_ms / 1000)}\n  }},\n  \"mouthCues\": [\n")
    cues = _cues(track) or [(0.0, 0.0, REST[track.mouth_set])]
    names = {v: json.dumps(v) for v in {c[2] for c in cues}}
    f.write(",\n".join(f"    {{ \"start\": {s:.2f}, \"end\": {e:.2f}, \"value\": {names[v]} }}"
                       for s, e, v in cues))
    f.write("\n  ]\n}\n")


def write_tsv(track: Track, f: TextIO) -> None:
    for s, _, v in _cues(track):
        f.write(f"{_s(s)}\t{v}\n")
    f.write(f"{_s(track.duration_ms / 1000)}\t{REST[track.mouth_set]}\n")


def write_xml(track: Track, f: TextIO) -> None:
    f.write('<?xml version="1.0" encoding="utf-8"?>\n<rhubarbResult>\n  <metadata>\n')
    f.write(f"    <soundFile>{_escape(_sound_file(track))}</soundFile>\n")
    f.write(f"    <duration>{_s(track.duration_ms / 1000)}</duration>\n  </metadata>\n  <mouthCues>\n")
    for s, e, v in _cues(track) or [(0.0, 0.0, REST[track.mouth_set])]:
        f.write(f'    <mouthCue start="{_s(s)}" end="{_s(e)}">{_escape(v)}</mouthCue>\n')
    f.write("  </mouthCues>\n</rhubarbResult>\n")


def write_dat(track: Track, f: TextIO) -> None:
    """Moho switch data: a line per change, ``frame shape``, frames 1-based at the track's fps."""
    f.write("MohoSwitch1\n")
    names, v = track.names, track.viseme
    last = None
    for k in range(len(v)):
        if k == 0 or v[k] != v[k - 1]:
            f.write(f"{k + 1} {names[v[k]]}\n")
            last = k + 1
    end = len(v) + 1
    if last is not None and end == last:
        end += 1
    f.write(f"{end} {REST[track.mouth_set]}\n")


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

    Formatting the numbers one by one was most of the frames format's time. ``look_up`` reads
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
            "soundFile": _sound_file(track), "duration": round(track.duration_ms / 1000, 3),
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


WRITERS: dict[str, Callable[[Track, TextIO], None]] = {
    "json": write_json, "tsv": write_tsv, "xml": write_xml, "dat": write_dat, "frames": write_frames}


def format_track(track: Track, fmt: str) -> str:
    import io

    if fmt not in WRITERS:
        raise ValueError(f"unknown format {fmt!r} (choose one of {', '.join(FORMATS)})")
    buf = io.StringIO()
    WRITERS[fmt](track, buf)
    return buf.getvalue()


def write_track(track: Track, path: str | Path, fmt: str) -> None:
    """Write atomically: a crash or Ctrl-C never leaves a half-written track behind."""
    if fmt not in WRITERS:
        raise ValueError(f"unknown format {fmt!r} (choose one of {', '.join(FORMATS)})")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            WRITERS[fmt](track, f)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


# --- folders -----------------------------------------------------------------------------------


@dataclass
class BatchSummary:
    files: int = 0
    done: int = 0
    skipped: int = 0
    failed: list[tuple[str, str]] = field(default_factory=list)
    audio_s: float = 0.0
    wall_s: float = 0.0

    def text(self) -> str:
        lines = [f"{self.files} audio files: {self.done} exported, {self.skipped} already done, "
                 f"{len(self.failed)} failed; {self.audio_s / 3600:.2f} h of audio in {self.wall_s:.1f} s"]
        # Audio errors already begin with the file's name; others get it in front.
        lines += [f"  failed: {msg if msg.startswith(p + ':') else f'{p}: {msg}'}" for p, msg in self.failed]
        return "\n".join(lines)


def find_audio(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in AUDIO_EXTENSIONS
                  and not p.name.startswith("."))


def _export_one(src: str, dst: str, fmt: str, fps: int, mouth_set: str, model: str | None, timeline) -> float:
    from .lipsync import track_file
    from .timeline import TimelineConfig

    track = track_file(src, fps, mouth_set, model, timeline or TimelineConfig())
    write_track(track, dst, fmt)
    return track.duration_ms / 1000.0


def export_tree(src_root: str | Path, out_root: str | Path, fmt: str = "json", fps: int = 24,
                mouth_set: str = "canonical", jobs: int | None = None, model: str | None = None,
                progress: bool = True, force: bool = False, timeline=None) -> BatchSummary:
    """Mirror ``src_root`` into ``out_root``: one track per audio file, in parallel, resumable."""
    # Here, not at the top: multiprocessing costs every export 6 ms CPU of start-up, and only
    # folders run in parallel.
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    from .audio import AudioError

    t0 = time.time()
    src_root, out_root = Path(src_root), Path(out_root)
    files = find_audio(src_root)
    summary = BatchSummary(files=len(files))
    todo = []
    for p in files:
        dst = out_root / p.relative_to(src_root).parent / (p.stem + EXTENSIONS[fmt])
        if not force and dst.exists() and dst.stat().st_mtime >= p.stat().st_mtime:
            summary.skipped += 1
            continue
        todo.append((p, dst))
    jobs = jobs or os.cpu_count() or 1
    bar = tqdm(total=len(todo), unit="file", disable=not progress, desc="exporting")
    if jobs == 1:
        for p, dst in todo:
            try:
                summary.audio_s += _export_one(str(p), str(dst), fmt, fps, mouth_set, model, timeline)
                summary.done += 1
            except (AudioError, OSError, ValueError) as e:
                summary.failed.append((str(p), str(e)))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            futs = {ex.submit(_export_one, str(p), str(dst), fmt, fps, mouth_set, model, timeline): p for p, dst in todo}
            for fut in as_completed(futs):
                try:
                    summary.audio_s += fut.result()
                    summary.done += 1
                except Exception as e:  # one bad file must not stop a batch of thousands
                    summary.failed.append((str(futs[fut]), str(e)))
                bar.update(1)
    bar.close()
    summary.failed.sort()
    summary.wall_s = time.time() - t0
    return summary
