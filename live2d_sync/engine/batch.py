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
    # (file, message) of files exported with a warning (a truncated WAV: what it holds).
    warned: list[tuple[str, str]] = field(default_factory=list)

    def text(self) -> str:
        lines = [f"{self.files} audio files: {self.done} exported, {self.skipped} already done, "
                 f"{len(self.failed)} failed; {self.audio_s / 3600:.2f} h of audio in {self.wall_s:.1f} s"]
        # Audio errors and warnings already begin with the file's name; others get it in front.
        named = lambda p, msg: msg if msg.startswith(p + ":") else f"{p}: {msg}"  # noqa: E731
        lines += [f"  warning: {named(p, msg)}" for p, msg in self.warned]
        lines += [f"  failed: {named(p, msg)}" for p, msg in self.failed]
        return "\n".join(lines)


def find_audio(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() in AUDIO_EXTENSIONS
                  and not p.name.startswith("."))


def _export_one(src: str, dst: str, fmt: str, fps: int, mouth_set: str, model: str | None, timeline,
                rig: str | None = None, rig_config=None, text: bool = False) -> tuple[float, list[str]]:
    """(seconds of audio, the audio warnings it gave): the worker's warnings go back to the
    summary, not to a worker's stderr under the progress bar."""
    import warnings

    from .audio import AudioWarning
    from .lipsync import track_file
    from .timeline import TimelineConfig

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", AudioWarning)
        transcript = None
        if text:  # the words said, from the .txt beside the audio (engine/transcript; offline)
            from .transcript import text_for

            transcript = text_for(src)
        if transcript is not None:
            from .transcript import track_file_with_text

            track = track_file_with_text(src, transcript.read_text(encoding="utf-8", errors="replace"), fps,
                                         mouth_set, model, timeline or TimelineConfig()).track
        else:
            track = track_file(src, fps, mouth_set, model, timeline or TimelineConfig())
    notes = [str(w.message) for w in caught if issubclass(w.category, AudioWarning)]
    for w in caught:  # anything else is shown as it would have been
        if not issubclass(w.category, AudioWarning):
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    write_track(track, dst, fmt, rig, rig_config)
    return track.duration_ms / 1000.0, notes


def export_tree(src_root: str | Path, out_root: str | Path, fmt: str = "json", fps: int = 24,
                mouth_set: str = "canonical", jobs: int | None = None, model: str | None = None,
                progress: bool = True, force: bool = False, timeline=None, rig: str | None = None,
                rig_config=None, text: bool = False) -> BatchSummary:
    """Mirror ``src_root`` into ``out_root``: one track per audio file, in parallel, resumable.
    ``rig`` and ``rig_config`` are for the rig formats (motion3, params, csv). With ``text``, an
    audio file with a transcript beside it (``speech.wav``, ``speech.txt``) is aligned to it."""
    # Here, not at the top: importing multiprocessing adds to every export's start-up, and only
    # folders run in parallel.
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    from .audio import AudioError

    t0 = time.time()
    src_root, out_root = Path(src_root), Path(out_root)
    files = find_audio(src_root)
    if not files:
        # Likely the wrong folder: "0 audio files: 0 exported" would read as success.
        raise AudioError(f"{src_root}: no audio files in this folder or under it "
                         f"(looked for {', '.join(AUDIO_EXTENSIONS)})")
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
                seconds, notes = _export_one(str(p), str(dst), fmt, fps, mouth_set, model, timeline, rig, rig_config, text)
                summary.audio_s += seconds
                summary.warned += [(str(p), n) for n in notes]
                summary.done += 1
            except (AudioError, OSError, ValueError) as e:
                summary.failed.append((str(p), str(e)))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=jobs) as ex:
            futs = {ex.submit(_export_one, str(p), str(dst), fmt, fps, mouth_set, model, timeline, rig, rig_config, text): p
                    for p, dst in todo}
            for fut in as_completed(futs):
                try:
                    seconds, notes = fut.result()
                    summary.audio_s += seconds
                    summary.warned += [(str(futs[fut]), n) for n in notes]
                    summary.done += 1
                except Exception as e:  # one bad file must not stop a batch of thousands
                    summary.failed.append((str(futs[fut]), str(e)))
                bar.update(1)
    bar.close()
    summary.failed.sort()
    summary.warned.sort()
    summary.wall_s = time.time() - t0
    return summary
