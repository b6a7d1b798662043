"""Rooms shared with other replicas (``serve --redis``): the glue between the app's rooms and
a bus (``server.redis_bus.RedisBus``).

- A publisher's room is claimed on the bus too, so one publisher per room holds across all
  replicas (``room_busy``); its events go to local watchers directly, as without a bus, and
  are also published on the bus.
- A room with local watchers or OBS stages is subscribed on the bus; another replica's
  events are delivered to them as if the publisher were local (so stages composite locally,
  once per state per replica).
- A remote stream whose replica stops holding the room (it died, its Redis connection
  dropped) ends for the watchers here with ``reason: "publisher_lost"``; so do remote streams
  while this replica cannot reach Redis.
- Redis going away and coming back is told to every socket of this replica as a ``warning``.
"""
from __future__ import annotations

import asyncio
import json
import logging
from dataclasses import dataclass, field
from typing import Any

from .protocol import ProtocolError, dumps, end_message
from .redis_bus import RedisBus

log = logging.getLogger("live2d_sync.server.sharing")

WATCHDOG_S = 1.0
LOST_REASON = "publisher_lost"


@dataclass
class RemoteStream:
    origin: str | None  # replica id; None until the owner key names it (a stream seen in the snapshot)
    text: str
    ready: dict[str, Any]
    frames: int = 0
    missing: int = 0  # consecutive watchdog checks that found nobody holding the room


class Sharing:
    def __init__(self, srv: Any, url: str, bus: Any = None):
        self.srv = srv
        self.bus = bus or RedisBus(url, on_message=self._on_message, on_connection=self._on_connection,
                                   on_lost=self._on_lost)
        self.remote: dict[str, RemoteStream] = {}
        self._subscribing: dict[str, asyncio.Future] = {}
        self._ended: set[str] = set()  # rooms whose remote stream was ended here (drop a late end)
        self._tasks: set[asyncio.Task] = set()
        self._watchdog: asyncio.Task | None = None

    @property
    def hub(self):
        return self.srv.hub

    async def start(self) -> None:
        await self.bus.start()
        self._watchdog = asyncio.get_running_loop().create_task(self._watch_owners())

    async def close(self, release: bool = True) -> None:
        for t in [self._watchdog, *self._tasks]:
            if t is not None:
                t.cancel()
        await self.bus.close(release=release)

    def status(self) -> dict[str, Any]:
        return {**self.bus.status(), "remote_streams": len(self.remote)}

    def warning(self) -> str | None:
        """The warning a new socket gets while Redis is unreachable."""
        if self.bus.connected:
            return None
        return dumps({"type": "warning", "code": "redis_unavailable",
                      "message": f"Redis is unavailable ({self.bus.error or 'connecting'}): rooms are not "
                                 "shared with other replicas until it is back; streams on this replica go on"})

    # --- publishers ----------------------------------------------------------------------------
    async def claim(self, room: Any) -> None:
        """Hold ``room`` across replicas for a publisher that joined it here, or ``room_busy``."""
        got = await self.bus.claim(room.name)
        if got == "busy":
            raise ProtocolError("room_busy", f"room {room.name!r} already has a publisher (on another replica)")
        # A remote stream still shown here is over: its replica no longer holds the room.
        self._end_remote(room.name)

    def release(self, room: Any) -> None:
        self.bus.release(room.name)

    def published(self, room: Any, text: str, event: dict[str, Any]) -> None:
        t = event.get("type")
        if t == "ready":
            self.bus.set_ready(room.name, text)
        self.bus.publish(room.name, text)
        if t == "end":
            self.bus.set_ready(room.name, None)

    # --- watchers and stages -------------------------------------------------------------------
    async def watch(self, room: Any) -> None:
        """Receive ``room``'s events from other replicas (called after a local subscriber
        joined it); returns once the room's open remote stream, if any, is known here."""
        name = room.name
        pending = self._subscribing.get(name)
        if pending is not None:
            await asyncio.shield(pending)
            return
        if name in self.bus.subscribed:
            return
        fut = asyncio.get_running_loop().create_future()
        self._subscribing[name] = fut
        try:
            self._adopt(name, await self.bus.subscribe(name), reconcile=False)
        finally:
            self._subscribing.pop(name, None)
            fut.set_result(None)

    def unwatch(self, name: str) -> None:
        """After a local subscriber left: the last one unsubscribes the room."""
        room = self.hub.rooms.get(name)
        if room is None or not room.subscribers:
            self.bus.unsubscribe(name)
            self.remote.pop(name, None)
            self._ended.discard(name)

    # --- events from the bus ---------------------------------------------------------------------
    def _on_message(self, name: str, origin: str, text: str) -> None:
        room = self.hub.rooms.get(name)
        if room is None or room.publisher is not None:
            return  # nobody here, or a local publisher's stream (which wins here) is on
        try:
            event = json.loads(text)
        except ValueError:
            return
        t = event.get("type")
        cur = self.remote.get(name)
        if t == "ready":
            if cur is not None and cur.text == text:
                return  # re-announced by its replica after an outage
            self._end_remote(name)
            self.remote[name] = RemoteStream(origin, text, event)
            self._ended.discard(name)
            room.ready = event
        elif t == "end":
            if cur is None and name in self._ended:
                self._ended.discard(name)
                return  # already ended here as publisher_lost
            self.remote.pop(name, None)
            room.ready = None
        elif t == "viseme" and cur is not None:
            cur.frames = int(event.get("frame", cur.frames)) + 1
            cur.missing = 0
        room.broadcast(text, event)

    def _adopt(self, name: str, ready_text: str | None, reconcile: bool) -> None:
        """Take the ready key's stream as the room's open remote stream."""
        room = self.hub.rooms.get(name)
        if room is None or room.publisher is not None:
            return
        cur = self.remote.get(name)
        if ready_text is None:
            if reconcile:
                self._end_remote(name)
            return
        if cur is not None and cur.text == ready_text:
            return
        try:
            event = json.loads(ready_text)
        except ValueError:
            return
        self._end_remote(name)
        self.remote[name] = RemoteStream(None, ready_text, event)
        self._ended.discard(name)
        room.ready = event
        room.broadcast(ready_text, event)

    def _end_remote(self, name: str, reason: str = LOST_REASON) -> None:
        cur = self.remote.pop(name, None)
        if cur is None:
            return
        room = self.hub.rooms.get(name)
        if room is None:
            return
        fps = float(cur.ready.get("fps") or 24)
        msg = end_message(cur.frames, round(cur.frames * 1000.0 / fps, 3), reason=reason)
        if room.publisher is None:
            room.ready = None
        self._ended.add(name)
        room.broadcast(dumps(msg), msg)

    def _on_connection(self, connected: bool, error: str | None) -> None:
        if connected:
            self._notify(dumps({"type": "warning", "code": "redis_restored",
                                "message": "Redis is reachable again: rooms are shared with other replicas again"}))
            for name in list(self.bus.subscribed):
                self._spawn(self._reconcile(name))
        else:
            self._notify(self.warning())
            for name in list(self.remote):
                self._end_remote(name)

    async def _reconcile(self, name: str) -> None:
        try:
            ready = await self.bus._ready_snapshot(name)
        except Exception:
            return
        self._adopt(name, ready, reconcile=True)

    def _on_lost(self, name: str) -> None:
        room = self.hub.rooms.get(name)
        if room is not None and room.publisher is not None:
            room.publisher.notify(dumps({
                "type": "warning", "code": "room_taken",
                "message": f"another replica holds room {name!r} now (it was claimed there while Redis was "
                           "unavailable): this stream goes on here but is no longer shared"}))

    def _notify(self, text: str | None) -> None:
        """Tell every socket of this replica (publishers, watchers, OBS viewers)."""
        if text is None:
            return
        event = json.loads(text)
        for room in list(self.hub.rooms.values()):
            if room.publisher is not None:
                room.publisher.notify(text)
            for sub in tuple(room.subscribers):
                viewers = getattr(sub, "viewers", None)
                if viewers is not None:  # a stage: its viewers get the text as it is
                    for v in tuple(viewers):
                        v.offer(None, text)
                else:
                    sub.deliver(text, event)

    def _spawn(self, coro) -> None:
        t = asyncio.get_running_loop().create_task(coro)
        self._tasks.add(t)
        t.add_done_callback(self._tasks.discard)

    async def _watch_owners(self) -> None:
        # A remote stream whose replica no longer holds the room (its key expired: the replica
        # died or lost Redis) ends here; two checks in a row, so a clean end that is still on
        # its way is not taken for a loss.
        while True:
            await asyncio.sleep(WATCHDOG_S)
            if not self.remote:
                continue
            try:
                owners = await self.bus.owners(list(self.remote))
            except Exception:
                continue
            if owners is None:
                continue  # Redis is unreachable: _on_connection ended the remote streams
            for name, owner in owners.items():
                cur = self.remote.get(name)
                if cur is None:
                    continue
                if owner is None or (cur.origin is not None and owner != cur.origin):
                    cur.missing += 1
                    if cur.missing >= 2:
                        log.warning("room %s: the publisher's replica %s is gone", name, cur.origin)
                        self._end_remote(name)
                else:
                    cur.missing = 0
                    if cur.origin is None:
                        cur.origin = owner
