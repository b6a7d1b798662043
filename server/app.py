"""The aiohttp service: pages, websocket endpoints, export, security checks.

Thin asyncio drivers around ``server.protocol`` (rules, rooms) and ``server.engine`` (the one
place that calls the engine). See ``docs/protocol.md`` for the wire protocol.
"""
from __future__ import annotations

import asyncio
import contextlib
import hmac
import ipaddress
import logging
import re
import time
import weakref
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from . import __version__
from .engine import EngineWorker
from .protocol import (
    CLOSE_GOING_AWAY, FORMATS, MOUTH_SETS, PROTOCOL_VERSION, SUPPORTED_FPS, EventQueue, Hello, Hub, Limits,
    PcmDecoder, ProtocolError, RateGovernor, dumps, end_message, parse_control, parse_hello, ready_message,
    validate_character, validate_room,
)
from .stage import CharacterArt, Stage, Viewer

log = logging.getLogger("live2d_sync.server")
STATIC = Path(__file__).with_name("static")
LOOPBACK_NAMES = {"localhost", "127.0.0.1", "::1", "[::1]"}
EXPORT_TYPES = {"json": "application/json", "frames": "application/json", "tsv": "text/tab-separated-values",
                "xml": "application/xml", "dat": "text/plain"}


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    # Extra page origins allowed to open websockets (an overlay tool on another port, say).
    allow_origins: tuple[str, ...] = ()
    default_character: str | None = None  # None: the compositing package's DEFAULT_CHARACTER
    limits: Limits = field(default_factory=Limits)
    # Load the model (and the default character) before accepting, so the first stream does
    # not pay for it.
    preload: bool = True
    # Where engine rounds run: "thread" (in this process; the default for an embedded server and
    # the tests) or "process" (child processes; `serve`'s default, one per core).
    engine: str = "thread"
    # Under load, an engine round starts at most this often (None: EngineWorker.ROUND_PERIOD_MS):
    # longer rounds cost less CPU per stream and add wait (docs/performance.md, Load).
    round_ms: float | None = None
    # Engine processes with engine="process" (each holds a share of the streams), and how many
    # streams one takes before the next is used (ProcessBackend.FILL_STREAMS; 1 spreads them
    # from the first).
    engine_processes: int = 1
    engine_fill_streams: int | None = None
    # With engine="process": up to this many streams run on the event loop while no engine
    # process holds any (ProcessBackend.INLINE_STREAMS; 0: every stream in a process).
    engine_inline_streams: int | None = None
    # redis://HOST:PORT/N: share rooms with the other replicas using the same Redis
    # (server.sharing); None: rooms are this process's own.
    redis_url: str | None = None
    # The model every stream and export uses (an ONNX file; None: the shipped one), and the
    # other models a publisher may name in its hello ({"model": NAME}; serve --extra-model,
    # --model-dir). Adapted models (live2d-sync adapt) are ordinary model files.
    model: str | None = None
    models: dict[str, str] = field(default_factory=dict)
    # Where POST /v1/recordings writes the mic page's prompt readings (serve --recordings);
    # None: refused.
    recordings_dir: str | None = None

    def model_path(self, name: str | None) -> str | None:
        """The file of a hello's model name (None: the default model)."""
        if name is None:
            return self.model
        if name not in self.models:
            raise ProtocolError("unknown_model", f"model {name!r} is not available (available: "
                                f"{', '.join(sorted(self.models)) or 'only the default'})")
        return self.models[name]

    def check(self) -> None:
        """Refuse an unsafe configuration before binding anything."""
        if not is_loopback(self.host) and not self.token:
            raise ValueError(f"refusing to listen on {self.host}: a non-loopback address needs --token "
                             "(or LIVE2D_SYNC_TOKEN), since anyone who can reach it could stream and watch")
        if self.round_ms is not None and not 0 <= self.round_ms <= 250:
            raise ValueError(f"--round-ms {self.round_ms:g} is outside 0..250 ms")
        if not 1 <= self.engine_processes <= 64:
            raise ValueError(f"--engine-processes {self.engine_processes} is outside 1..64")
        if self.engine_fill_streams is not None and not 1 <= self.engine_fill_streams <= 100000:
            raise ValueError(f"--engine-fill {self.engine_fill_streams} is outside 1..100000")
        if self.engine_inline_streams is not None and not 0 <= self.engine_inline_streams <= 100000:
            raise ValueError(f"--engine-inline {self.engine_inline_streams} is outside 0..100000")


class Server:
    """Per-app state: rooms, the engine worker, characters, open connections."""

    def __init__(self, config: ServerConfig):
        self.config = config
        self.limits = config.limits
        self.hub = Hub(config.limits)
        self.worker = EngineWorker(config.engine, round_period_ms=config.round_ms,
                                   processes=config.engine_processes, fill_streams=config.engine_fill_streams,
                                   inline_streams=config.engine_inline_streams)
        self.render_executor = ThreadPoolExecutor(1, thread_name_prefix="live2d-render")
        self.export_executor = ThreadPoolExecutor(1, thread_name_prefix="live2d-export")
        self.export_lock = asyncio.Lock()
        self.arts: dict[str, CharacterArt] = {}
        self._art_locks: dict[str, asyncio.Lock] = {}
        self.stages: dict[tuple[str, str], Stage] = {}
        self._warming: set[asyncio.Task] = set()
        self.sockets: weakref.WeakSet = weakref.WeakSet()
        self.connections = 0
        self.lookahead_ms: float | None = None
        self.started_s = time.monotonic()
        self.counters = {"streams": 0, "frames": 0, "errors": 0}
        self.sharing = None  # a server.sharing.Sharing with --redis

    # --- characters ------------------------------------------------------------------------
    def default_character(self) -> str:
        if self.config.default_character:
            return self.config.default_character
        from live2d_sync.characters.character import DEFAULT_CHARACTER
        return DEFAULT_CHARACTER

    async def art(self, name: str) -> CharacterArt:
        name = validate_character(name)
        art = self.arts.get(name)
        if art is not None:
            return art
        known = self.list_characters()
        if name not in known:
            # Checked before anything is loaded or kept, so unknown names cost nothing.
            raise ProtocolError("unknown_character", f"character {name!r} is not available "
                                f"(available: {', '.join(known) or 'none'})")
        lock = self._art_locks.setdefault(name, asyncio.Lock())
        async with lock:
            art = self.arts.get(name)
            if art is None:
                loop = asyncio.get_running_loop()
                compositor = await loop.run_in_executor(self.render_executor, _load_compositor, name)
                art = self.arts[name] = CharacterArt(name, compositor, self.render_executor)
                from live2d_sync.engine.visemes import CANONICAL
                self._warming.add(loop.create_task(art.warm(CANONICAL)))
                self._warming = {t for t in self._warming if not t.done()}
        return art

    def list_characters(self) -> list[str]:
        try:
            from live2d_sync.characters.character import list_characters
            return sorted(list_characters())
        except Exception:  # the server still streams visemes without the art package
            return []


def _load_compositor(name: str):
    from live2d_sync.characters.character import CharacterError, load_character
    from live2d_sync.characters.compositor import Compositor
    try:
        character = load_character(name)
    except CharacterError as e:
        raise ProtocolError("unknown_character", f"character {name!r} is not available: {e}") from None
    except (FileNotFoundError, KeyError) as e:
        raise ProtocolError("unknown_character", f"character {name!r} is not available: {e}") from None
    return Compositor(character)


SERVER = web.AppKey("server", Server)


# --- security ------------------------------------------------------------------------------

def _request_token(request: web.Request) -> str | None:
    auth = request.headers.get("Authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip()
    return request.query.get("token")


def _json_error(err: ProtocolError, status: int | None = None) -> web.Response:
    return web.json_response(err.to_message(), status=status or err.http_status)


@web.middleware
async def security_middleware(request: web.Request, handler):
    srv = request.app[SERVER]
    cfg = srv.config
    if cfg.token:
        given = _request_token(request) or ""
        if not hmac.compare_digest(given.encode(), cfg.token.encode()):
            return _json_error(ProtocolError("unauthorized", "missing or wrong token: pass ?token= or "
                                             "'Authorization: Bearer <token>'"), 401)
    host = request.host or ""
    hostname = urlsplit("//" + host).hostname or ""
    if not cfg.token and not is_loopback(hostname):
        # Without a token, only loopback names: a DNS-rebinding page reaching 127.0.0.1 under
        # its own name is refused here.
        return _json_error(ProtocolError("bad_host", f"Host {host!r} is not a loopback name"), 403)
    origin = request.headers.get("Origin")
    if origin is not None and origin not in cfg.allow_origins:
        parts = urlsplit(origin)
        if parts.scheme not in ("http", "https") or parts.netloc.lower() != host.lower():
            return _json_error(ProtocolError("bad_origin", f"Origin {origin!r} is not allowed: pages must be "
                                             "served by this server, or be listed with --allow-origin"), 403)
    return await handler(request)


# --- websockets ------------------------------------------------------------------------------

async def _prepare(request: web.Request) -> web.WebSocketResponse:
    srv = request.app[SERVER]
    ws = web.WebSocketResponse(max_msg_size=srv.limits.hard_message_bytes, heartbeat=20.0, compress=False)
    if not ws.can_prepare(request).ok:
        raise web.HTTPBadRequest(text=dumps(ProtocolError("bad_message", "this endpoint is a websocket").to_message()),
                                 content_type="application/json")
    await ws.prepare(request)
    srv.sockets.add(ws)
    return ws


def _writable(ws: web.WebSocketResponse):
    """The socket's transport when frames may be written to it as they are: an open,
    uncompressed server websocket whose peer keeps up (no back-pressure); else None, and the
    caller queues for aiohttp's own sender."""
    w = getattr(ws, "_writer", None)
    if w is None or ws.closed or w.compress or w.use_mask or getattr(w, "_closing", True):
        return None
    t = w.transport
    if t is None or t.is_closing() or w.protocol.writing_paused:
        return None
    return t


async def _fail(ws: web.WebSocketResponse, err: ProtocolError) -> None:
    if ws.closed:
        return
    try:
        await ws.send_str(dumps(err.to_message()))
        await ws.close(code=err.close_code, message=err.code.encode())
    except (ConnectionError, RuntimeError):
        pass


class _Connection:
    """Counts a websocket against the connection limit for as long as it is open."""

    def __init__(self, srv: Server):
        self.srv = srv

    def __enter__(self):
        self.srv.connections += 1
        if self.srv.connections > self.srv.limits.max_connections:
            raise ProtocolError("too_many_connections",
                                f"the server has its limit of {self.srv.limits.max_connections} connections open")
        return self

    def __exit__(self, *exc):
        self.srv.connections -= 1
        return False


@contextlib.asynccontextmanager
async def _websocket_errors(ws: web.WebSocketResponse, what: str, count_in: "Server | None" = None):
    """A websocket handler's ending: a refusal is sent as its error message and close code, a
    vanished peer ends quietly, and a bug is logged and reported as ``internal_error``, so no
    connection's failure reaches the server or another client."""
    try:
        yield
    except ProtocolError as e:
        if count_in is not None:
            count_in.counters["errors"] += 1
        await _fail(ws, e)
    except (ConnectionError, asyncio.CancelledError):
        pass
    except Exception as e:
        log.exception("%s failed", what)
        await _fail(ws, ProtocolError("internal_error", f"internal error: {type(e).__name__}: {e}"))


async def handle_stream(request: web.Request) -> web.WebSocketResponse:
    srv = request.app[SERVER]
    ws = await _prepare(request)
    publisher = _Publisher(srv, ws, request.transport.get_extra_info("socket") if request.transport else None)
    async with _websocket_errors(ws, "stream", srv):
        with _Connection(srv):
            room = srv.hub.join_publisher(request.query.get("room"), publisher)
            publisher.room = room
            try:
                if srv.sharing is not None:
                    await srv.sharing.claim(room)  # room_busy when another replica has a publisher
                    publisher.shared = True
                await publisher.run()
            finally:
                publisher.leave()
    return ws


class _Publisher:
    """One publisher connection: hello, audio into the engine worker, events out."""

    # Events the publisher has not read yet; past this it is not reading at all and is closed
    # (about seven minutes of frames at 24 fps).
    MAX_UNSENT = 10_000
    # Audio queued for the engine beyond this makes the reader wait (a faster-than-real-time
    # sender is slowed to the engine's pace instead of filling memory).
    MAX_QUEUED_MS = 2000.0

    def __init__(self, srv: Server, ws: web.WebSocketResponse, sock=None):
        self.srv = srv
        self.ws = ws
        self.sock = sock   # the connection's socket, read once per round once audio flows
        self.room = None
        self.stream = None
        self.job = None
        self.hello: Hello | None = None
        self.decoder: PcmDecoder | None = None
        self.governor: RateGovernor | None = None
        self.frames = 0
        self.out: deque[str] = deque()
        self.out_wake = asyncio.Event()
        self.failed: ProtocolError | None = None
        self.shared = False  # the room is claimed on the bus (--redis): events are published there
        self.pending_warning: str | None = None

    def _broadcast(self, text: str, msg: dict[str, Any]) -> None:
        self.room.broadcast(text, msg)  # local watchers first, with no round trip
        if self.shared:
            self.srv.sharing.published(self.room, text, msg)

    def notify(self, text: str) -> None:
        """A warning for this publisher alone: sent during a stream, else after the next
        ready (so a hello is always answered by ready first)."""
        if self.stream is None:
            self.pending_warning = text
        elif self.failed is None:
            self.out.append(text)
            self.out_wake.set()

    def _emit(self, msg: dict[str, Any]) -> None:
        text = dumps(msg)
        self._broadcast(text, msg)
        if self.failed is not None:
            return
        if len(self.out) >= self.MAX_UNSENT:
            self._fail_soon(ProtocolError("too_large", f"{self.MAX_UNSENT} events are waiting to be read: "
                                          "the client must read what the server sends"))
            return
        self.out.append(text)
        self.out_wake.set()

    def _fail_soon(self, err: ProtocolError) -> None:
        if self.failed is None:
            self.failed = err
            self.out.clear()
            asyncio.get_running_loop().create_task(_fail(self.ws, err))

    async def _sender(self) -> None:
        while True:
            await self.out_wake.wait()
            self.out_wake.clear()
            while self.out:
                await self.ws.send_str(self.out.popleft())

    async def run(self) -> None:
        sender = asyncio.get_running_loop().create_task(self._sender())
        try:
            await self._read()
        finally:
            sender.cancel()

    async def _read(self) -> None:
        limits = self.srv.limits
        while True:
            timeout = limits.hello_timeout_s if self.stream is None else None
            try:
                msg = await self.ws.receive(timeout=timeout)
            except asyncio.TimeoutError:
                raise ProtocolError("hello_timeout", f"no hello within {limits.hello_timeout_s:g} s") from None
            if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED, WSMsgType.ERROR):
                return
            if self.failed is not None:
                return
            if self.stream is None:
                if msg.type == WSMsgType.BINARY:
                    raise ProtocolError("no_hello", 'binary audio before the hello: send {"type": "hello", '
                                        '"sample_rate": ..., "format": ...} first')
                await self._start(parse_hello(msg.data, limits))
            elif msg.type == WSMsgType.BINARY:
                await self._audio(msg.data)
            else:
                parse_control(msg.data, limits)  # "end" is the only control message
                await self._end()

    async def _start(self, hello: Hello) -> None:
        try:
            stream = await self.srv.worker.new_stream(hello.sample_rate, hello.fps, hello.mouth_set,
                                                      self.srv.config.model_path(hello.model))
        except ValueError as e:
            code = {"rate": "unsupported_rate", "fps": "unsupported_fps", "mouth": "unsupported_mouth_set"}
            which = next((c for k, c in code.items() if k in str(e).lower()), "bad_hello")
            raise ProtocolError(which, f"the engine refused the hello: {e}") from None
        self.stream, self.hello = stream, hello
        self.job = self.srv.worker.job(stream, self._on_frames, hello.sample_rate)
        self.decoder = PcmDecoder(hello)
        limits = self.srv.limits
        self.governor = RateGovernor(hello.sample_rate, limits.max_speed, limits.burst_ms, time.monotonic())
        self.frames = 0
        self.srv.counters["streams"] += 1
        defer = getattr(asyncio.get_running_loop(), "defer_reads", None)
        if defer is not None and self.sock is not None:
            defer(self.sock)   # its audio is read when the engine's next round is due (server/eventloop.py)
        ready = ready_message(hello, stream.lookahead_ms, MOUTH_SETS[hello.mouth_set], self.room.name)
        self.room.ready = ready
        self._emit(ready)
        warning = self.pending_warning or (self.srv.sharing.warning() if self.srv.sharing else None)
        self.pending_warning = None
        if warning:
            self.notify(warning)

    async def _audio(self, data: bytes) -> None:
        limits = self.srv.limits
        if len(data) > limits.max_message_bytes:
            raise ProtocolError("too_large", f"audio message of {len(data)} bytes is over the limit of "
                                f"{limits.max_message_bytes}: send smaller chunks (20 ms is typical)")
        x = self.decoder.feed_block(data)
        wait_s = self.governor.wait_s(self.decoder.samples, time.monotonic())
        if wait_s > 0:
            await asyncio.sleep(wait_s)
        self.srv.worker.feed(self.job, x)
        if self.job.pending_samples > self.hello.sample_rate * self.MAX_QUEUED_MS / 1000:
            await self.job.drained.wait()

    def _events(self, start: int, names: list[str]) -> list[dict[str, Any]]:
        fps = self.hello.fps
        return [{"type": "viseme", "frame": start + i, "t_ms": (start + i + 0.5) * 1000.0 / fps, "viseme": v}
                for i, v in enumerate(names)]

    def _on_frames(self, frames) -> None:
        # On the event loop, in stream order, right after the engine round that made them:
        # (first frame, event texts, mouths, the texts as websocket frames), encoded once for
        # the publisher and every watcher.
        if isinstance(frames, BaseException):
            log.error("engine failed on a stream: %r", frames)
            self._fail_soon(ProtocolError("internal_error", f"the engine failed on this stream: "
                                          f"{type(frames).__name__}: {frames}"))
            return
        start, texts, names, blob = frames
        room = self.room
        events = None
        if room.subscribers:
            room.broadcast_many(texts, blob, lambda: events or self._events(start, names))
        if self.shared:
            events = self._events(start, names)
            for text, ev in zip(texts, events):
                self.srv.sharing.published(room, text, ev)
        self.frames += len(texts)
        self.srv.counters["frames"] += len(texts)
        if self.failed is not None:
            return
        if not self.out:
            t = _writable(self.ws)
            if t is not None:
                t.write(blob)
                return
        if len(self.out) + len(texts) > self.MAX_UNSENT:
            self._fail_soon(ProtocolError("too_large", f"{self.MAX_UNSENT} events are waiting to be read: "
                                          "the client must read what the server sends"))
            return
        self.out.extend(texts)
        self.out_wake.set()

    async def _end(self) -> None:
        await self.srv.worker.flush(self.job)
        duration_ms = 1000.0 * self.decoder.samples / self.hello.sample_rate
        msg = end_message(self.frames, duration_ms)
        if self.decoder.pending_bytes:
            msg["dropped_bytes"] = self.decoder.pending_bytes
        self.srv.worker.close_job(self.job)
        self.stream = self.job = None
        self.room.ready = None
        self._emit(msg)

    def leave(self) -> None:
        if self.room is None:
            return
        if self.job is not None:
            self.srv.worker.close_job(self.job)
        if self.stream is not None:
            # Watchers (an OBS page) learn that the stream is over and rest the mouth.
            duration_ms = 1000.0 * self.decoder.samples / self.hello.sample_rate
            msg = end_message(self.frames, duration_ms, reason="disconnected")
            self._broadcast(dumps(msg), msg)
            self.stream = None
        if self.shared:
            self.srv.sharing.release(self.room)
            self.shared = False
        self.srv.hub.leave_publisher(self.room, self)


class _Watcher:
    counts = True

    def __init__(self, ws: web.WebSocketResponse, maxlen: int):
        self.ws = ws
        self.queue = EventQueue(maxlen)
        self.wake = asyncio.Event()
        # Events are written straight to the socket while nothing waits before them: only
        # once run() has begun (after "watching"), and not while it sends what was queued.
        self.direct = False

    def deliver(self, text: str, event: dict[str, Any]) -> None:
        self.queue.put(text)
        self.wake.set()

    def deliver_many(self, texts: list[str], frames: bytes) -> None:
        if self.direct and not self.queue.items and not self.queue.dropped:
            t = _writable(self.ws)
            if t is not None:
                t.write(frames)
                return
        for text in texts:
            self.queue.put(text)
        self.wake.set()

    async def run(self) -> None:
        while True:
            self.direct = True
            await self.wake.wait()
            self.wake.clear()
            self.direct = False
            for text in self.queue.take():
                await self.ws.send_str(text)


async def _read_until_closed(ws: web.WebSocketResponse, what: str) -> None:
    async for msg in ws:
        if msg.type in (WSMsgType.TEXT, WSMsgType.BINARY):
            raise ProtocolError("bad_message", f"{what} only receive; they send no messages")


async def _run_with_sender(ws: web.WebSocketResponse, sender, what: str) -> None:
    task = asyncio.get_running_loop().create_task(sender)
    try:
        reader = asyncio.ensure_future(_read_until_closed(ws, what))
        done, _ = await asyncio.wait({task, reader}, return_when=asyncio.FIRST_COMPLETED)
        if reader in done:
            reader.result()
        else:
            reader.cancel()
            task.result()
    finally:
        task.cancel()


async def handle_watch(request: web.Request) -> web.WebSocketResponse:
    srv = request.app[SERVER]
    ws = await _prepare(request)
    watcher = _Watcher(ws, srv.limits.watcher_queue_events)
    async with _websocket_errors(ws, "watch"):
        with _Connection(srv):
            room = srv.hub.join_subscriber(request.query.get("room"), watcher)
            try:
                if srv.sharing is not None:
                    # Events of the room's publisher on another replica; they reach this
                    # watcher's queue, which is sent after "watching".
                    await srv.sharing.watch(room)
                await ws.send_str(dumps({"type": "watching", "protocol": PROTOCOL_VERSION, "room": room.name,
                                         "streaming": room.ready is not None}))
                if room.ready is not None and not watcher.queue.items:
                    watcher.deliver(dumps(room.ready), room.ready)
                warning = srv.sharing.warning() if srv.sharing is not None else None
                if warning:
                    watcher.deliver(warning, {})
                await _run_with_sender(ws, watcher.run(), "watchers")
            finally:
                srv.hub.leave_subscriber(room, watcher)
                if srv.sharing is not None:
                    srv.sharing.unwatch(room.name)
    return ws


async def handle_obs(request: web.Request) -> web.WebSocketResponse:
    srv = request.app[SERVER]
    ws = await _prepare(request)
    async with _websocket_errors(ws, "obs"):
        with _Connection(srv):
            room_name = validate_room(request.query.get("room"))
            art = await srv.art(request.query.get("character") or srv.default_character())
            key = (room_name, art.name)
            n_viewers = sum(len(s.viewers) for (r, _), s in srv.stages.items() if r == room_name)
            existing = srv.hub.rooms.get(room_name)
            n_watchers = sum(1 for s in existing.subscribers if getattr(s, "counts", True)) if existing else 0
            if n_viewers + n_watchers >= srv.limits.max_watchers_per_room:
                raise ProtocolError("too_many_watchers",
                                    f"room {room_name!r} has its limit of {srv.limits.max_watchers_per_room} watchers")
            stage = srv.stages.get(key)
            if stage is None:
                stage = Stage(None, art)
                stage.room = srv.hub.join_subscriber(room_name, stage, count_as_watcher=False)
                srv.stages[key] = stage
            w, h = art.size
            viewer = Viewer(ws.send_bytes, ws.send_str)
            # Joined before the first await, so a last viewer leaving meanwhile cannot close
            # this stage under us; the viewer's frames wait until its sender runs.
            stage.add_viewer(viewer)
            try:
                await ws.send_str(dumps({"type": "stage", "protocol": PROTOCOL_VERSION, "room": room_name,
                                         "character": art.name, "width": w, "height": h}))
                if srv.sharing is not None:
                    await srv.sharing.watch(stage.room)  # the stage composites remote streams too
                    warning = srv.sharing.warning()
                    if warning:
                        viewer.offer(None, warning)
                await _run_with_sender(ws, viewer.run(), "OBS viewers")
            finally:
                stage.remove_viewer(viewer)
                if not stage.viewers and srv.stages.get(key) is stage:
                    del srv.stages[key]
                    await stage.close()
                    srv.hub.leave_subscriber(stage.room, stage)
                    if srv.sharing is not None:
                        srv.sharing.unwatch(room_name)
    return ws


# --- HTTP --------------------------------------------------------------------------------------

async def _page(request: web.Request, name: str) -> web.Response:
    try:
        if "room" in request.query:
            validate_room(request.query["room"])
        if name == "obs.html" and "character" in request.query:
            validate_character(request.query["character"])
    except ProtocolError as e:
        return _json_error(e)
    resp = web.FileResponse(STATIC / name)
    # The pages carry no secrets, but a browser must not keep one with a token in its URL.
    resp.headers["Cache-Control"] = "no-store"
    resp.headers["Referrer-Policy"] = "no-referrer"
    return resp


async def handle_index(request):
    return await _page(request, "index.html")


async def handle_mic(request):
    return await _page(request, "mic.html")


async def handle_obs_page(request):
    return await _page(request, "obs.html")


STATIC_TYPES = {".js": "text/javascript", ".html": "text/html", ".css": "text/css", ".png": "image/png"}


async def handle_static(request: web.Request) -> web.Response:
    name = request.match_info["name"]
    path = STATIC / name
    # Only plain names of files that ship in server/static: no directories, no dot-dot.
    if "/" in name or "\\" in name or name.startswith(".") or Path(name).suffix not in STATIC_TYPES \
            or not path.is_file():
        return _json_error(ProtocolError("not_found", f"no static file {name!r}"))
    resp = web.FileResponse(path, headers={"Content-Type": STATIC_TYPES[path.suffix]})
    resp.headers["Cache-Control"] = "no-cache"
    return resp


async def handle_info(request: web.Request) -> web.Response:
    srv = request.app[SERVER]
    lim = srv.limits
    try:
        default = srv.default_character()
    except Exception:
        default = None
    return web.json_response({
        "protocol": PROTOCOL_VERSION, "version": __version__, "fps": 24, "mouth_set": "canonical",
        "mouth_sets": list(MOUTH_SETS), "formats": list(FORMATS), "export_formats": list(EXPORT_TYPES),
        "lookahead_ms": srv.lookahead_ms, "characters": srv.list_characters(), "default_character": default,
        "models": sorted(srv.config.models), "recordings": srv.config.recordings_dir is not None,
        "limits": {"min_sample_rate": lim.min_sample_rate, "max_sample_rate": lim.max_sample_rate,
                   "max_channels": lim.max_channels, "max_message_bytes": lim.max_message_bytes,
                   "max_hello_bytes": lim.max_hello_bytes, "max_upload_bytes": lim.max_upload_bytes},
    })


async def handle_character(request: web.Request) -> web.Response:
    srv = request.app[SERVER]
    try:
        art = await srv.art(request.match_info["name"])
    except ProtocolError as e:
        return _json_error(e)
    w, h = art.size
    return web.json_response({"name": art.name, "width": w, "height": h})


async def handle_stats(request: web.Request) -> web.Response:
    srv = request.app[SERVER]
    stats = {
        "uptime_s": round(time.monotonic() - srv.started_s, 3), "connections": srv.connections,
        "rooms": len(srv.hub.rooms), "stages": len(srv.stages), "counters": srv.counters,
        "engine": srv.worker.stats(), "rss_bytes": rss_bytes(),
        "encodes": {name: art.encodes for name, art in srv.arts.items()},
        "viewer_frames_dropped": sum(v.dropped for s in srv.stages.values() for v in s.viewers),
    }
    if srv.sharing is not None:
        stats["redis"] = srv.sharing.status()
    return web.json_response(stats)


def rss_bytes(pid: int | str = "self") -> int | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def _export_params(query) -> tuple[str, float, str]:
    fmt = query.get("format", "json")
    if fmt not in EXPORT_TYPES:
        raise ProtocolError("bad_format", f"format {fmt!r} is not one of {', '.join(EXPORT_TYPES)}")
    ms = query.get("mouth_set", "canonical")
    if ms not in MOUTH_SETS:
        raise ProtocolError("unsupported_mouth_set", f"mouth_set {ms!r} is not one of {', '.join(MOUTH_SETS)}")
    try:
        fps = float(query.get("fps", "24"))
    except ValueError:
        raise ProtocolError("unsupported_fps", f"fps {query.get('fps')!r} is not a number") from None
    if fps not in SUPPORTED_FPS:
        raise ProtocolError("unsupported_fps", f"fps {fps:g} is not supported: use one of "
                            f"{', '.join(map(str, SUPPORTED_FPS))}")
    return fmt, fps, ms


_SUFFIX = re.compile(r"^\.[A-Za-z0-9]{1,8}$")


def _suffix(filename: str | None) -> str:
    # Only a short alphanumeric extension of the client's file name reaches the file system,
    # as a hint for the decoder.
    suf = Path(filename or "").suffix
    return suf.lower() if _SUFFIX.match(suf) else ".bin"


async def _read_upload(request: web.Request, limit: int) -> tuple[bytes, str]:
    too_large = ProtocolError("too_large", f"upload is over the limit of {limit} bytes")
    if request.content_length is not None and request.content_length > limit + 64 * 1024:
        raise too_large
    if request.content_type.startswith("multipart/"):
        reader = await request.multipart()
        async for part in reader:
            if part.name in ("file", "audio"):
                data = bytearray()
                while chunk := await part.read_chunk(1 << 16):
                    data += chunk
                    if len(data) > limit:
                        raise too_large
                return bytes(data), _suffix(part.filename)
        raise ProtocolError("bad_audio", "multipart upload has no 'file' field")
    data = bytearray()
    while chunk := await request.content.read(1 << 16):
        data += chunk
        if len(data) > limit:
            raise too_large
    return bytes(data), _suffix(request.query.get("name"))


def _track_upload(data: bytes, fps: float, mouth_set: str, suffix: str, model: str | None = None):
    """The same track ``live2d-sync export`` gives for the file: the upload goes through the
    same file reader at its own rate."""
    import tempfile

    from live2d_sync.engine.audio import AudioError
    from live2d_sync.engine.lipsync import track_file
    fps_arg: float | int = int(fps) if float(fps).is_integer() else fps
    with tempfile.NamedTemporaryFile(suffix=suffix, prefix="live2d-upload-") as tmp:
        tmp.write(data)
        tmp.flush()
        try:
            track = track_file(tmp.name, fps=fps_arg, mouth_set=mouth_set, model=model)
            track.sound_file = ""  # the temporary name means nothing to the client
            return track
        except AudioError as e:
            raise AudioError(str(e).replace(tmp.name, "upload")) from None


def _export(data: bytes, fmt: str, fps: float, mouth_set: str, suffix: str, model: str | None = None) -> str:
    from live2d_sync.engine.audio import AudioError
    from live2d_sync.engine.formats import format_track
    try:
        track = _track_upload(data, fps, mouth_set, suffix, model)
    except AudioError as e:
        raise ProtocolError("bad_audio", str(e)) from None  # "upload: <what is wrong>"
    except ValueError as e:  # the engine refused fps or mouth set
        raise ProtocolError("unsupported_fps" if "fps" in str(e) else "bad_format", str(e)) from None
    return format_track(track, fmt)


async def handle_export(request: web.Request) -> web.Response:
    srv = request.app[SERVER]
    try:
        fmt, fps, ms = _export_params(request.query)
        data, suffix = await _read_upload(request, srv.limits.max_upload_bytes)
        if not data:
            raise ProtocolError("bad_audio", "the upload is empty: POST the audio file as the body")
        loop = asyncio.get_running_loop()
        # One export at a time, on its own thread: a long file must not hold up live streams'
        # engine rounds.
        async with srv.export_lock:
            text = await loop.run_in_executor(srv.export_executor, _export, data, fmt, fps, ms, suffix,
                                              srv.config.model_path(request.query.get("model")))
    except ProtocolError as e:
        return _json_error(e)
    return web.Response(text=text, content_type=EXPORT_TYPES[fmt])


_RECORDING_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


async def handle_recording(request: web.Request) -> web.Response:
    """``POST /v1/recordings?name=NAME&text=...``, body a WAV file: the mic page's prompt
    reading, written as ``NAME.wav`` and ``NAME.txt`` into ``serve --recordings DIR`` (the
    folder ``live2d-sync adapt`` reads). Refused (403) without --recordings."""
    srv = request.app[SERVER]
    try:
        folder = srv.config.recordings_dir
        if folder is None:
            raise ProtocolError("recordings_off", "this server saves no recordings: start it with --recordings DIR")
        name, text = request.query.get("name", ""), request.query.get("text", "").strip()
        if not _RECORDING_NAME.match(name):
            raise ProtocolError("bad_name", "name must be 1-64 characters of A-Z a-z 0-9 _ -")
        if not text or len(text) > 2000:
            raise ProtocolError("bad_message", "text (the sentence read, 1-2000 characters) is required")
        data, _ = await _read_upload(request, srv.limits.max_upload_bytes)
        if len(data) < 44 or data[:4] != b"RIFF" or data[8:12] != b"WAVE":
            raise ProtocolError("bad_audio", "the body must be a WAV file")
        d = Path(folder)
        d.mkdir(parents=True, exist_ok=True)
        (d / f"{name}.wav").write_bytes(data)
        (d / f"{name}.txt").write_text(text + "\n", encoding="utf-8")
    except ProtocolError as e:
        return _json_error(e)
    return web.json_response({"saved": name, "bytes": len(data)})


async def handle_prompts(request: web.Request) -> web.Response:
    """The sentences of the mic page's record-prompts mode: ``{"prompts": [[id, text], ...]}``."""
    import live2d_sync
    path = Path(live2d_sync.__file__).parent / "training" / "prompts.txt"
    rows = [line.split("\t", 1) for line in path.read_text(encoding="utf-8").splitlines() if "\t" in line]
    return web.json_response({"prompts": rows})


# --- app ---------------------------------------------------------------------------------------

def make_app(config: ServerConfig | None = None) -> web.Application:
    config = config or ServerConfig()
    config.check()
    srv = Server(config)
    # The upload limit is enforced while reading (for a JSON error); aiohttp's own is a backstop.
    app = web.Application(middlewares=[security_middleware], client_max_size=config.limits.max_upload_bytes + (1 << 20))
    app[SERVER] = srv
    app.router.add_get("/", handle_index)
    app.router.add_get("/mic", handle_mic)
    app.router.add_get("/obs", handle_obs_page)
    app.router.add_get("/static/{name}", handle_static)
    app.router.add_get("/v1/info", handle_info)
    app.router.add_get("/v1/stats", handle_stats)
    app.router.add_get("/v1/characters/{name}", handle_character)
    app.router.add_post("/v1/export", handle_export)
    app.router.add_post("/v1/recordings", handle_recording)
    app.router.add_get("/v1/prompts", handle_prompts)
    app.router.add_get("/v1/stream", handle_stream)
    app.router.add_get("/v1/watch", handle_watch)
    app.router.add_get("/v1/obs", handle_obs)
    app.on_startup.append(_on_startup)
    app.on_shutdown.append(_on_shutdown)
    app.on_cleanup.append(_on_cleanup)
    return app


async def _on_startup(app: web.Application) -> None:
    srv = app[SERVER]
    srv.worker.start()
    if srv.config.preload:
        # Every place that holds streams (each engine process, and the event loop where the
        # process engine runs its first ones) loads every model now (named models too), not on
        # a first hello: a probe stream on each.
        for k, path in enumerate([srv.config.model, *srv.config.models.values()]):
            probes = [await srv.worker.new_stream(48000, 24, "canonical", path, child=c)
                      for c in srv.worker.backend.preload_places]
            if k == 0:
                srv.lookahead_ms = float(probes[0].lookahead_ms)
            for probe in probes:
                srv.worker.close_job(srv.worker.job(probe, lambda frames: None, 48000))
        try:
            await srv.art(srv.default_character())
        except Exception as e:  # the visemes still stream; only OBS frames need the art
            log.warning("default character not loaded: %s", e)
    if srv.config.redis_url:
        from .sharing import Sharing  # imports redis only with --redis
        srv.sharing = Sharing(srv, srv.config.redis_url)
        await srv.sharing.start()


async def _on_shutdown(app: web.Application) -> None:
    # Going-away lets OBS pages reconnect by themselves when the server comes back.
    for ws in list(app[SERVER].sockets):
        try:
            await ws.close(code=CLOSE_GOING_AWAY, message=b"server shutting down")
        except Exception:
            pass


async def _on_cleanup(app: web.Application) -> None:
    srv = app[SERVER]
    if srv.sharing is not None:
        await srv.sharing.close()
    for stage in list(srv.stages.values()):
        await stage.close()
    for t in srv._warming:
        t.cancel()
    await srv.worker.close()
    srv.render_executor.shutdown(wait=False, cancel_futures=True)
    srv.export_executor.shutdown(wait=False, cancel_futures=True)


@dataclass
class RunningServer:
    runner: web.AppRunner
    app: web.Application
    host: str
    port: int

    @property
    def http_url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}"

    @property
    def ws_url(self) -> str:
        return "ws" + self.http_url[4:]

    async def close(self) -> None:
        await self.runner.cleanup()


async def start_server(config: ServerConfig | None = None) -> RunningServer:
    """Start serving on config.host:config.port (0 picks a free port) and return once bound."""
    config = config or ServerConfig()
    app = make_app(config)
    runner = web.AppRunner(app, access_log=None, handle_signals=False, shutdown_timeout=2.0)
    await runner.setup()
    site = web.TCPSite(runner, config.host, config.port, reuse_address=True)
    await site.start()
    port = runner.addresses[0][1]  # the real port when config.port is 0
    return RunningServer(runner, app, config.host, port)

