"""Rooms shared between replicas of the server, through Redis (``serve --redis URL``).

A *bus* is what ``server.sharing`` needs from the outside world to share rooms:

- ``claim(room)`` / ``release(room)``: one publisher per room across all replicas. The owner
  holds ``live2d:room:NAME:publisher`` = its replica id, with a time-to-live of ``TTL_MS``,
  refreshed every ``REFRESH_S``; a replica that dies lets its rooms go when the key expires.
- ``publish(room, text)``: an owned room's events (the JSON text local watchers get) on the
  channel ``live2d:room:NAME``, as ``"<replica id> <text>"`` so a replica skips its own.
- ``set_ready(room, text | None)``: the open stream's ``ready`` in ``live2d:room:NAME:ready``
  (same TTL, refreshed with the owner key), for watchers that join another replica mid-stream.
- ``subscribe(room)`` / ``unsubscribe(room)``: receive a room's events from other replicas.
- ``owners(rooms)``: who holds each room now (to tell when a remote publisher is lost).
- ``status()``: for ``/v1/stats``.

Every write goes through one ordered queue, so a release is never overtaken by a later claim
of the same room. While Redis is unreachable the bus says so (``connected`` False and the
``on_connection`` callback), drops what it would publish, reconnects with backoff, and on
reconnecting re-asserts the rooms it owns and re-subscribes; the local streams of a replica
never wait for Redis.

The redis package is imported only here, and this module only with ``--redis``.
"""
from __future__ import annotations

import asyncio
import logging
import os
import secrets
import socket
import time
from collections import deque
from typing import Any, Awaitable, Callable, Iterable
from urllib.parse import urlsplit, urlunsplit

log = logging.getLogger("live2d_sync.server.redis")

PREFIX = "live2d:room:"
TTL_MS = 3000
REFRESH_S = 1.0
BACKOFF_MIN_S = 0.2
BACKOFF_MAX_S = 2.0
# Pending writes kept while Redis is slow; past this the oldest events are dropped (counted).
MAX_PENDING = 5000

# Own the room (take it if free, keep it if ours) and update or refresh its ready key.
# KEYS: owner, ready. ARGV: replica id, ttl ms, mode ('1' set ready to ARGV[4], '0' delete it,
# '-' only extend it). Returns 1 when this replica owns the room, 0 when another one does.
_OWN = """
local v = redis.call('get', KEYS[1])
if v and v ~= ARGV[1] then return 0 end
redis.call('set', KEYS[1], ARGV[1], 'PX', ARGV[2])
if ARGV[3] == '1' then redis.call('set', KEYS[2], ARGV[4], 'PX', ARGV[2])
elseif ARGV[3] == '0' then redis.call('del', KEYS[2])
else redis.call('pexpire', KEYS[2], ARGV[2]) end
return 1
"""
# Compare-and-delete: only the owner's own key (and its ready key) go.
_RELEASE = """
if redis.call('get', KEYS[1]) == ARGV[1] then
  redis.call('del', KEYS[1], KEYS[2])
  return 1
end
return 0
"""


def channel(room: str) -> str:
    return PREFIX + room


def owner_key(room: str) -> str:
    return PREFIX + room + ":publisher"


def ready_key(room: str) -> str:
    return PREFIX + room + ":ready"


def redact(url: str) -> str:
    """The URL without its password, for stats and logs."""
    parts = urlsplit(url)
    if parts.password is None:
        return url
    netloc = parts.hostname or ""
    if parts.username:
        netloc = f"{parts.username}:***@{netloc}"
    else:
        netloc = f":***@{netloc}"
    if parts.port:
        netloc += f":{parts.port}"
    return urlunsplit((parts.scheme, netloc, parts.path, parts.query, parts.fragment))


def new_replica_id() -> str:
    # No spaces: the id and the event text are joined by one.
    return f"{socket.gethostname()}-{os.getpid()}-{secrets.token_hex(3)}"


class RedisBus:
    """The Redis bus. Callbacks run on the event loop:

    - ``on_message(room, origin, text)`` for another replica's event of a subscribed room;
    - ``on_connection(connected, error)`` when Redis becomes unreachable or reachable again;
    - ``on_lost(room)`` when another replica holds a room this one thought it owned.
    """

    def __init__(self, url: str, *, on_message: Callable[[str, str, str], None],
                 on_connection: Callable[[bool, str | None], None] = lambda c, e: None,
                 on_lost: Callable[[str], None] = lambda room: None,
                 replica_id: str | None = None, ttl_ms: int = TTL_MS, refresh_s: float = REFRESH_S):
        import redis.asyncio  # noqa: F401  (fails here, at start, if the package is missing)
        self.url = url
        self.replica_id = replica_id or new_replica_id()
        self.ttl_ms = int(ttl_ms)
        self.refresh_s = refresh_s
        self._on_message = on_message
        self._on_connection = on_connection
        self._on_lost = on_lost
        self.connected = False
        self.error: str | None = None
        self.since = time.time()
        # Rooms this replica holds -> the open stream's ready text ('' when none).
        self.owned: dict[str, str] = {}
        self.subscribed: set[str] = set()
        self._ops: deque[tuple] = deque()
        self._ops_wake = asyncio.Event()
        self._sub_waiters: dict[str, list[asyncio.Future]] = {}
        self._client = None
        self._pubsub = None
        self._task: asyncio.Task | None = None
        self._connected_once = asyncio.Event()
        self.counters = {"published": 0, "received": 0, "dropped": 0, "reconnects": 0, "lost": 0}

    # --- lifecycle -------------------------------------------------------------------------
    async def start(self, wait_s: float = 2.0) -> None:
        """Start connecting; wait up to ``wait_s`` for the first connection (a replica starts
        even when Redis is down, and serves locally until it is up)."""
        self._task = asyncio.get_running_loop().create_task(self._run())
        try:
            await asyncio.wait_for(self._connected_once.wait(), wait_s)
        except asyncio.TimeoutError:
            log.warning("redis %s is not reachable yet (%s); serving rooms locally meanwhile",
                        redact(self.url), self.error)

    async def close(self, release: bool = True) -> None:
        """Stop. With ``release`` the owned rooms are let go at once; without, they expire
        (what a crash looks like to the other replicas)."""
        if release and self.connected and self.owned and self._client is not None:
            try:
                pipe = self._client.pipeline(transaction=False)
                for room in self.owned:
                    pipe.eval(_RELEASE, 2, owner_key(room), ready_key(room), self.replica_id)
                await asyncio.wait_for(pipe.execute(), 2.0)
            except Exception:
                pass
        self.owned.clear()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except (asyncio.CancelledError, Exception):
                pass
            self._task = None
        await self._disconnect()

    def status(self) -> dict[str, Any]:
        return {"url": redact(self.url), "replica": self.replica_id, "connected": self.connected,
                "error": self.error, "since": round(self.since, 3), "rooms_owned": len(self.owned),
                "rooms_subscribed": len(self.subscribed), **self.counters}

    # --- rooms -------------------------------------------------------------------------------
    async def claim(self, room: str) -> str:
        """``"owned"``, ``"busy"`` (another replica has a publisher in the room), or ``"local"``
        (Redis is unreachable: the room is held here and asserted when Redis is back)."""
        if not self.connected:
            self.owned[room] = ""
            return "local"
        fut = asyncio.get_running_loop().create_future()
        self._push(("own", room, "0", "", fut))
        try:
            ok = await asyncio.wait_for(asyncio.shield(fut), 5.0)
        except asyncio.TimeoutError:
            ok = None
        if ok is None:  # Redis went away meanwhile
            self.owned[room] = ""
            return "local"
        if ok:
            self.owned[room] = ""
            return "owned"
        return "busy"

    def release(self, room: str) -> None:
        if self.owned.pop(room, None) is not None and self.connected:
            self._push(("release", room))

    def set_ready(self, room: str, text: str | None) -> None:
        if room not in self.owned:
            return
        self.owned[room] = text or ""
        if self.connected:
            self._push(("own", room, "1" if text else "0", text or "", None))

    def publish(self, room: str, text: str) -> None:
        if room not in self.owned:
            return
        if not self.connected:
            self.counters["dropped"] += 1
            return
        self._push(("pub", room, text))

    async def subscribe(self, room: str) -> str | None:
        """Receive the room's events from other replicas; returns the room's current ready
        text (read after the subscription is in place), if a stream is open elsewhere."""
        if room in self.subscribed:
            return None
        self.subscribed.add(room)
        if not self.connected or self._pubsub is None:
            return None
        try:
            fut = asyncio.get_running_loop().create_future()
            self._sub_waiters.setdefault(room, []).append(fut)
            await self._pubsub.subscribe(channel(room))
            await asyncio.wait_for(fut, 2.0)
            return await self._ready_snapshot(room)
        except Exception as e:  # the reader notices the outage and reconnects
            log.info("subscribe %s: %r", room, e)
            return None

    def unsubscribe(self, room: str) -> None:
        if room not in self.subscribed:
            return
        self.subscribed.discard(room)
        if self.connected and self._pubsub is not None:
            self._push(("unsub", room))

    async def owners(self, rooms: Iterable[str]) -> dict[str, str | None] | None:
        """The replica id holding each room (None: nobody), or None when Redis is unreachable."""
        rooms = list(rooms)
        if not rooms:
            return {}
        if not self.connected or self._client is None:
            return None
        try:
            values = await asyncio.wait_for(self._client.mget([owner_key(r) for r in rooms]), 2.0)
        except Exception:
            return None
        return {r: (v.decode() if isinstance(v, bytes) else v) for r, v in zip(rooms, values)}

    async def _ready_snapshot(self, room: str) -> str | None:
        v = await asyncio.wait_for(self._client.get(ready_key(room)), 2.0)
        return v.decode() if isinstance(v, bytes) else v

    # --- the connection ----------------------------------------------------------------------
    def _push(self, op: tuple) -> None:
        if len(self._ops) >= MAX_PENDING:
            dropped = self._ops.popleft()
            self.counters["dropped"] += 1
            if dropped[0] == "own" and dropped[4] is not None and not dropped[4].done():
                dropped[4].set_result(None)
        self._ops.append(op)
        self._ops_wake.set()

    async def _run(self) -> None:
        backoff = BACKOFF_MIN_S
        while True:
            try:
                await self._connect()
                backoff = BACKOFF_MIN_S
                await self._serve()
            except asyncio.CancelledError:
                raise
            except Exception as e:
                self._set_connected(False, f"{type(e).__name__}: {e}" if str(e) else type(e).__name__)
            await self._disconnect()
            await asyncio.sleep(backoff)
            backoff = min(backoff * 2, BACKOFF_MAX_S)

    async def _connect(self) -> None:
        import redis.asyncio as aioredis
        from redis.asyncio.retry import Retry
        from redis.backoff import NoBackoff
        client = aioredis.from_url(self.url, socket_connect_timeout=1.0, socket_timeout=2.0,
                                   retry=Retry(NoBackoff(), 0), health_check_interval=0)
        self._client = client
        await asyncio.wait_for(client.ping(), 2.0)
        pubsub = client.pubsub()
        self._pubsub = pubsub
        # What was queued before the outage is stale: ownership and readiness are re-asserted
        # from ``owned`` below, events in between are lost (the watchers were told).
        for op in self._ops:
            if op[0] == "own" and op[4] is not None and not op[4].done():
                op[4].set_result(None)
        self._ops.clear()
        if self.subscribed:
            await pubsub.subscribe(*[channel(r) for r in self.subscribed])
        else:
            # A PubSub with no channel does not read; a private channel keeps it reading.
            await pubsub.subscribe(PREFIX + "-replica-" + self.replica_id)
        lost = await self._assert_owned(client)
        if self._connected_once.is_set():
            self.counters["reconnects"] += 1
        self._set_connected(True, None)
        self._connected_once.set()
        for room in lost:
            self._lose(room)
        # Re-announce open streams so replicas that resubscribed meanwhile see them again.
        for room, ready in self.owned.items():
            if ready:
                self._push(("pub", room, ready))

    async def _assert_owned(self, client) -> list[str]:
        if not self.owned:
            return []
        rooms = list(self.owned)
        pipe = client.pipeline(transaction=False)
        for room in rooms:
            ready = self.owned[room]
            pipe.eval(_OWN, 2, owner_key(room), ready_key(room), self.replica_id, self.ttl_ms,
                      "1" if ready else "0", ready)
        results = await asyncio.wait_for(pipe.execute(), 2.0)
        return [room for room, ok in zip(rooms, results) if not ok]

    def _lose(self, room: str) -> None:
        if self.owned.pop(room, None) is not None:
            self.counters["lost"] += 1
            log.warning("room %s is held by another replica now", room)
            self._on_lost(room)

    async def _disconnect(self) -> None:
        pubsub, client = self._pubsub, self._client
        self._pubsub = self._client = None
        for waiters in self._sub_waiters.values():
            for f in waiters:
                if not f.done():
                    f.cancel()
        self._sub_waiters.clear()
        for closing in (pubsub, client):
            if closing is None:
                continue
            try:
                await asyncio.wait_for(closing.aclose(), 1.0)
            except Exception:
                pass

    def _set_connected(self, connected: bool, error: str | None) -> None:
        if connected == self.connected and (connected or error == self.error):
            return
        was = self.connected
        self.connected, self.error, self.since = connected, error, time.time()
        if connected:
            (log.warning if self._connected_once.is_set() else log.info)(
                "redis %s connected (replica %s)", redact(self.url), self.replica_id)
        else:
            log.warning("redis %s unavailable: %s", redact(self.url), error)
        if connected != was:
            self._on_connection(connected, error)

    async def _serve(self) -> None:
        tasks = [asyncio.ensure_future(c) for c in (self._reader(), self._writer(), self._refresher())]
        try:
            done, _ = await asyncio.wait(tasks, return_when=asyncio.FIRST_EXCEPTION)
            for t in done:
                t.result()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)

    async def _reader(self) -> None:
        pubsub = self._pubsub
        own = self.replica_id
        while True:
            msg = await pubsub.get_message(timeout=5.0)
            if msg is None:
                continue
            kind = msg.get("type")
            ch = msg.get("channel")
            ch = ch.decode() if isinstance(ch, bytes) else ch
            if not ch or not ch.startswith(PREFIX):
                continue
            room = ch[len(PREFIX):]
            if kind == "subscribe":
                for f in self._sub_waiters.pop(room, []):
                    if not f.done():
                        f.set_result(None)
                continue
            if kind != "message":
                continue
            data = msg["data"]
            data = data.decode() if isinstance(data, bytes) else data
            origin, _, text = data.partition(" ")
            if origin == own or not text:
                continue
            self.counters["received"] += 1
            try:
                self._on_message(room, origin, text)
            except Exception:
                log.exception("delivering a remote event of room %s failed", room)

    async def _writer(self) -> None:
        client = self._client
        while True:
            if not self._ops:
                self._ops_wake.clear()
                await self._ops_wake.wait()
            batch = list(self._ops)
            self._ops.clear()
            pipe = client.pipeline(transaction=False)
            unsubs = []
            for op in batch:
                kind, room = op[0], op[1]
                if kind == "pub":
                    pipe.publish(channel(room), f"{self.replica_id} {op[2]}")
                elif kind == "own":
                    pipe.eval(_OWN, 2, owner_key(room), ready_key(room), self.replica_id, self.ttl_ms, op[2], op[3])
                elif kind == "release":
                    pipe.eval(_RELEASE, 2, owner_key(room), ready_key(room), self.replica_id)
                elif kind == "unsub":
                    unsubs.append(room)
            try:
                results = await asyncio.wait_for(pipe.execute(), 3.0) if len(pipe) else []
                if unsubs:
                    # Not re-subscribed meanwhile (subscribe is immediate, unsubscribe queued).
                    gone = [channel(r) for r in unsubs if r not in self.subscribed]
                    if gone:
                        await self._pubsub.unsubscribe(*gone)
            except BaseException:
                for op in batch:
                    if op[0] == "own" and op[4] is not None and not op[4].done():
                        op[4].set_result(None)
                raise
            it = iter(results)
            for op in batch:
                if op[0] == "unsub":
                    continue
                r = next(it)
                if op[0] == "pub":
                    self.counters["published"] += 1
                elif op[0] == "own":
                    fut = op[4]
                    if fut is not None:
                        if not fut.done():
                            fut.set_result(bool(r))
                    elif not r:
                        self._lose(op[1])

    async def _refresher(self) -> None:
        client = self._client
        while True:
            await asyncio.sleep(self.refresh_s)
            if self.owned:
                rooms = list(self.owned)
                pipe = client.pipeline(transaction=False)
                for room in rooms:
                    pipe.eval(_OWN, 2, owner_key(room), ready_key(room), self.replica_id, self.ttl_ms, "-", "")
                results = await asyncio.wait_for(pipe.execute(), 3.0)
                for room, ok in zip(rooms, results):
                    if not ok and room in self.owned:
                        self._lose(room)
            else:
                await asyncio.wait_for(client.ping(), 3.0)


class Bus:
    """The interface ``server.sharing`` uses (``RedisBus`` is one; an in-memory bus for one
    process could stand in). Documentation only."""

    replica_id: str
    connected: bool
    start: Callable[[], Awaitable[None]]
    close: Callable[..., Awaitable[None]]
    claim: Callable[[str], Awaitable[str]]
    release: Callable[[str], None]
    set_ready: Callable[[str, "str | None"], None]
    publish: Callable[[str, str], None]
    subscribe: Callable[[str], Awaitable["str | None"]]
    unsubscribe: Callable[[str], None]
    owners: Callable[[Iterable[str]], Awaitable["dict[str, str | None] | None"]]
    status: Callable[[], dict]
