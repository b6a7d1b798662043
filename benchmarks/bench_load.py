"""Many streams at once: N publishers, each paced in real time, each with a watcher.

    python benchmarks/bench_load.py                       # N = 25, 50, 100, ... until one fails
    python benchmarks/bench_load.py --n 100,200 --seconds 20 --all
    python benchmarks/bench_load.py --n 40,100,150 --all --json out.json   # rows as JSON too

For each N a fresh server process is started; every publisher streams real speech in 20 ms
messages (start times spread over one message period, as independent streamers would be) and
a watcher of its room records when each viseme event arrives. Latency is (watcher arrival) -
(send time of the message holding the frame's t_ms). A run passes when p95 <= 150 ms and every
watcher got every frame. Server memory is its peak RSS during the run. Server CPU is the
server process's (and its engine child's) user + system time over the run; "CPU ms per
stream-second" divides it by the streams' audio (N x seconds), so it is the cost of one live
stream with its watcher; "of which event loop" is the main thread's share (the network side:
websocket reads and writes, the protocol's Python, and with engine processes sending them their
rounds and reading the answers), "of which engine processes" the children's (with ``--engine
process``), the rest being the server's engine thread (with ``--engine thread``: the rounds
themselves) and the few others. The client runs in this process, the server in another.
"machine GFLOP/s" is this machine's float32 matrix product rate (``machine.matmul_gflops``)
read just before the row: on a shared host it fell by half within four minutes on 2026-12-25,
and the server's CPU figures move with it (docs/performance.md, the machine's speed).
"""
from __future__ import annotations

import argparse
import asyncio
import bisect
import json
import os

# Before numpy loads OpenBLAS: the machine's matmul rate is read on one thread, as serve runs.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
import resource
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).parent))

from bench_latency import speech  # noqa: E402
from machine import matmul_gflops  # noqa: E402

TARGET_P95_MS = 150.0


class Pair:
    def __init__(self, i: int):
        self.i = i
        self.room = f"load{i}"
        self.pub = None
        self.watch = None
        self.sent: list[tuple[int, float]] = []
        self.arrivals: list[tuple[int, float, float]] = []  # (frame, t_ms, perf_counter)
        self.end_frames: int | None = None
        self.watch_end = False
        self.lagged = 0
        self.errors: list[str] = []


async def watcher(p: Pair) -> None:
    import aiohttp
    async for msg in p.watch:
        if msg.type != aiohttp.WSMsgType.TEXT:
            break
        now = time.perf_counter()
        ev = json.loads(msg.data)
        t = ev.get("type")
        if t == "viseme":
            p.arrivals.append((ev["frame"], ev["t_ms"], now))
        elif t == "end":
            p.watch_end = True
            return
        elif t == "lagged":
            p.lagged += ev["dropped"]
        elif t == "error":
            p.errors.append(ev["code"])


async def publisher_reader(p: Pair) -> None:
    import aiohttp
    async for msg in p.pub:
        if msg.type != aiohttp.WSMsgType.TEXT:
            break
        # The publisher gets its own copy of the events; only end matters here.
        if '"type":"end"' in msg.data:
            p.end_frames = json.loads(msg.data)["frames"]
            return
        if '"type":"error"' in msg.data:
            p.errors.append(json.loads(msg.data)["code"])


async def run_load(url: str, n: int, audio: np.ndarray, rate: int, chunk_ms: float, rss_probe,
                   watch_url: str | None = None) -> dict:
    """Publishers on ``url``; their watchers on ``watch_url`` (another replica) or on ``url``."""
    import aiohttp
    watch_url = watch_url or url
    step = int(rate * chunk_ms / 1000)
    chunks = [audio[i:i + step].astype("<i2").tobytes() for i in range(0, len(audio), step)]
    ends = np.cumsum([len(c) // 2 for c in chunks])
    pairs = [Pair(i) for i in range(n)]
    conn = aiohttp.TCPConnector(limit=0)
    async with aiohttp.ClientSession(connector=conn) as session:
        hello = json.dumps({"type": "hello", "sample_rate": rate, "format": "pcm16", "channels": 1})
        sem = asyncio.Semaphore(50)

        async def open_pair(p: Pair) -> None:
            async with sem:
                p.watch = await session.ws_connect(f"{watch_url}/v1/watch?room={p.room}", max_msg_size=0)
                await p.watch.receive_str()  # watching
                p.pub = await session.ws_connect(f"{url}/v1/stream?room={p.room}", max_msg_size=0)
                await p.pub.send_str(hello)
                ready = json.loads(await p.pub.receive_str())
                assert ready["type"] == "ready", ready
                await p.watch.receive_str()  # the watcher's copy of ready
        await asyncio.gather(*(open_pair(p) for p in pairs))
        tasks = [asyncio.ensure_future(watcher(p)) for p in pairs] + \
                [asyncio.ensure_future(publisher_reader(p)) for p in pairs]

        # One scheduler for all publishers: each has its own phase within the message period.
        period_s = chunk_ms / 1000
        t0 = time.perf_counter() + 0.2
        phase = [t0 + period_s * i / n for i in range(n)]
        nxt = [0] * n
        peak_rss = 0
        last_probe = 0.0
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        wall0 = time.perf_counter()
        while True:
            now = time.perf_counter()
            done = True
            for i, p in enumerate(pairs):
                k = nxt[i]
                if k >= len(chunks):
                    continue
                done = False
                if phase[i] + (k + 1) * period_s <= now:
                    try:
                        await p.pub.send_bytes(chunks[k])
                    except ConnectionError as e:
                        p.errors.append(f"send: {e}")
                        nxt[i] = len(chunks)
                        continue
                    p.sent.append((int(ends[k]), time.perf_counter()))
                    nxt[i] = k + 1
            if now - last_probe > 0.5:
                peak_rss = max(peak_rss, rss_probe() or 0)
                last_probe = now
            if done:
                break
            await asyncio.sleep(0.002)
        for p in pairs:
            await p.pub.send_str('{"type": "end"}')
        try:
            await asyncio.wait_for(asyncio.gather(*tasks), 60)
        except asyncio.TimeoutError:
            pass
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        import urllib.request
        with urllib.request.urlopen("http" + url[2:] + "/v1/stats", timeout=10) as resp:
            engine = json.loads(resp.read())["engine"]
        wall = time.perf_counter() - wall0
        client_cpu = (cpu1.ru_utime - cpu0.ru_utime + cpu1.ru_stime - cpu0.ru_stime) / wall
        peak_rss = max(peak_rss, rss_probe() or 0)
        for p in pairs:
            await p.pub.close()
            await p.watch.close()

    lat, lost, errors = [], 0, 0
    for p in pairs:
        sent_ends = [e for e, _ in p.sent]
        got = {f for f, _, _ in p.arrivals}
        if p.end_frames is None or not p.watch_end:
            lost += 1 if p.end_frames is None else p.end_frames - len(got)
        else:
            lost += p.end_frames - len(got)
        lost += p.lagged
        errors += len(p.errors)
        for f, t_ms, arrived in p.arrivals:
            j = bisect.bisect_right(sent_ends, int(t_ms * rate / 1000))
            if j < len(p.sent):
                lat.append(1000 * (arrived - p.sent[j][1]))
    lat = np.asarray(lat)
    return {"n": n, "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)), "lost": int(lost), "errors": errors,
            "rss_mb": peak_rss / 2 ** 20, "client_cpu": client_cpu, "frames": int(len(lat)), "engine": engine}


def wait_idle(srv, quiet_s: float = 1.0, timeout_s: float = 60.0) -> None:
    """Wait until the server has finished its start-up work (the default character's sprites
    render in the background after it accepts), so none of it is counted against the streams."""
    t_end = time.monotonic() + timeout_s
    last = srv.cpu_s() + srv.children_cpu_s()
    while time.monotonic() < t_end:
        time.sleep(quiet_s)
        now = srv.cpu_s() + srv.children_cpu_s()
        if now - last < 0.02 * quiet_s:
            return
        last = now


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", default="25,50,100,150,200,300,400,500", help="comma-separated stream counts")
    ap.add_argument("--seconds", type=float, default=20.0, help="audio per stream")
    ap.add_argument("--rate", type=int, default=16000, help="stream rate (the mic page sends 16000)")
    ap.add_argument("--chunk-ms", type=float, default=20.0)
    ap.add_argument("--all", action="store_true", help="go on after a failing N")
    ap.add_argument("--engine", choices=["thread", "process"], default=None, help="the server's engine backend")
    ap.add_argument("--engine-processes", type=int, default=None, help="serve --engine-processes")
    ap.add_argument("--engine-fill", type=int, default=None, help="serve --engine-fill")
    ap.add_argument("--engine-inline", type=int, default=None, help="serve --engine-inline")
    ap.add_argument("--round-ms", type=float, default=None, help="the server's round period (serve --round-ms)")
    ap.add_argument("--loop", choices=["asyncio", "uvloop", "auto"], default=None,
                    help="the server's event loop (serve --loop; default: serve's default)")
    ap.add_argument("--json", default=None, metavar="PATH", help="also write the rows (and the machine's load) as JSON")
    ap.add_argument("--redis", default=None, metavar="URL",
                    help="two replicas sharing rooms through this Redis: publishers on one, watchers on the "
                         "other (latency is then across replicas; RSS and CPU are both replicas')")
    args = ap.parse_args(argv)

    from server.testing import ServerProcess
    audio = speech(args.seconds, args.rate)
    ns = [int(v) for v in args.n.split(",")]
    rows = []
    print(f"engine backend: {args.engine or 'default'}{f' x {args.engine_processes}' if args.engine_processes else ''}{f', fill {args.engine_fill}' if args.engine_fill else ''}{f', inline {args.engine_inline}' if args.engine_inline is not None else ''}; event loop: {args.loop or 'default'}; round period: {args.round_ms or 'default'}; server RSS and CPU include the engine process")
    print(f"live2d-sync load: each stream {args.seconds:g} s of real speech at {args.rate} Hz in "
          f"{args.chunk_ms:g} ms messages, paced in real time, one watcher each; {os.cpu_count()} cores")
    if args.redis:
        print(f"two replicas sharing rooms through {args.redis}: publishers on one, watchers on the other")
    print()
    print("|   N | p50 ms | p95 ms | p99 ms | lost frames | errors | server RSS MB | server CPU "
          "| server CPU ms per stream-second | of which event loop | of which engine processes | client CPU | streams/round | audio/push ms | machine GFLOP/s | pass |")
    print("|-----|--------|--------|--------|-------------|--------|---------------|------------|"
          "---------------------------------|---------------------|---------------------------|------------|---------------|---------------|-----------------|------|")
    best = None
    for n in ns:
        extra = (["--engine", args.engine] if args.engine else []) + (["--loop", args.loop] if args.loop else []) + \
            (["--round-ms", f"{args.round_ms:g}"] if args.round_ms is not None else []) + \
            (["--engine-processes", str(args.engine_processes)] if args.engine_processes else []) + \
            (["--engine-fill", str(args.engine_fill)] if args.engine_fill else []) + \
            (["--engine-inline", str(args.engine_inline)] if args.engine_inline is not None else [])
        gflops = matmul_gflops()
        common = ("--max-rooms", str(max(1000, n + 10)), "--max-connections", str(2 * n + 100), *extra)
        if args.redis:
            with ServerProcess(*common, "--redis", args.redis) as srv, \
                    ServerProcess(*common, "--redis", args.redis) as other:
                both = (srv, other)
                wait_idle(srv)
                wait_idle(other)
                cpu0 = sum(s.cpu_s() + s.children_cpu_s() for s in both)
                w0 = time.perf_counter()
                r = asyncio.run(run_load(srv.ws_url, n, audio, args.rate, args.chunk_ms,
                                         lambda: sum(s.rss_bytes() or 0 for s in both), watch_url=other.ws_url))
                r["server_cpu_s"] = sum(s.cpu_s() + s.children_cpu_s() for s in both) - cpu0
                r["server_cpu"] = r["server_cpu_s"] / (time.perf_counter() - w0)
                r["rss_mb"] = max(r["rss_mb"], 0) + sum(s.children_rss_bytes() or 0 for s in both) / 2 ** 20
        else:
            with ServerProcess(*common) as srv:
                wait_idle(srv)
                cpu0, w0 = srv.cpu_s() + srv.children_cpu_s(), time.perf_counter()
                loop0, kids0 = srv.cpu_s(thread=srv.pid), srv.children_cpu_s()
                r = asyncio.run(run_load(srv.ws_url, n, audio, args.rate, args.chunk_ms, srv.rss_bytes))
                r["server_cpu_s"] = srv.cpu_s() + srv.children_cpu_s() - cpu0
                r["loop_cpu_s"] = srv.cpu_s(thread=srv.pid) - loop0
                r["children_cpu_s"] = srv.children_cpu_s() - kids0
                r["server_cpu"] = r["server_cpu_s"] / (time.perf_counter() - w0)
                r["rss_mb"] = max(r["rss_mb"], 0) + (srv.children_rss_bytes() or 0) / 2 ** 20
        ok = r["p95"] <= TARGET_P95_MS and r["lost"] == 0 and r["errors"] == 0
        r["server_ms_per_stream_s"] = 1000.0 * r["server_cpu_s"] / (n * args.seconds)
        loop_ms = 1000.0 * r["loop_cpu_s"] / (n * args.seconds) if "loop_cpu_s" in r else None
        kids_ms = 1000.0 * r["children_cpu_s"] / (n * args.seconds) \
            if "children_cpu_s" in r and args.engine != "thread" else None
        r["ok"] = ok
        r["machine_gflops"] = gflops
        r["loadavg"] = os.getloadavg()
        rows.append(r)
        print(f"| {n:3d} | {r['p50']:6.1f} | {r['p95']:6.1f} | {r['p99']:6.1f} | {r['lost']:11d} | "
              f"{r['errors']:6d} | {r['rss_mb']:13.0f} | {100 * r['server_cpu']:9.0f}% | "
              f"{r['server_ms_per_stream_s']:31.2f} | {'-' if loop_ms is None else f'{loop_ms:.2f}':>19} | {'-' if kids_ms is None else f'{kids_ms:.2f}':>25} | {100 * r['client_cpu']:9.0f}% | {r['engine']['round_size_mean']:13} | "
              f"{r['engine']['push_audio_ms_p50']:13} | {gflops:15.0f} | {'yes' if ok else 'NO':>4} |", flush=True)
        if ok:
            best = r
        elif not args.all:
            break
    print()
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"engine": args.engine or "default", "loop": args.loop or "default", "round_ms": args.round_ms, "seconds": args.seconds, "rate": args.rate,
                       "cores": os.cpu_count(), "rows": rows}, f, indent=1)
    if best:
        print(f"largest passing N: {best['n']} (p95 {best['p95']:.0f} ms, server RSS {best['rss_mb']:.0f} MB)")
    else:
        print("no N passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
