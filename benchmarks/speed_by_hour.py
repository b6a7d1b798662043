"""The two headline speed figures again and again, each beside the machine's speed as it was.

    python benchmarks/speed_by_hour.py --samples 12 --pause-s 150 --out speed.jsonl
    python docs/img/make_speed_plot.py speed.jsonl            # the plot of docs/performance.md

On a shared host the machine's speed fell by half within four minutes on 2026-12-25, and both
of issue 25's figures move with it. Each sample reads numpy's float32 matrix-product rate
(``machine.matmul_gflops``, GFLOP per CPU second, one thread), then the export's whole-process
CPU for 10 minutes of the pack's speech with its pauses and without them (three runs each, as
``bench_export.py`` runs them, bytecode cached: the median, and the fastest, which is the figure
``bench_export.py`` prints), then ``bench_load.py --n 40 --seconds 20`` (which
reads the rate again just before its run), then the rate once more. One JSON line per sample.
Run nothing else meanwhile: the figures are CPU time, but a second busy process slows this
one's caches and shares its core.
"""
from __future__ import annotations

import argparse
import json
import os

# Before numpy loads OpenBLAS: the matrix-product rate is read on one thread, as serve and export run.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import subprocess  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import soundfile as sf  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_export import child_cpu, export_cmd, speech  # noqa: E402
from machine import cache_bytecode, matmul_gflops  # noqa: E402

EXPORT_MINUTES = 10
EXPORT_RUNS = 3
LOAD_STREAMS = 40
LOAD_SECONDS = 20


def sample(wavs: dict[bool, Path], tmp: Path) -> dict:
    rec = {"time": time.strftime("%Y-%m-%d %H:%M:%S"), "gflops_before": matmul_gflops()}
    for pauses, wav in wavs.items():
        cpu = sorted(child_cpu(export_cmd(wav, tmp / "o.json", "json", []))[0] for _ in range(EXPORT_RUNS))
        key = "export_x_" + ("with_pauses" if pauses else "without_pauses")
        rec[key] = EXPORT_MINUTES * 60 / cpu[len(cpu) // 2]        # the median run
        rec[key + "_best"] = EXPORT_MINUTES * 60 / cpu[0]          # bench_export.py's figure: the fastest
    out = tmp / "load.json"
    subprocess.run([sys.executable, str(HERE / "bench_load.py"), "--n", str(LOAD_STREAMS), "--seconds",
                    str(LOAD_SECONDS), "--json", str(out)], check=True, capture_output=True)
    row = json.loads(out.read_text())["rows"][0]
    rec.update(load_ms_per_stream_s=row["server_ms_per_stream_s"], load_gflops=row["machine_gflops"],
               load_p95_ms=row["p95"], load_passed=row["ok"], gflops_after=matmul_gflops())
    return rec


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=12)
    ap.add_argument("--pause-s", type=float, default=150.0, help="idle time between samples")
    ap.add_argument("--out", required=True, help="JSON lines, appended")
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    a = ap.parse_args(argv)
    cache_bytecode()
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        wavs = {}
        for pauses in (True, False):
            wavs[pauses] = tmp / f"speech_{'with' if pauses else 'without'}_pauses.wav"
            sf.write(wavs[pauses], speech(Path(a.real_dev), EXPORT_MINUTES, pauses=pauses), 16000, subtype="PCM_16")
        for k in range(a.samples):
            if k:
                time.sleep(a.pause_s)
            rec = sample(wavs, tmp)
            with open(a.out, "a") as f:
                f.write(json.dumps(rec) + "\n")
            print(f"{rec['time']}  {rec['gflops_before']:5.0f} / {rec['load_gflops']:5.0f} / {rec['gflops_after']:5.0f} "
                  f"GFLOP/s  export {rec['export_x_with_pauses']:5.0f}x / {rec['export_x_without_pauses']:5.0f}x "
                  f"(best {rec['export_x_with_pauses_best']:.0f}x / {rec['export_x_without_pauses_best']:.0f}x)  "
                  f"40 streams {rec['load_ms_per_stream_s']:.2f} ms per stream-second (p95 {rec['load_p95_ms']:.1f})",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
