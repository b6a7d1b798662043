"""The network side's floor: what receiving N paced streams costs a server that does nothing else.

    python benchmarks/bench_ws_floor.py [--n 40] [--seconds 20]

``live2d-sync serve`` spends part of its CPU on its event loop (see bench_load's "of which event
loop" column). This measures what that part would cost with no engine, no protocol and no
replies, on the same load: N websockets, each sending one 640-byte message (20 ms of 16 kHz PCM)
every 20 ms, phases spread over the period, the client in this process and the server in a
child. Servers:

- ``aiohttp``: an aiohttp websocket handler that reads each message and drops it (serve's
  publisher sockets, less everything serve does with the audio);
- ``aiohttp+write``: the same, writing one 80-byte text frame every second message the way
  serve writes (``server.app._writable``, ``server.protocol.ws_text_frames``; serve's one write
  per recipient per 40 ms round);
- ``asyncio``: a bare asyncio Protocol that answers the upgrade and discards the bytes (the event
  loop's own cost per message, under any websocket library).

Each on asyncio's event loop, on ``serve``'s (``RoundLoop``, each websocket's socket read once
per 40 ms round as serve reads its publishers', ``server/eventloop.py``) and on uvloop (when
installed). Prints server CPU ms per stream-second (user + system over the run, divided by N x
seconds).
"""
from __future__ import annotations

import argparse
import asyncio
import base64
import hashlib
import os
import socket
import subprocess
import sys
import time

WS_GUID = b"258EAFA5-E914-47DA-95CA-C5AB0DC85B11"  # RFC 6455's accept-key suffix
MESSAGE_BYTES = 640       # 20 ms of 16 kHz PCM16
PERIOD_MS = 20


class _Discard(asyncio.Protocol):
    """Answers the websocket upgrade, then drops every byte: no framing, no task per message."""

    def connection_made(self, transport):
        self.transport, self.head, self.upgraded = transport, b"", False
        defer = getattr(asyncio.get_running_loop(), "defer_reads", None)
        if defer is not None:
            defer(transport.get_extra_info("socket"))

    def data_received(self, data):
        if self.upgraded:
            return
        self.head += data
        if b"\r\n\r\n" not in self.head:
            return
        key = next(line.split(b":", 1)[1].strip() for line in self.head.split(b"\r\n")
                   if line.lower().startswith(b"sec-websocket-key:"))
        accept = base64.b64encode(hashlib.sha1(key + WS_GUID).digest())
        self.transport.write(b"HTTP/1.1 101 Switching Protocols\r\nUpgrade: websocket\r\n"
                             b"Connection: Upgrade\r\nSec-WebSocket-Accept: " + accept + b"\r\n\r\n")
        self.upgraded = True


ROUND_MS = 40   # serve's round period, for the RoundLoop rows


async def _rounds(loop) -> None:
    """The RoundLoop's deferred sockets read once per ROUND_MS, as serve's engine worker sets it."""
    due = time.perf_counter()
    while True:
        due += ROUND_MS / 1000
        loop.defer_reads_until(due)
        await asyncio.sleep(max(0.0, due - time.perf_counter()))


async def _serve(kind: str, port: int) -> None:
    loop = asyncio.get_running_loop()
    defer = getattr(loop, "defer_reads", None)
    if defer is not None:
        loop.create_task(_rounds(loop))
    if kind == "asyncio":
        await loop.create_server(_Discard, "127.0.0.1", port)
    else:
        from aiohttp import WSMsgType, web

        from server.app import _writable
        from server.protocol import ws_text_frames
        write = kind == "aiohttp+write"
        frame = ws_text_frames(["x" * 80])  # one 80-byte event, framed as serve frames a round's

        async def handle(request):
            ws = web.WebSocketResponse(compress=False)
            await ws.prepare(request)
            if defer is not None:
                defer(request.transport.get_extra_info("socket"))
            n = 0
            while (await ws.receive()).type == WSMsgType.BINARY:
                n += 1
                if write and n % 2 == 0:
                    _writable(ws).write(frame)   # serve's direct write to a socket that keeps up
            return ws

        app = web.Application()
        app.router.add_get("/s", handle)
        runner = web.AppRunner(app, access_log=None)
        await runner.setup()
        await web.TCPSite(runner, "127.0.0.1", port).start()
    print("ready", flush=True)
    await asyncio.Event().wait()


async def _client(url: str, n: int, seconds: float) -> None:
    import aiohttp

    async def one(session, i):
        async with session.ws_connect(url, compress=0) as ws:
            await asyncio.sleep(i * PERIOD_MS / 1000 / n)
            t0, k, msg = time.perf_counter(), 0, b"\0" * MESSAGE_BYTES
            while time.perf_counter() - t0 < seconds:
                await ws.send_bytes(msg)
                k += 1
                await asyncio.sleep(max(0.0, t0 + k * PERIOD_MS / 1000 - time.perf_counter()))

    async with aiohttp.ClientSession(connector=aiohttp.TCPConnector(limit=0)) as session:
        await asyncio.gather(*(one(session, i) for i in range(n)))


def _cpu_s(pid: int) -> float:
    fields = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def measure(kind: str, loop: str, n: int, seconds: float) -> float:
    """Server CPU ms per stream-second for one server kind on one event loop."""
    port = _free_port()
    proc = subprocess.Popen([sys.executable, __file__, "--serve", kind, "--loop", loop, "--port", str(port)],
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.5)
        cpu0 = _cpu_s(proc.pid)
        asyncio.run(_client(f"ws://127.0.0.1:{port}/s", n, seconds))
        return 1000.0 * (_cpu_s(proc.pid) - cpu0) / (n * seconds)
    finally:
        proc.kill()
        proc.wait()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--n", type=int, default=40)
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--serve", choices=["aiohttp", "aiohttp+write", "asyncio"], help=argparse.SUPPRESS)
    ap.add_argument("--loop", default="asyncio", help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.serve:
        if a.loop == "uvloop":
            import uvloop
            uvloop.run(_serve(a.serve, a.port))
        elif a.loop == "round":
            from server.eventloop import RoundLoop
            with asyncio.Runner(loop_factory=RoundLoop) as runner:
                runner.run(_serve(a.serve, a.port))
        else:
            asyncio.run(_serve(a.serve, a.port))
        return 0
    try:
        import uvloop  # noqa: F401
        loops = ["asyncio", "round", "uvloop"]
    except ImportError:
        loops = ["asyncio", "round"]
    print(f"N = {a.n} websockets, one {MESSAGE_BYTES}-byte message each every {PERIOD_MS} ms for {a.seconds:g} s; "
          f"{os.cpu_count()} cores\n")
    names = {"asyncio": "asyncio loop", "round": "serve's loop (read per round)", "uvloop": "uvloop"}
    print("| server | " + " | ".join(f"{names[lp]}: CPU ms per stream-second" for lp in loops) + " |")
    print("|---|" + "---|" * len(loops))
    for kind in ("aiohttp", "aiohttp+write", "asyncio"):
        print(f"| {kind} | " + " | ".join(f"{measure(kind, lp, a.n, a.seconds):.2f}" for lp in loops) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
