"""Latency of the live service: real speech, paced in real time, in 20 ms messages.

    python benchmarks/bench_latency.py                 # starts its own server
    python benchmarks/bench_latency.py --url ws://127.0.0.1:8765 --seconds 60

Latency of a frame = (wall time its viseme event arrives) - (wall time the message holding the
audio at the frame's t_ms was sent). It is split, for each frame, into
  lookahead     the engine's stated lookahead_ms (the `ready` message),
  engine grid   audio the engine needs beyond that before it releases the frame (10 ms hops, the
                frame grid, the timeline filters), found by replaying the same audio offline
                in 1 ms pushes,
  chunking      waiting for the 20 ms message that completes the needed audio,
  processing    the engine's work on the server (median round time, from /v1/stats),
  transport     the rest: websocket, event loop, JSON, both directions on loopback.
"""
from __future__ import annotations

import argparse
import asyncio
import bisect
import json
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CLIP_DIRS = [ROOT / "tests" / "data" / "real", ROOT.parent / "shared" / "data" / "real_dev"]


def speech(seconds: float, rate: int) -> np.ndarray:
    """At least `seconds` of real speech (the test and dev recordings, concatenated) as int16."""
    import soundfile as sf
    import soxr
    files = sorted({p.name: p for d in CLIP_DIRS if d.is_dir() for p in sorted(d.glob("*.wav"))}.values())
    if not files:
        raise SystemExit("no speech recordings found in " + ", ".join(map(str, CLIP_DIRS)))
    out, have = [], 0.0
    while have < seconds:
        for f in files:
            x, r = sf.read(str(f), dtype="float32", always_2d=True)
            x = x.mean(axis=1)
            if r != rate:
                x = soxr.resample(x, r, rate)
            out.append(x)
            out.append(np.zeros(int(0.3 * rate), np.float32))  # a breath between sentences
            have += len(x) / rate + 0.3
            if have >= seconds:
                break
    y = np.concatenate(out)[: int(seconds * rate)]
    return np.clip(np.round(y * 32768), -32768, 32767).astype(np.int16)


async def paced_chunks(audio: np.ndarray, rate: int, chunk_ms: float, t0: float):
    step = int(rate * chunk_ms / 1000)
    for start in range(0, len(audio), step):
        piece = audio[start:start + step]
        due = t0 + (start + len(piece)) / rate
        delay = due - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        yield piece.astype("<i2").tobytes()


def stats(url: str) -> dict:
    http = "http" + url[2:] if url.startswith("ws") else url
    with urllib.request.urlopen(http + "/v1/stats", timeout=10) as r:
        return json.loads(r.read())


def need_ms(audio: np.ndarray, rate: int, fps: float, mouth_set: str = "canonical") -> dict[int, float]:
    """For each frame, the audio time (ms) at which the engine releases it, to 1 ms."""
    from live2d_sync.engine.lipsync import LipSync
    s = LipSync(sample_rate=rate, fps=int(fps), mouth_set=mouth_set)
    x = audio.astype(np.float32) / 32768
    step = max(1, rate // 1000)
    out = {}
    for i in range(0, len(x), step):
        for f in s.push(x[i:i + step]):
            out[f.frame] = 1000.0 * min(len(x), i + step) / rate
    return out


def split(result, lookahead_ms: float, processing_ms: float, need: dict[int, float]) -> dict[str, float]:
    ends = [n for n, _ in result.sent]
    rate = result.sample_rate
    parts = {k: [] for k in ("lookahead", "engine grid", "chunking", "processing", "transport", "total")}
    for e, arrived in zip(result.frames, result.arrivals_s):
        if e["frame"] not in need:
            continue
        s_frame = int(e["t_ms"] * rate / 1000)
        s_need = int(round(need[e["frame"]] * rate / 1000)) - 1
        i, j = bisect.bisect_right(ends, s_frame), bisect.bisect_right(ends, s_need)
        if j >= len(ends):
            continue
        sent_frame, sent_need = result.sent[i][1], result.sent[j][1]
        total = 1000 * (arrived - sent_frame)
        wait = 1000 * (sent_need - sent_frame)
        audio_wait = need[e["frame"]] - e["t_ms"]
        parts["total"].append(total)
        parts["lookahead"].append(lookahead_ms)
        parts["engine grid"].append(audio_wait - lookahead_ms)
        parts["chunking"].append(wait - audio_wait)
        parts["processing"].append(processing_ms)
        parts["transport"].append(total - wait - processing_ms)
    return {k: float(np.mean(v)) if v else float("nan") for k, v in parts.items()}


async def measure(url: str, audio: np.ndarray, rate: int, chunk_ms: float, room: str):
    from server.client import publish, ws_url
    before = stats(url)
    result = await publish(ws_url(url, "/v1/stream", room), paced_chunks(audio, rate, chunk_ms, time.perf_counter()),
                           rate, "pcm16", 1, timeout_s=60)
    after = stats(url)
    return result, before, after


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--url", default=None, help="a running server (default: start one)")
    ap.add_argument("--seconds", type=float, default=30.0)
    ap.add_argument("--rate", type=int, default=16000,
                    help="stream sample rate (the mic page sends 16000; a browser's native rate is 48000)")
    ap.add_argument("--chunk-ms", type=float, default=20.0)
    ap.add_argument("--engine", choices=["thread", "process"], default=None,
                    help="the started server's engine (serve --engine; default: serve's)")
    args = ap.parse_args(argv)

    from server.testing import ServerProcess
    proc = None
    url = args.url
    if url is None:
        proc = ServerProcess(*(["--engine", args.engine] if args.engine else [])).__enter__()
        url = proc.ws_url
    try:
        audio = speech(args.seconds, args.rate)
        result, before, after = asyncio.run(measure(url, audio, args.rate, args.chunk_ms, "bench-latency"))
    finally:
        if proc:
            proc.__exit__(None, None, None)
    lat = result.latencies_ms()
    lookahead = float(result.ready["lookahead_ms"])
    eng = after["engine"]
    processing = eng["round_ms_p50"] or 0.0
    parts = split(result, lookahead, processing, need_ms(audio, args.rate, result.ready["fps"]))
    p50, p95, p99 = np.percentile(lat, [50, 95, 99])
    print(f"live2d-sync latency: {args.seconds:g} s of real speech at {args.rate} Hz, pcm16, "
          f"{args.chunk_ms:g} ms messages, paced in real time; {len(lat)} frames")
    print()
    print(f"| {'':<22} | {'p50':>7} | {'p95':>7} | {'p99':>7} | {'max':>7} |")
    print(f"|{'-' * 24}|{'-' * 9}|{'-' * 9}|{'-' * 9}|{'-' * 9}|")
    print(f"| {'event - audio sent':<22} | {p50:7.1f} | {p95:7.1f} | {p99:7.1f} | {lat.max():7.1f} |")
    print()
    print("split of the mean (ms):")
    names = list(parts)
    print("| " + " | ".join(f"{n:>11}" for n in names) + " |")
    print("|" + "|".join("-" * 13 for _ in names) + "|")
    print("| " + " | ".join(f"{parts[n]:11.2f}" for n in names) + " |")
    print()
    print(f"engine rounds: p50 {eng['round_ms_p50']} ms, p95 {eng['round_ms_p95']} ms; "
          f"queue wait p50 {eng['queue_wait_ms_p50']} ms; audio per push p50 {eng['push_audio_ms_p50']} ms")
    print(f"target p95 <= 150 ms: {'PASS' if p95 <= 150 else 'FAIL'} (goal < 100 ms: "
          f"{'met' if p95 < 100 else 'not met'})")
    return 0 if p95 <= 150 else 1


if __name__ == "__main__":
    sys.exit(main())
