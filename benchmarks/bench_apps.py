"""The live drivers' added latency and CPU: `live2d-sync vts` and `live2d-sync vmc`.

Run by hand:  python benchmarks/bench_apps.py [--seconds 20]

1. Latency (in-process): a real server on port 0, a ~20 s speech file streamed to its room in
   real time, a VMC driver following the room. For every viseme frame, the time from the
   event's receipt to the first 60 Hz tick that sends it; and a check that every tick sent the
   newest frame received (no buffering).
2. CPU (child processes, from /proc): `vmc` and `vts` (against tests/vts_standin.py) following
   the room (the engine runs in the server), and the same with `--file` (the engine in the
   driver's own process), as CPU seconds per second of speech.
"""
from __future__ import annotations

import argparse
import asyncio
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from server.app import ServerConfig  # noqa: E402
from server.client import stream_file  # noqa: E402
from server.testing import ServerThread  # noqa: E402


def speech(seconds: float, path: Path) -> Path:
    clips = [sf.read(str(ROOT / "tests/data/real" / f"{n}.wav"), dtype="int16")[0]
             for n in ("LJ001-0002", "bobby", "mfa_michael")]
    gap = np.zeros(4000, np.int16)
    out, n = [], 0
    while n < seconds * 16000:
        for c in clips:
            out += [c, gap]
            n += len(c) + len(gap)
    sf.write(str(path), np.concatenate(out)[: int(seconds * 16000)], 16000, subtype="PCM_16")
    return path


def latency(srv: ServerThread, wav: Path) -> dict:
    from live2d_sync.apps.follow import Mouth, drive, follow_room
    from live2d_sync.apps.vmc import VMCSender, config_for

    async def main():
        mouth = Mouth(["vowels"], 24, {"vowels": config_for("vrm0")})
        sender = VMCSender(mouth, "127.0.0.1", 9, "vrm0")   # discard port: nobody listens
        stop, record = asyncio.Event(), []
        newest_ok = []
        inner = sender.send

        def send(now):
            newest_ok.append(mouth.seq)   # what the mouth holds at this tick is what goes out
            inner(now)

        async def publish():
            await asyncio.sleep(0.5)
            await stream_file(srv.ws_url, "bench", wav, realtime=True)
            await asyncio.sleep(0.8)
            stop.set()

        await drive(mouth, lambda s: follow_room(mouth, srv.http_url, "bench", stop=s, log=lambda x: None),
                    send, stop=stop, record=record, extra=[publish()])
        return record, newest_ok

    record, held = asyncio.run(main())
    first = {}
    for r in record:
        if r.recv_s is not None and r.seq not in first:
            first[r.seq] = 1000 * (r.send_s - r.recv_s)
    w = np.array(list(first.values()))
    return {"frames": len(w), "p50_ms": float(np.median(w)), "p95_ms": float(np.percentile(w, 95)),
            "max_ms": float(w.max()), "newest": all(a == r.seq for a, r in zip(held, record))}


def cpu_s(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def run_child(args: list[str], srv: ServerThread | None, wav: Path, seconds: float) -> float:
    """CPU seconds of one driver process per second of speech."""
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", XDG_CONFIG_HOME=tempfile.mkdtemp())
    p = subprocess.Popen([sys.executable, "-m", "live2d_sync.cli", *args, "-q"], cwd=ROOT, env=env)
    try:
        if srv is None:   # --file: runs the file and exits
            deadline = time.monotonic() + seconds + 60
            last = 0.0
            while p.poll() is None and time.monotonic() < deadline:
                last = cpu_s(p.pid)
                time.sleep(0.05)
            return last / seconds
        time.sleep(3.0)   # imports and connection
        before = cpu_s(p.pid)
        asyncio.run(stream_file(srv.ws_url, "bench", wav, realtime=True))
        return (cpu_s(p.pid) - before) / seconds
    finally:
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
            p.wait(10)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0)
    a = ap.parse_args()
    sys.path.insert(0, str(ROOT / "tests"))
    from vts_standin import VTSStandIn

    with tempfile.TemporaryDirectory() as tmp, ServerThread(ServerConfig(port=0)) as srv, VTSStandIn() as vts:
        wav = speech(a.seconds, Path(tmp) / "speech.wav")
        lat = latency(srv, wav)
        print(f"latency: {lat['frames']} frames; event receipt -> send p50 {lat['p50_ms']:.1f} ms, "
              f"p95 {lat['p95_ms']:.1f} ms, max {lat['max_ms']:.1f} ms; every tick sent the newest frame: {lat['newest']}")
        rows = [
            ("vmc --room", ["vmc", "--room", "bench", "--server", srv.http_url, "--port", "9"], srv),
            ("vts --room", ["vts", "--room", "bench", "--server", srv.http_url, "--vts-url", vts.url], srv),
            ("vmc --file", ["vmc", "--file", str(wav), "--port", "9"], None),
            ("vts --file", ["vts", "--file", str(wav), "--vts-url", vts.url], None),
        ]
        for name, args, s in rows:
            c = run_child(args, s, wav, a.seconds)
            print(f"cpu: {name:11s} {c * 1000:6.1f} ms CPU per s of speech ({100 * c:.1f} % of a core)")
        print(f"(VTS stand-in injections received: {len(vts.injections)})")


if __name__ == "__main__":
    main()
