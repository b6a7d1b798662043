"""The engine's per-stream cost in a server round: CPU µs per stream per push of
``push_many_blocks`` (and of the server's ``encode_round`` of its frames) with N live streams, each fed real speech in chunks of ``--chunk-ms``.

    python benchmarks/bench_rounds.py [--n 40] [--chunk-ms 40] [--seconds 20] [--profile]
    python benchmarks/bench_rounds.py --n 20 --paced [--spin]   # rounds as the server paces them

Each stream starts at its own offset into the speech (as independent streamers would), and
every round pushes one chunk to each stream, as ``live2d-sync serve`` does under load. The ONNX
calls' share is shown apart: what is left is the per-stream Python the round pays.
``--profile`` prints cProfile's top functions instead of timing.
"""
import argparse
import os

# Before numpy loads OpenBLAS, which reads it once: idle BLAS threads spin and burn CPU time.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))
sys.path.insert(0, str(HERE))

from bench_latency import speech  # noqa: E402
from machine import describe  # noqa: E402


def push_sizes(n_streams: int, n_rounds: int, chunk: int, ragged: float) -> np.ndarray:
    """(n_rounds, n_streams) samples each stream pushes each round: ``chunk``, except that a
    fraction ``ragged`` of the pushes come in pairs of 1.5 and 0.5 chunks, as in a server whose
    20 ms messages sometimes fall on a round's edge (2026-12-24, 40 streams: 4 % of pushes
    carried 20 or 60 ms, not 40, and 0.6-0.9 % once such a message waited for the next round).
    Each stream's audio stays the same on the whole."""
    sizes = np.full((n_rounds, n_streams), chunk, dtype=np.int64)
    if ragged > 0:
        every = max(2, round(2 / ragged))
        r, i = np.meshgrid(np.arange(n_rounds), np.arange(n_streams), indexing="ij")
        phase = (r + 7 * i) % every
        sizes[phase == 0] = chunk + chunk // 2
        sizes[phase == 1] = chunk - chunk // 2
    return sizes


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--chunk-ms", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--ragged", type=float, default=0.01,
                    help="the fraction of pushes of 1.5 or 0.5 chunks (a server's at 40 streams: 0.006-0.009; 0: none)")
    ap.add_argument("--paced", action="store_true",
                    help="start a round every --chunk-ms and sleep between, as the server does, instead of back to back")
    ap.add_argument("--spin", action="store_true",
                    help="with --paced: wait for each round by spinning, never leaving the CPU, instead of sleeping")
    a = ap.parse_args()
    from live2d_sync.engine import lipsync
    from live2d_sync.engine.lipsync import LipSync, push_many_blocks
    from server.engine import encode_round

    rate = 16000
    audio = speech(a.seconds + 5, rate).astype(np.float32) / np.float32(32768)
    chunk = rate * a.chunk_ms // 1000
    n_rounds = int(a.seconds * 1000) // a.chunk_ms
    model = LipSync().model
    offsets = [int(i * 4.7 * rate) % (len(audio) - (n_rounds + 1) * chunk) for i in range(a.n)]
    sizes = push_sizes(a.n, n_rounds, chunk, a.ragged)
    ends = np.asarray(offsets) + np.cumsum(sizes, axis=0)           # (rounds, streams)

    def run(timed):
        streams = [LipSync(rate, model=model) for _ in range(a.n)]
        cpu, enc = [], []
        start = time.perf_counter()
        for r in range(n_rounds):
            if a.paced and (wait := start + r * a.chunk_ms / 1000 - time.perf_counter()) > 0:
                if a.spin:
                    while time.perf_counter() < start + r * a.chunk_ms / 1000:
                        pass
                else:
                    time.sleep(wait)
            work = [(s, audio[e - m:e]) for s, e, m in zip(streams, ends[r].tolist(), sizes[r].tolist())]
            t = time.thread_time()
            blocks = push_many_blocks(work)
            t1 = time.thread_time()
            encode_round([(s, [b]) for s, b in zip(streams, blocks)])
            cpu.append(t1 - t)
            enc.append(time.thread_time() - t1)
        return np.array(cpu), np.array(enc)

    if a.profile:
        import cProfile
        import pstats
        run(False)
        pr = cProfile.Profile()
        pr.enable()
        run(True)
        pr.disable()
        pstats.Stats(pr).sort_stats("tottime").print_stats(30)
        return

    # The model calls' own CPU time, to tell the per-stream Python apart.
    model_cpu = [0.0]
    run_model = model.run

    def timed_run(*args, **kw):
        t = time.thread_time()
        try:
            return run_model(*args, **kw)
        finally:
            model_cpu[0] += time.thread_time() - t

    model.run = timed_run
    print(describe())
    print(f"\nN = {a.n} streams, {a.chunk_ms} ms pushes ({a.ragged:.0%} ragged), {n_rounds} rounds{(' paced in real time' + (', spinning between' if a.spin else '')) if a.paced else ''}, load {os.getloadavg()[0]:.2f}\n")
    print("| repeat | push_many_blocks µs per stream-push (p50 round) | mean | of which model |"
          " encode_round µs per stream-push | ms CPU per stream-second (both) |")
    print("|---|---|---|---|---|---|")
    run(False)  # warm-up: ONNX Runtime's buffers, the scratch arrays
    for k in range(a.repeats):
        model_cpu[0] = 0.0
        cpu, enc = run(True)
        per = cpu / a.n * 1e6
        print(f"| {k + 1} | {np.median(per):.0f} | {per.mean():.0f} | {model_cpu[0] / len(cpu) / a.n * 1e6:.0f} | "
              f"{enc.mean() / a.n * 1e6:.0f} | {(cpu.sum() + enc.sum()) * 1000 / (a.n * a.seconds):.2f} |")
    print(f"\nload after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
