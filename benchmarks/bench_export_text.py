"""Transcript-aware export speed: the whole `live2d-sync export --text` process on 10 minutes.

Builds the 10 minutes as bench_export.py does (the real recordings, repeated), but from
whole clips, so the transcript (each clip's .txt, in order) says exactly what is spoken; runs
the export with and without the transcript in a child process and reports its CPU time
(user + system) against the audio's length; then the in-process split (plain pipeline,
pronunciation, Viterbi, frames).

    python benchmarks/bench_export_text.py [--minutes 10] [--real-dev ../shared/data/real_dev] [--repeat 3]
"""
import argparse
import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf
from machine import describe

HERE = Path(__file__).resolve().parent


def speech_with_text(real_dev: Path, minutes: float) -> tuple[np.ndarray, str]:
    clips = sorted(real_dev.glob("*.wav"))
    audio, text, n = [], [], 0
    while n < minutes * 60 * 16000:
        for p in clips:
            x = sf.read(p, dtype="float32")[0]
            audio.append(x)
            n += len(x)
            text.append(p.with_suffix(".txt").read_text(encoding="utf-8").strip())
            if n >= minutes * 60 * 16000:
                break
    return np.concatenate(audio), "\n".join(text) + "\n"


def child_cpu(cmd) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, capture_output=True)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10)
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    ap.add_argument("--repeat", type=int, default=3)
    a = ap.parse_args()
    audio, text = speech_with_text(Path(a.real_dev), a.minutes)
    seconds = len(audio) / 16000
    with tempfile.TemporaryDirectory() as tmp:
        wav, txt = Path(tmp) / "speech.wav", Path(tmp) / "speech.txt"
        sf.write(wav, audio, 16000, subtype="PCM_16")
        txt.write_text(text, encoding="utf-8")
        print(describe())
        print(f"audio: {seconds / 60:.2f} min of speech (whole clips), transcript {len(text.split())} words\n")
        print("| export | CPU s (whole process) | x real time |")
        print("|---|---|---|")
        for label, extra in (("plain", []), ("--text", ["--text", str(txt)])):
            cmd = [sys.executable, "-m", "live2d_sync.cli", "export", str(wav), "-o", str(Path(tmp) / "o.json"),
                   "-q", *extra]
            cpu = min(child_cpu(cmd) for _ in range(a.repeat))
            print(f"| {label} | {cpu:.2f} | {seconds / cpu:.0f} |")

        import live2d_sync.engine.transcript as T
        from live2d_sync.engine.model import load_model

        load_model()
        spent = {}

        def timed(name, fn):
            def inner(*args, **kw):
                t = time.process_time()
                out = fn(*args, **kw)
                spent[name] = spent.get(name, 0.0) + time.process_time() - t
                return out
            return inner

        T.pronounce = timed("pronounce", T.pronounce)
        T.viterbi = timed("viterbi", T.viterbi)
        T._aligned_frames = timed("frames", T._aligned_frames)
        T._offline_blocks = timed("plain pipeline", T._offline_blocks)
        t = time.process_time()
        r = T.track_file_with_text(wav, text)
        total = time.process_time() - t
        print(f"\nin-process CPU s: whole {total:.3f}; " + "; ".join(f"{k} {v:.3f}" for k, v in spent.items()) +
              f"\n(used the transcript: {r.used_text}; margin {r.alignment.mean_margin:.2f} per hop; "
              f"{r.alignment.garbage_share:.1%} of hops in garbage; {r.alignment.skipped_words} words skipped)")


if __name__ == "__main__":
    main()
