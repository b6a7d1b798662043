"""Folders in, folders of tracks out: every audio file under a folder exported in parallel,
resumable (a track newer than its audio is skipped)."""
from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from .formats import EXTENSIONS, write_track

AUDIO_EXTENSIONS = (".wav", ".flac", ".ogg", ".oga", ".opus", ".mp3", ".m4a", ".aac", ".aif", ".aiff",
                    ".wma", ".webm", ".mka")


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


def _export_one(src: str, dst: str, fmt: str, fps: int, mouth_set: str, model: str | None, timeline,
                rig: str | None = None, rig_config=None) -> float:
    from .lipsync import track_file
    from .timeline import TimelineConfig

    track = track_file(src, fps, mouth_set, model, timeline or TimelineConfig())
    write_track(track, dst, fmt, rig, rig_config)
    return track.duration_ms / 1000.0


def export_tree(src_root: str | Path, out_root: str | Path, fmt: str = "json", fps: int = 24,
                mouth_set: str = "canonical", jobs: int | None = None, model: str | None = None,
                progress: bool = True, force: bool = False, timeline=None, rig: str | None = None,
                rig_config=None) -> BatchSummary:
    """Mirror ``src_root`` into ``out_root``: one track per audio file, in parallel, resumable.
    ``rig`` and ``rig_config`` are for the rig formats (motion3, params, csv)."""
    # Here, not at the top: importing multiprocessing adds to every export's start-up, and only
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
                summary.audio_s += _export_one(str(p), str(dst), fmt, fps, mouth_set, model, timeline, rig, rig_config)
                summary.done += 1
            except (AudioError, OSError, ValueError) as e:
                summary.failed.append((str(p), str(e)))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            futs = {ex.submit(_export_one, str(p), str(dst), fmt, fps, mouth_set, model, timeline, rig, rig_config): p for p, dst in todo}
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
