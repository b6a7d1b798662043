"""Composited frames for OBS viewers.

A *stage* is one character shown in one room. It subscribes to the room's events, maps each
viseme frame to a state (mouth, eyes open or closed), and sends every viewer the state's id;
the PNG of a state is composited and encoded once per character, for all rooms and viewers,
and sent to each viewer once, the first time that viewer needs it. So a hundred viewers cost
one encode per distinct state, and a slow viewer only ever holds a few frames (older ones are
dropped, which for a picture of a mouth loses nothing but stale pictures).

Binary messages on ``/v1/obs`` are ``u32 little-endian state id`` + PNG bytes.
"""
from __future__ import annotations

import asyncio
import struct
import time
from collections import deque
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any, Callable

from .protocol import dumps

REST = ("Neutral", "canonical")  # (viseme, mouth set)
# How often a stage looks at the clock for blinks when nothing is streaming.
IDLE_TICK_S = 0.05
# A stream that sent no frame for this long is treated as idle (for blinks and mouth).
STALE_MS = 400.0


@dataclass(frozen=True)
class Sprite:
    id: int
    key: Any  # the compositor's state key
    data: bytes  # header + PNG, ready to send as one binary message


class CharacterArt:
    """One character's compositor and its encoded states, shared by every stage showing it."""

    def __init__(self, name: str, compositor: Any, executor: Executor):
        self.name = name
        self.compositor = compositor
        self.size = tuple(int(v) for v in compositor.size)
        self._executor = executor
        # Keyed by the compositor's own state key, so visemes that share a sprite share a PNG.
        self.sprites: dict[Any, Sprite] = {}
        self._inflight: dict[Any, asyncio.Future] = {}
        self.encodes = 0

    def eyes_closed_at(self, t_ms: float) -> bool:
        return bool(self.compositor.eyes_closed_at(t_ms))

    async def warm(self, visemes: tuple[str, ...], mouth_set: str = "canonical") -> None:
        """Composite every state of a mouth set ahead of the first stream, so its first frames
        do not wait for OpenCV (each state is still encoded once)."""
        for v in visemes:
            for closed in (False, True):
                try:
                    key = self.state(v, closed, mouth_set)
                    await self.sprite(key, v, closed, mouth_set)
                except Exception:
                    pass  # a state this character cannot draw is reported when it is needed

    def state(self, viseme: str, eyes_closed: bool, mouth_set: str) -> Any:
        return self.compositor.state(viseme, eyes_closed, mouth_set)

    def cached(self, key: Any) -> Sprite | None:
        return self.sprites.get(key)

    async def sprite(self, key: Any, viseme: str, eyes_closed: bool, mouth_set: str) -> Sprite:
        s = self.sprites.get(key)
        if s is not None:
            return s
        fut = self._inflight.get(key)
        if fut is None:
            loop = asyncio.get_running_loop()
            fut = loop.run_in_executor(self._executor, lambda: self.compositor.compose_png(
                viseme, eyes_closed=eyes_closed, mouth_set=mouth_set))
            self._inflight[key] = fut
        try:
            png = await asyncio.shield(fut)
        finally:
            self._inflight.pop(key, None)
        s = self.sprites.get(key)
        if s is None:
            sid = len(self.sprites)
            s = self.sprites[key] = Sprite(sid, key, struct.pack("<I", sid) + bytes(png))
            self.encodes += 1
        return s


class Viewer:
    """One OBS page's outgoing frames: a short queue, oldest dropped when it is full."""

    counts = True

    def __init__(self, send_bytes: Callable, send_str: Callable, maxlen: int = 16):
        self._send_bytes = send_bytes
        self._send_str = send_str
        self.queue: deque[tuple[Sprite | None, str]] = deque()
        self.maxlen = maxlen
        self.sent: set[int] = set()
        self.wake = asyncio.Event()
        self.dropped = 0
        self.frames = 0

    def offer(self, sprite: Sprite | None, text: str) -> None:
        if len(self.queue) >= self.maxlen:
            self.queue.popleft()
            self.dropped += 1
        self.queue.append((sprite, text))
        self.wake.set()

    async def run(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.queue:
                sprite, text = self.queue.popleft()
                if sprite is not None and sprite.id not in self.sent:
                    await self._send_bytes(sprite.data)
                    self.sent.add(sprite.id)
                await self._send_str(text)
                self.frames += 1


class Stage:
    """A character in a room: a room subscriber that fans composited states out to viewers."""

    counts = False  # its viewers count against the room's limit, not the stage

    def __init__(self, room: Any, art: CharacterArt, clock_ms: Callable[[], float] | None = None):
        self.room = room
        self.art = art
        self.viewers: set[Viewer] = set()
        self._clock_ms = clock_ms or (lambda: time.monotonic() * 1000.0)
        self._queue: deque[tuple[Any, tuple[str, bool, str], dict[str, Any]]] = deque(maxlen=32)
        self._busy = False
        self._mouth = REST
        self._mouth_set = "canonical"  # of the room's current stream
        self._last_key: Any = None
        self._last_text: str | None = None
        self._last_sprite: Sprite | None = None
        self._last_frame_ms = -1e18
        self._idle_task: asyncio.Task | None = None
        self.frames = 0

    # --- room subscriber -------------------------------------------------------------------
    def deliver(self, text: str, event: dict[str, Any]) -> None:
        t = event.get("type")
        if t == "viseme":
            self._mouth = (event.get("viseme") or REST[0], self._mouth_set)
            self._last_frame_ms = self._clock_ms()
            self._enqueue({"frame": event.get("frame"), "t_ms": event.get("t_ms")})
        elif t in ("end", "ready"):
            if t == "ready":
                self._mouth_set = event.get("mouth_set", "canonical")
            self._mouth = REST
            self._enqueue({"frame": None, "t_ms": None, "event": t})

    def _enqueue(self, info: dict[str, Any]) -> None:
        viseme, mouth_set = self._mouth
        closed = self.art.eyes_closed_at(self._clock_ms())
        try:
            key = self.art.state(viseme, closed, mouth_set)
        except Exception:  # a name this character cannot show: keep the last picture
            return
        self._queue.append((key, (viseme, closed, mouth_set), info))
        if not self._busy:
            self._drain()

    def _drain(self) -> None:
        while self._queue:
            key, how, info = self._queue[0]
            sprite = self.art.cached(key)
            if sprite is None:
                self._busy = True
                asyncio.get_running_loop().create_task(self._compose(key, how))
                return
            self._queue.popleft()
            self._show(sprite, how, info)

    async def _compose(self, key: Any, how: tuple[str, bool, str]) -> None:
        try:
            await self.art.sprite(key, *how)
        except Exception:
            # A character that cannot draw a state shows the previous picture; drop the frame.
            if self._queue and self._queue[0][0] == key:
                self._queue.popleft()
        finally:
            self._busy = False
        self._drain()

    def _show(self, sprite: Sprite, how: tuple[str, bool, str], info: dict[str, Any]) -> None:
        msg = {"type": "frame", "state": sprite.id, "mouth": how[0], "eyes_closed": how[1]}
        msg.update({k: v for k, v in info.items() if v is not None})
        text = dumps(msg)
        self._last_key, self._last_text, self._last_sprite = sprite.key, text, sprite
        self.frames += 1
        for v in tuple(self.viewers):
            v.offer(sprite, text)

    # --- viewers ---------------------------------------------------------------------------
    def add_viewer(self, viewer: Viewer) -> None:
        self.viewers.add(viewer)
        if self._last_text is not None:
            viewer.offer(self._last_sprite, self._last_text)
        else:
            self._enqueue({"frame": None, "t_ms": None, "event": "idle"})
        if self._idle_task is None:
            self._idle_task = asyncio.get_running_loop().create_task(self._idle())

    def remove_viewer(self, viewer: Viewer) -> None:
        self.viewers.discard(viewer)

    async def close(self) -> None:
        if self._idle_task is not None:
            self._idle_task.cancel()
            try:
                await self._idle_task
            except asyncio.CancelledError:
                pass
            self._idle_task = None

    async def _idle(self) -> None:
        # Blinks go on and the mouth rests while nobody speaks (an OBS source is open all
        # evening); only a change of state is sent.
        while True:
            await asyncio.sleep(IDLE_TICK_S)
            now = self._clock_ms()
            if now - self._last_frame_ms < STALE_MS:
                continue
            self._mouth = REST
            try:
                key = self.art.state(REST[0], self.art.eyes_closed_at(now), REST[1])
            except Exception:
                continue
            if key != self._last_key and not self._busy:
                self._enqueue({"frame": None, "t_ms": None, "event": "idle"})
