"""Where a driver's frames come from, and the ticker that sends the newest one at 60 Hz.

A :class:`Mouth` turns viseme frames (12 canonical probabilities and an intensity) into rig
values through :class:`live2d_sync.engine.rigs.RigFollower`, one follower per rig a driver
needs. Frames arrive at the stream's fps (24 by default) from one of three sources:

- :func:`follow_room`: a watcher of a running server's room (``/v1/watch``), reconnecting
  with backoff when the server goes away, following whichever publisher streams to the room;
- :func:`follow_file`: the engine in-process on a file, paced in real time;
- :func:`follow_mic`: the engine in-process on the microphone.

:func:`run_ticks` calls the driver's ``send`` at a fixed rate (60 Hz); each send carries the
newest frame's values as they are (no buffering, no interpolation towards a later frame, so no
latency is added beyond the wait for the next tick). When the room goes quiet (an ``end``
event, or no frame for :data:`QUIET_S`), the mouth is fed resting frames at the stream's fps,
so the followers' own release eases it shut.
"""
from __future__ import annotations

import asyncio
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Awaitable, Callable, Sequence

import numpy as np

from live2d_sync.engine.visemes import CANONICAL, CLOSED

SEND_HZ = 60.0          # VTube Studio's plugin rate; VMC receivers render at about this rate too
QUIET_S = 0.5           # no frame for this long: the room is quiet, rest the mouth
DEFAULT_SERVER = "http://127.0.0.1:8765"
NEUTRAL = CANONICAL.index("Neutral")

Log = Callable[[str], None]


class FollowError(Exception):
    """A problem that retrying will not fix (a bad room name, a wrong token): one line for the user."""


def probabilities_of(ev: dict) -> np.ndarray:
    """A viseme event's probabilities as an array in canonical order."""
    p = ev.get("probabilities") or {}
    return np.array([float(p.get(n, 0.0)) for n in CANONICAL], np.float32)


def _rest_frame() -> np.ndarray:
    p = np.zeros(len(CANONICAL), np.float32)
    p[NEUTRAL] = 1.0
    return p


@dataclass
class Sent:
    """One tick, for tests and the benchmark: when it went out and which frame it carried."""

    send_s: float
    seq: int                 # frames received so far (0: none yet)
    recv_s: float | None     # perf_counter when the carried frame arrived
    resting: bool


class Mouth:
    """The newest rig values of the stream, per rig, plus when the newest frame arrived."""

    def __init__(self, rigs: Sequence[str], fps: int = 24, configs: dict | None = None, quiet_s: float = QUIET_S):
        self.rigs = tuple(rigs)
        self.configs = dict(configs or {})   # rig -> RigConfig
        self.quiet_s = quiet_s
        self.fps = 0
        self.seq = 0
        self.recv_s: float | None = None
        self.last_frame_s = -float("inf")
        self.ended = True
        self._rest_due: float | None = None
        self._rest = _rest_frame()
        self.set_fps(fps)

    def set_fps(self, fps: int) -> None:
        """A stream at another fps (a new publisher): followers smooth per frame, so start anew."""
        fps = int(fps or 24)
        if fps == self.fps:
            return
        from live2d_sync.engine.rigs import RigFollower, rig_names
        self.fps = fps
        self.followers = {r: RigFollower(r, fps, self.configs.get(r)) for r in self.rigs}
        self._index = {r: {n: i for i, n in enumerate(rig_names(r))} for r in self.rigs}
        self.values = {r: np.asarray(f.push(self._rest, 0.0), np.float64) for r, f in self.followers.items()}

    def names(self, rig: str) -> list[str]:
        """The rig's output names (a config may rename them), in the order of its values."""
        return list(self.followers[rig].names)

    def value(self, rig: str, canonical_name: str) -> float:
        """One channel's newest value, by the rig's canonical channel name."""
        return float(self.values[rig][self._index[rig][canonical_name]])

    def on_frame(self, probabilities: np.ndarray, intensity: float, now: float | None = None,
                 closed: bool = False) -> None:
        """A new frame; ``closed``: the engine showed it as the closed mouth (canonical M)."""
        now = time.perf_counter() if now is None else now
        for r, f in self.followers.items():
            self.values[r] = np.asarray(f.push(probabilities, float(intensity), closed), np.float64)
        self.seq += 1
        self.recv_s = now
        self.last_frame_s = now
        self.ended = False
        self._rest_due = None

    def on_end(self) -> None:
        self.ended = True

    @property
    def resting(self) -> bool:
        return self._rest_due is not None

    def tick(self, now: float) -> None:
        """Called before each send: once quiet, feed resting frames at the stream's fps."""
        if not (self.ended or now - self.last_frame_s > self.quiet_s):
            return
        if self._rest_due is None:
            # Rest from when the quiet began (an end: now; silence: QUIET_S after the last frame).
            self._rest_due = now if self.ended else min(now, self.last_frame_s + self.quiet_s)
        period = 1.0 / self.fps
        n = 0
        while self._rest_due <= now and n < 4 * self.fps:  # at most 4 s of catching up at once
            for r, f in self.followers.items():
                self.values[r] = np.asarray(f.push(self._rest, 0.0), np.float64)
            self._rest_due += period
            n += 1
        if self._rest_due <= now:
            self._rest_due = now + period


async def run_ticks(mouth: Mouth, send: Callable[[float], Awaitable[None] | None], stop: asyncio.Event,
                    rate: float = SEND_HZ, record: list[Sent] | None = None) -> None:
    """Send the newest values every 1/rate s (on an absolute schedule, so the rate does not drift)."""
    period = 1.0 / rate
    t0 = time.perf_counter()
    k = 0
    while not stop.is_set():
        now = time.perf_counter()
        mouth.tick(now)
        r = send(now)
        if asyncio.iscoroutine(r):
            await r
        if record is not None:
            record.append(Sent(now, mouth.seq, mouth.recv_s, mouth.resting))
        k += 1
        due = t0 + k * period
        now = time.perf_counter()
        if due < now - period:  # the machine stalled: skip the missed ticks rather than burst
            k = int((now - t0) / period) + 1
            due = t0 + k * period
        await asyncio.sleep(max(0.0, due - now))


def ws_base(server: str) -> str:
    server = server.rstrip("/")
    if server.startswith("http"):
        return "ws" + server[4:]
    if "://" not in server:
        return "ws://" + server
    return server


async def follow_room(mouth: Mouth, server: str, room: str, *, token: str | None = None,
                      stop: asyncio.Event, log: Log = print, max_backoff_s: float = 5.0) -> None:
    """Watch a room until ``stop``; reconnect with backoff when the server goes away."""
    import aiohttp

    from server.client import ws_url
    url = ws_url(ws_base(server), "/v1/watch", room, token)
    shown = ws_url(ws_base(server), "/v1/watch", room, None)
    backoff = 0.25
    down_reported = False
    async with aiohttp.ClientSession() as session:
        while not stop.is_set():
            try:
                async with session.ws_connect(url, heartbeat=20.0, max_msg_size=0) as ws:
                    backoff = 0.25
                    if down_reported:
                        log(f"server back: watching room {room!r}")
                    down_reported = False
                    await _watch(ws, mouth, room, stop, log)
            except aiohttp.WSServerHandshakeError as e:
                if e.status in (401, 403, 404):
                    why = {401: "the server wants a token (--token or $LIVE2D_SYNC_TOKEN)",
                           403: "the server refused this origin or host", 404: "no such endpoint (an old server?)"}
                    raise FollowError(f"cannot watch {shown}: {why[e.status]}") from None
                if not down_reported:
                    log(f"cannot watch {shown} (HTTP {e.status}); retrying")
                    down_reported = True
            except (aiohttp.ClientError, OSError, asyncio.TimeoutError) as e:
                if not down_reported:
                    log(f"cannot reach the server at {server} ({type(e).__name__}: {e}); retrying until it is up")
                    down_reported = True
            mouth.on_end()
            if stop.is_set():
                return
            try:
                await asyncio.wait_for(stop.wait(), backoff)
            except asyncio.TimeoutError:
                pass
            backoff = min(backoff * 2, max_backoff_s)


FATAL_CODES = {"bad_room", "unauthorized", "bad_origin", "bad_host"}


async def _watch(ws, mouth: Mouth, room: str, stop: asyncio.Event, log: Log) -> None:
    import aiohttp
    stopper = asyncio.ensure_future(stop.wait())
    try:
        while True:
            getter = asyncio.ensure_future(ws.receive())
            done, _ = await asyncio.wait({getter, stopper}, return_when=asyncio.FIRST_COMPLETED)
            if getter not in done:
                getter.cancel()
                await ws.close()
                return
            msg = getter.result()
            if msg.type != aiohttp.WSMsgType.TEXT:
                if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING,
                                aiohttp.WSMsgType.ERROR):
                    if not stop.is_set():
                        log("the server closed the watch connection; reconnecting")
                    return
                continue
            now = time.perf_counter()
            ev = json.loads(msg.data)
            kind = ev.get("type")
            if kind == "viseme":
                mouth.on_frame(probabilities_of(ev), float(ev.get("intensity", 0.0)), now,
                               closed=ev.get("canonical") == CLOSED["canonical"])
            elif kind == "ready":
                mouth.set_fps(int(ev.get("fps", 24)))
                log(f"room {room!r}: a stream started ({ev.get('fps', 24)} fps)")
            elif kind == "end":
                mouth.on_end()
                log(f"room {room!r}: the stream ended ({ev.get('reason', 'end')}); resting the mouth")
            elif kind == "watching":
                log(f"watching room {room!r}" + (" (a stream is live)" if ev.get("streaming") else
                                                 " (waiting for a publisher)"))
            elif kind == "error":
                code = ev.get("code", "error")
                if code in FATAL_CODES:
                    raise FollowError(f"the server refused to watch room {room!r}: {code}: {ev.get('message', '')}")
                log(f"the server: {code}: {ev.get('message', '')}; retrying")
                return
    finally:
        stopper.cancel()


def _new_engine(sample_rate: int, fps: int):
    from live2d_sync.engine.lipsync import LipSync
    return LipSync(sample_rate=sample_rate, fps=fps)


def _deliver(mouth: Mouth, frames) -> None:
    now = time.perf_counter()
    for f in frames:
        mouth.on_frame(np.array([f.probabilities[n] for n in CANONICAL], np.float32), f.intensity, now,
                       closed=f.canonical == CLOSED["canonical"])


async def follow_file(mouth: Mouth, path: str | Path, *, fps: int = 24, stop: asyncio.Event,
                      chunk_ms: float = 20.0, realtime: bool = True, log: Log = print) -> None:
    """The engine in-process on a file, paced as if it were being captured now."""
    from live2d_sync.engine.audio import MODEL_SAMPLE_RATE, load_audio
    samples = load_audio(path)
    ls = _new_engine(MODEL_SAMPLE_RATE, fps)
    mouth.set_fps(fps)
    step = max(1, int(MODEL_SAMPLE_RATE * chunk_ms / 1000.0))
    t0 = time.perf_counter()
    for start in range(0, len(samples), step):
        if stop.is_set():
            return
        piece = samples[start:start + step]
        if realtime:
            delay = t0 + (start + len(piece)) / MODEL_SAMPLE_RATE - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
        _deliver(mouth, ls.push(piece))
    _deliver(mouth, ls.flush())
    mouth.on_end()
    log(f"{Path(path).name}: {len(samples) / MODEL_SAMPLE_RATE:.2f} s done")


async def follow_mic(mouth: Mouth, *, fps: int = 24, device=None, sample_rate: int | None = None,
                     stop: asyncio.Event, chunk_ms: float = 20.0, log: Log = print) -> None:
    """The engine in-process on the microphone, until ``stop``."""
    from server.client import _mic_chunks, open_microphone
    try:
        info, sample_rate = open_microphone(device, sample_rate)
    except LookupError as e:
        raise FollowError(f"{e} or use --file") from None
    ls = _new_engine(sample_rate, fps)
    mouth.set_fps(fps)
    log(f"listening to {info['name']} at {sample_rate} Hz")
    async for data in _mic_chunks(sample_rate, chunk_ms, device, stop):
        _deliver(mouth, ls.push(np.frombuffer(data, "<i2")))
    mouth.on_end()


@dataclass
class Script:
    """Frames given up front (tests, benchmarks): pushed at their fps, then an end."""

    frames: list[tuple[np.ndarray, float]]
    fps: int = 24
    arrivals: list[float] = field(default_factory=list)

    async def run(self, mouth: Mouth, stop: asyncio.Event) -> None:
        mouth.set_fps(self.fps)
        t0 = time.perf_counter()
        for k, (p, i) in enumerate(self.frames):
            delay = t0 + k / self.fps - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
            if stop.is_set():
                return
            mouth.on_frame(np.asarray(p, np.float32), i)
            self.arrivals.append(mouth.recv_s)
        mouth.on_end()


async def drive(mouth: Mouth, source: Callable[[asyncio.Event], Awaitable[None]],
                send: Callable[[float], Awaitable[None] | None], *, stop: asyncio.Event | None = None,
                rate: float = SEND_HZ, linger_s: float = 0.8, record: list[Sent] | None = None,
                extra: Sequence[Awaitable[None]] = ()) -> None:
    """Run a source and the ticker together. When the source finishes (a file's end), keep
    sending for ``linger_s`` so the mouth rests, then stop. ``extra`` tasks (a VTS connection)
    run alongside; an exception in any of them stops all and is raised."""
    stop = stop or asyncio.Event()

    async def source_then_linger():
        await source(stop)
        if not stop.is_set():
            try:
                await asyncio.wait_for(stop.wait(), linger_s)
            except asyncio.TimeoutError:
                pass
        stop.set()

    tasks = [asyncio.ensure_future(source_then_linger()), asyncio.ensure_future(run_ticks(mouth, send, stop, rate, record))]
    tasks += [asyncio.ensure_future(t) for t in extra]
    try:
        while True:
            done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
            for t in done:
                if t.exception() is not None:
                    raise t.exception()
            if stop.is_set() or not pending:
                break
        stop.set()
        await asyncio.wait(tasks, timeout=2.0)
    finally:
        stop.set()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
