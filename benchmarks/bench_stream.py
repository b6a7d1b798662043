"""Streaming cost: CPU time of one LipSync.push for a 20 ms chunk, p50 / p99 / max.

CPU time (this thread's) is the cost; wall time is shown too, but on a busy machine it
includes time the thread waited for a core.

    python benchmarks/bench_stream.py [--rate 48000] [--seconds 120]
"""
import argparse
import os

# Before numpy loads OpenBLAS, which reads it once: idle BLAS threads spin and burn CPU time.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import time
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr
from machine import describe

HERE = Path(__file__).resolve().parent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=120)
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    a = ap.parse_args()
    from live2d_sync.engine.lipsync import LipSync

    one = np.concatenate([sf.read(p, dtype="float32")[0] for p in sorted(Path(a.real_dev).glob("*.wav"))])
    print(describe() + "\n")
    print("| input rate | chunk | chunks | CPU p50 µs | CPU p99 µs | CPU max µs | wall p50 µs | wall p99 µs |"
          " CPU per s of audio |")
    print("|---|---|---|---|---|---|---|---|---|")
    for rate in (16000, 48000):
        x = one if rate == 16000 else soxr.resample(one, 16000, rate).astype(np.float32)
        x = x[: int(a.seconds * rate)]
        chunk = rate // 50
        ls = LipSync(rate)
        cpu, wall = [], []
        for i in range(0, len(x), chunk):
            t, w = time.thread_time(), time.perf_counter()
            ls.push(x[i:i + chunk])
            cpu.append(time.thread_time() - t)
            wall.append(time.perf_counter() - w)
        ls.flush()
        us, wus = np.array(cpu) * 1e6, np.array(wall) * 1e6
        print(f"| {rate} Hz | 20 ms | {len(us)} | {np.percentile(us, 50):.0f} | {np.percentile(us, 99):.0f} | "
              f"{us.max():.0f} | {np.percentile(wus, 50):.0f} | {np.percentile(wus, 99):.0f} | "
              f"{us.sum() / 1e6 / (len(x) / rate) * 1000:.1f} ms |")


if __name__ == "__main__":
    main()
