"""What an export's process costs before any audio: the interpreter, the imports, the model.

    python benchmarks/bench_startup.py [--runs 8]

Each row is a fresh process, run ``--runs`` times with the rows taking turns (the machine's
speed moves from minute to minute; docs/performance.md), CPU seconds (user + system) as the
median and range. The rows build up to ``live2d-sync export`` of a 1 s clip, against the same
command on 10 minutes of the pack's speech: the difference is what the audio itself costs.
``OPENBLAS_NUM_THREADS=1`` as the CLI sets it (without it OpenBLAS starts a thread per core at
numpy's import).
"""
from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_export import child_cpu, speech  # noqa: E402
from machine import cache_bytecode, describe  # noqa: E402


def rows(one_s: Path, ten_min: Path, out: Path) -> list[tuple[str, list[str]]]:
    py = sys.executable
    export = [py, "-m", "live2d_sync.cli", "export"]
    return [
        ("`python -c pass`", [py, "-c", "pass"]),
        ("`python -S -c pass` (no site hooks)", [py, "-S", "-c", "pass"]),
        ("`import numpy`", [py, "-c", "import numpy"]),
        ("`import numpy, onnxruntime`", [py, "-c", "import numpy, onnxruntime"]),
        ("`import numpy, onnxruntime, soundfile`", [py, "-c", "import numpy, onnxruntime, soundfile"]),
        ("the CLI's modules and the shipped model's session",
         [py, "-c", "import live2d_sync.cli; from live2d_sync.engine.model import load_model; load_model()"]),
        ("`live2d-sync export` of a 1 s clip", [*export, str(one_s), "-o", str(out), "-q"]),
        ("`live2d-sync export` of the 10 minutes", [*export, str(ten_min), "-o", str(out), "-q"]),
    ]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=8)
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    a = ap.parse_args()
    import soundfile as sf

    print(cache_bytecode())
    print(describe())
    with tempfile.TemporaryDirectory() as tmp:
        audio = speech(Path(a.real_dev), 10)
        one_s, ten_min = Path(tmp) / "one_s.wav", Path(tmp) / "ten_min.wav"
        sf.write(one_s, audio[:16000], 16000, subtype="PCM_16")
        sf.write(ten_min, audio, 16000, subtype="PCM_16")
        table = rows(one_s, ten_min, Path(tmp) / "out.json")
        cpu: list[list[float]] = [[] for _ in table]
        for _ in range(a.runs):
            for i, (_, cmd) in enumerate(table):
                cpu[i].append(child_cpu(cmd, cwd=HERE.parent)[0])
    print(f"\n{a.runs} runs of each, taking turns; CPU s, user + system\n")
    print("| process | median | range |")
    print("|---|---|---|")
    for (name, _), runs in zip(table, cpu):
        print(f"| {name} | {statistics.median(runs):.3f} | {min(runs):.3f}-{max(runs):.3f} |")
    start, whole = statistics.median(cpu[-2]), statistics.median(cpu[-1])
    print(f"\nBefore any audio: {start:.3f} s of {whole:.3f} ({start / whole:.0%}). At 800x the 10 minutes allow "
          f"0.75 s, leaving the audio {0.75 - start:.3f} s ({600 / max(0.75 - start, 1e-9):.0f}x).")


if __name__ == "__main__":
    main()
