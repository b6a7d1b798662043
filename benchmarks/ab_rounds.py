"""Two checkouts' engine rounds, interleaved in one process: which is cheaper, and by how much.

    python benchmarks/ab_rounds.py OLD_CHECKOUT [NEW_CHECKOUT] [--n 40] [--rounds 1500] [--chunk-ms 40] [--paced]

(NEW_CHECKOUT defaults to this one; ``git worktree add /tmp/old <rev>`` makes an old one.)
On a shared machine the CPU time of the same code moves by a factor of two between hours, and
by tens of percent between back-to-back runs (docs/performance.md), so two runs of
bench_rounds.py, one per checkout, cannot show a change of a few percent. Here both copies of
the engine (``live2d_sync`` and the server's frame encoding, loaded under other names) run the
same N streams of real speech, and take turns round by round, the order swapped every round,
so both see the machine in the same state. Prints each one's CPU µs per stream-push (the
round's ``push_many_blocks``, and ``encode_round``) and their ratio. Pointing both at one
checkout reads 1.000 within about 0.5 %. ``--paced`` runs a pair of rounds every ``--chunk-ms``
and sleeps between, so both meet the cold caches a server's rounds meet (bench_rounds --paced).
"""
import argparse
import importlib
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

# Before numpy loads OpenBLAS, which reads it once: idle BLAS threads spin and burn CPU time.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from bench_latency import speech  # noqa: E402
from bench_rounds import push_sizes  # noqa: E402
from machine import describe  # noqa: E402

# The server modules the encoding needs; their absolute imports of the engine are renamed.
_SERVER_FILES = ("__init__.py", "engine.py", "protocol.py")


def _load(checkout: Path, name: str, into: Path):
    """The checkout's engine as package ``name`` (and its server encoding as ``name``_server)
    -> (push_many_blocks, LipSync, encode_round)."""
    shutil.copytree(checkout / "live2d_sync", into / name,
                    ignore=shutil.ignore_patterns("__pycache__", "training", "apps", "characters"))
    server = into / f"{name}_server"
    server.mkdir()
    for f in _SERVER_FILES:
        (server / f).write_text((checkout / "server" / f).read_text().replace("live2d_sync", name))
    lipsync = importlib.import_module(f"{name}.engine.lipsync")
    encode_round = importlib.import_module(f"{name}_server.engine").encode_round
    return lipsync.push_many_blocks, lipsync.LipSync, encode_round


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("a", help="a checkout (the baseline)")
    ap.add_argument("b", nargs="?", default=str(HERE.parent), help="another checkout (default: this one)")
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--rounds", type=int, default=1500)
    ap.add_argument("--warmup", type=int, default=50, help="rounds run first and not counted")
    ap.add_argument("--chunk-ms", type=int, default=40)
    ap.add_argument("--ragged", type=float, default=0.01,
                    help="the fraction of pushes of 1.5 or 0.5 chunks (a server's at 40 streams: 0.006-0.009; 0: none)")
    ap.add_argument("--paced", action="store_true",
                    help="a pair of rounds every --chunk-ms, sleeping between, as the server's rounds come")
    a = ap.parse_args()
    rate = 16000
    chunk = rate * a.chunk_ms // 1000
    total = a.warmup + a.rounds
    audio = speech(total * a.chunk_ms / 1000 + 60, rate).astype(np.float32) / np.float32(32768)
    offsets = [int(i * 4.7 * rate) % (len(audio) - (total + 1) * chunk) for i in range(a.n)]
    sizes = push_sizes(a.n, total, chunk, a.ragged)
    ends = np.asarray(offsets) + np.cumsum(sizes, axis=0)           # (rounds, streams)
    with tempfile.TemporaryDirectory() as tmp:
        sys.path.insert(0, tmp)
        sides = {}
        for tag, checkout in (("a", a.a), ("b", a.b)):
            push, LipSync, encode = _load(Path(checkout).resolve(), f"ab_engine_{tag}", Path(tmp))
            model = LipSync().model
            sides[tag] = (push, encode, [LipSync(rate, model=model) for _ in range(a.n)])
        push_cpu = {t: np.zeros(total) for t in sides}
        enc_cpu = {t: np.zeros(total) for t in sides}
        start = time.perf_counter()
        for r in range(total):
            if a.paced and (wait := start + r * a.chunk_ms / 1000 - time.perf_counter()) > 0:
                time.sleep(wait)
            for tag in ("a", "b") if r % 2 == 0 else ("b", "a"):
                push, encode, streams = sides[tag]
                work = [(s, audio[e - m:e]) for s, e, m in zip(streams, ends[r].tolist(), sizes[r].tolist())]
                t = time.thread_time()
                blocks = push(work)
                t1 = time.thread_time()
                encode([(s, [b]) for s, b in zip(streams, blocks)])
                push_cpu[tag][r], enc_cpu[tag][r] = t1 - t, time.thread_time() - t1
    print(describe())
    print(f"\nN = {a.n} streams, {a.chunk_ms} ms pushes ({a.ragged:.0%} ragged), {a.rounds} rounds each after {a.warmup}, taking turns"
          f"{', a pair every ' + str(a.chunk_ms) + ' ms' if a.paced else ''}\n")
    print("| checkout | push_many_blocks µs per stream-push | encode_round µs | both |")
    print("|---|---|---|---|")
    both = {}
    for tag, path in (("a", a.a), ("b", a.b)):
        p, e = push_cpu[tag][a.warmup:].sum(), enc_cpu[tag][a.warmup:].sum()
        both[tag] = p + e
        per = 1e6 / (a.rounds * a.n)
        print(f"| {tag}: {path} | {p * per:.1f} | {e * per:.1f} | {(p + e) * per:.1f} |")
    print(f"\nb / a: {both['b'] / both['a']:.3f} (push_many_blocks "
          f"{push_cpu['b'][a.warmup:].sum() / push_cpu['a'][a.warmup:].sum():.3f}, encode_round "
          f"{enc_cpu['b'][a.warmup:].sum() / enc_cpu['a'][a.warmup:].sum():.3f})")


if __name__ == "__main__":
    main()
