"""Composited frames for OBS viewers: what it costs to draw a state, and the frame rate the
server sustains for 50 viewers of one room.

    python benchmarks/bench_compositing.py
    python benchmarks/bench_compositing.py --viewers 100 --character nova

1. Compositing: each distinct state (mouth x eyes) drawn and PNG-encoded once (cold), and the
   cached lookup every later frame of that state costs.
2. Serving: V viewers on /v1/obs of one room while a publisher streams speech at 24 fps in real
   time, then at 60 fps paced at 1x, 2x, 4x, ... real time, so frames come up to many times
   faster than an OBS source needs. Reported per speed: frames per second each viewer received,
   frames dropped (by design a slow viewer drops frames: an OBS page only needs the newest
   picture), server CPU and PNG encodes. The sustained rate is the highest at which every viewer
   still gets at least 99% of the frames.
"""
from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).parent))

from bench_latency import speech  # noqa: E402


def composite_costs(character: str | None) -> dict:
    from live2d_sync.characters.character import DEFAULT_CHARACTER, load_character
    from live2d_sync.characters.compositor import Compositor
    from live2d_sync.engine.visemes import CANONICAL
    ch = load_character(character or DEFAULT_CHARACTER)
    comp = Compositor(ch)
    cold, sizes = [], []
    for v in CANONICAL:
        for closed in (False, True):
            t = time.perf_counter()
            png = comp.compose_png(v, eyes_closed=closed)
            cold.append(time.perf_counter() - t)
            sizes.append(len(png))
    t = time.perf_counter()
    n = 0
    for _ in range(200):
        for v in CANONICAL:
            comp.compose_png(v, eyes_closed=False)
            n += 1
    warm = (time.perf_counter() - t) / n
    return {"name": ch.name if hasattr(ch, "name") else character, "size": comp.size,
            "states": len({comp.state(v, c) for v in CANONICAL for c in (False, True)}),
            "cold_ms_mean": 1000 * float(np.mean(cold)), "cold_ms_max": 1000 * float(np.max(cold)),
            "cached_us": 1e6 * warm, "png_kb_mean": float(np.mean(sizes)) / 1024}


async def viewer(session, url: str, counts: dict, stop: asyncio.Event):
    import aiohttp
    frames, sprites, times = 0, 0, []
    async with session.ws_connect(url, max_msg_size=0) as ws:
        counts["connected"] += 1
        while not stop.is_set():
            try:
                msg = await asyncio.wait_for(ws.receive(), 1.0)
            except asyncio.TimeoutError:
                continue
            if msg.type == aiohttp.WSMsgType.BINARY:
                sprites += 1
            elif msg.type == aiohttp.WSMsgType.TEXT:
                if '"frame":' in msg.data:
                    frames += 1
                    times.append(time.perf_counter())
                if '"event":"end"' in msg.data:
                    break
            else:
                break
    return {"frames": frames, "sprites": sprites, "times": times}


async def speed_chunks(audio: np.ndarray, rate: int, chunk_ms: float, speed: float):
    step = int(rate * chunk_ms / 1000)
    t0 = time.perf_counter()
    for start in range(0, len(audio), step):
        piece = audio[start:start + step]
        delay = t0 + (start + len(piece)) / rate / speed - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        yield piece.astype("<i2").tobytes()


async def serve_run(url: str, viewers: int, audio: np.ndarray, rate: int, fps: int, speed: float, room: str):
    import aiohttp
    from server.client import publish, ws_url
    stop = asyncio.Event()
    counts = {"connected": 0}
    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=0)) as session:
        tasks = [asyncio.ensure_future(viewer(session, ws_url(url, "/v1/obs", room), counts, stop))
                 for _ in range(viewers)]
        for _ in range(200):
            if counts["connected"] == viewers:
                break
            await asyncio.sleep(0.05)
        await asyncio.sleep(0.5)  # the idle frame reaches everyone first
        chunks = speed_chunks(audio, rate, 20, speed)
        t0 = time.perf_counter()
        result = await publish(ws_url(url, "/v1/stream", room), chunks, rate, "pcm16", 1, fps=fps,
                               session=session, timeout_s=120)
        t1 = time.perf_counter()
        done = await asyncio.wait_for(asyncio.gather(*tasks), 60)
        stop.set()
    return result, done, t1 - t0


def stats(url: str) -> dict:
    with urllib.request.urlopen("http" + url[2:] + "/v1/stats", timeout=10) as r:
        return json.loads(r.read())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--viewers", type=int, default=50)
    ap.add_argument("--seconds", type=float, default=10.0, help="wall time of each run")
    ap.add_argument("--speeds", type=lambda v: [float(x) for x in v.split(",")], default=[1, 2, 4, 8, 16],
                    help="speeds of the 60 fps runs, times real time")
    ap.add_argument("--character", default=None)
    args = ap.parse_args(argv)
    from server.testing import ServerProcess

    c = composite_costs(args.character)
    print(f"live2d-sync compositing: character {c['name']} at {c['size'][0]}x{c['size'][1]}, "
          f"{c['states']} distinct states (12 mouths x eyes open/closed)")
    print()
    print("| per state                            | value     |")
    print("|--------------------------------------|-----------|")
    print(f"| composite + PNG encode, cold (mean)  | {c['cold_ms_mean']:6.1f} ms |")
    print(f"| composite + PNG encode, cold (max)   | {c['cold_ms_max']:6.1f} ms |")
    print(f"| cached lookup                        | {c['cached_us']:6.1f} us |")
    print(f"| PNG size (mean)                      | {c['png_kb_mean']:6.1f} KB |")
    print()

    rate = 48000
    extra = ["--character", args.character] if args.character else []
    runs = [("24 fps, real time", 24, 1.0)] + [(f"60 fps, {k:g}x real time", 60, k) for k in args.speeds]
    print(f"| {args.viewers} viewers of one room | frames made/s | fps per viewer (min / median) | "
          f"frames to viewers/s | dropped (worst viewer) | server CPU | encodes |")
    print("|---|---|---|---|---|---|---|")
    sustained = 0.0
    with ServerProcess("--max-speed", "1000", "--max-watchers", str(args.viewers + 10), *extra) as srv:
        for i, (label, fps, speed) in enumerate(runs):
            audio = speech(args.seconds * speed, rate)
            cpu0 = srv.cpu_s()
            result, done, wall = asyncio.run(serve_run(srv.ws_url, args.viewers, audio, rate, fps, speed, f"comp{i}"))
            cpu = (srv.cpu_s() - cpu0) / wall
            st = stats(srv.ws_url)
            produced = len(result.frames)
            got = np.array([d["frames"] for d in done])
            fpsv = got / wall
            worst = float(np.max(np.maximum(0, produced - got))) / max(1, produced)
            if worst <= 0.01:
                sustained = max(sustained, produced / wall)
            print(f"| {label} | {produced / wall:7.1f} | {fpsv.min():6.1f} / {np.median(fpsv):6.1f} | "
                  f"{fpsv.sum():9.0f} | {100 * worst:5.1f}% | {100 * cpu:4.0f}% | "
                  f"{sum(st['encodes'].values())} |", flush=True)
    print()
    print(f"sustained: {sustained:.0f} frames/s to each of {args.viewers} viewers "
          f"({sustained * args.viewers:.0f} frame messages/s), each state encoded once")
    return 0


if __name__ == "__main__":
    sys.exit(main())
