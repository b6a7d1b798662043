"""Streaming cost: CPU time of one LipSync.push for a 20 ms chunk, p50 / p99 / max.

    python benchmarks/bench_stream.py [--rate 48000] [--seconds 120]
"""
import argparse
import os
import time
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
HERE = Path(__file__).resolve().parent


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=120)
    ap.add_argument("--real-dev", default=str(HERE.parents[1] / "shared" / "data" / "real_dev"))
    a = ap.parse_args()
    from live2d_sync.lipsync import LipSync

    one = np.concatenate([sf.read(p, dtype="float32")[0] for p in sorted(Path(a.real_dev).glob("*.wav"))])
    print("| input rate | chunk | chunks | p50 µs | p99 µs | max µs | CPU per s of audio |")
    print("|---|---|---|---|---|---|---|")
    for rate in (16000, 48000):
        x = one if rate == 16000 else soxr.resample(one, 16000, rate).astype(np.float32)
        x = x[: int(a.seconds * rate)]
        chunk = rate // 50
        ls = LipSync(rate)
        times = []
        for i in range(0, len(x), chunk):
            t = time.perf_counter()
            ls.push(x[i:i + chunk])
            times.append(time.perf_counter() - t)
        ls.flush()
        us = np.array(times) * 1e6
        print(f"| {rate} Hz | 20 ms | {len(us)} | {np.percentile(us, 50):.0f} | {np.percentile(us, 99):.0f} | "
              f"{us.max():.0f} | {us.sum() / 1e6 / (len(x) / rate) * 1000:.1f} ms |")


if __name__ == "__main__":
    main()
