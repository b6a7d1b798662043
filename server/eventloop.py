"""The server's asyncio event loop: publishers' audio read once per engine round.

A publisher sends a 20 ms message every 20 ms, and the engine uses it only at the next round
(every 40 ms under load). Read as it comes, each message costs the loop a wake-up and a
``recv``; read when the round is due, a socket's two messages come in one ``recv`` and the
loop wakes once for all of them. :class:`RoundLoop` is asyncio's selector loop with that
one change: sockets marked with :meth:`RoundLoop.defer_reads` are not watched until the time
given to :meth:`RoundLoop.defer_reads_until` (the engine worker's next round), while every
other socket (watchers, the engine processes' links, HTTP, Redis, writes that wait) is
watched as always. Audio still makes its round, which starts later by the batch's reading
(about 1 ms at 40 streams); control messages on a publisher's socket wait at most one round
period. uvloop has no such hook, so under ``--loop uvloop`` every socket is read as it comes,
and so on systems without epoll (:func:`new_event_loop` then gives asyncio's own loop).
"""
from __future__ import annotations

import asyncio
import select
import selectors
import time


# epoll is Linux's; elsewhere the server runs on asyncio's default loop (new_event_loop).
_Epoll = getattr(selectors, "EpollSelector", selectors.DefaultSelector)


class DeferringSelector(_Epoll):
    """An epoll selector that, until :attr:`until` (a ``time.perf_counter`` time, or None),
    waits only for the file descriptors not marked deferred, then reports everything ready.

    A second epoll holds every registration except deferred fds' read interest; it is the one
    waited on while reads are deferred, and the whole set is then polled without waiting."""

    def __init__(self) -> None:
        super().__init__()
        self._prompt = select.epoll()
        self._prompt_mask: dict[int, int] = {}    # fd -> its events in the prompt epoll
        self._deferred: set[int] = set()
        self.until: float | None = None

    def _mask_of(self, fd: int, events: int) -> int:
        mask = 0
        if events & selectors.EVENT_READ and fd not in self._deferred:
            mask |= select.EPOLLIN
        if events & selectors.EVENT_WRITE:
            mask |= select.EPOLLOUT
        return mask

    def _sync(self, fd: int) -> None:
        """Make the prompt epoll's interest in ``fd`` match its registration."""
        key = self.get_map().get(fd)
        want = self._mask_of(fd, key.events) if key is not None else 0
        have = self._prompt_mask.get(fd, 0)
        if want == have:
            return
        if not have:
            self._prompt.register(fd, want)
            self._prompt_mask[fd] = want
        elif not want:
            self._prompt.unregister(fd)
            del self._prompt_mask[fd]
        else:
            self._prompt.modify(fd, want)
            self._prompt_mask[fd] = want

    def register(self, fileobj, events, data=None):
        key = super().register(fileobj, events, data)
        self._sync(key.fd)
        return key

    def unregister(self, fileobj):
        key = super().unregister(fileobj)
        # The fd's number may be reused by another socket: it starts undeferred.
        self._deferred.discard(key.fd)
        self._sync(key.fd)
        return key

    def modify(self, fileobj, events, data=None):
        key = super().modify(fileobj, events, data)
        self._sync(key.fd)
        return key

    def defer(self, fd: int) -> None:
        """Read ``fd`` only once :attr:`until` has passed (or when something else wakes the loop)."""
        self._deferred.add(fd)
        self._sync(fd)

    def select(self, timeout: float | None = None):
        until = self.until
        if until is not None and self._deferred:
            wait = until - time.perf_counter()
            if wait > 0:
                # Before ``until`` only the prompt fds are reported, so a deferred socket's
                # data is read all at once when the round is due, never part-way.
                if timeout is not None and timeout < wait:
                    wait = timeout
                events = self._prompt.poll(wait, max(1, len(self._prompt_mask)))
                if time.perf_counter() < until:
                    return self._keys_of(events)
                # The wait (rounded up to a millisecond by epoll) reached ``until``: read
                # everything now, before the timers this iteration runs.
                timeout = 0
        return super().select(timeout)

    def _keys_of(self, events: list[tuple[int, int]]) -> list[tuple[selectors.SelectorKey, int]]:
        """The prompt epoll's (fd, epoll events) as select() reports them (as EpollSelector does)."""
        ready = []
        fd_to_key = self.get_map()
        for fd, ev in events:
            key = fd_to_key.get(fd)
            if key is not None:
                mask = ((selectors.EVENT_READ if ev & ~select.EPOLLOUT else 0)
                        | (selectors.EVENT_WRITE if ev & ~select.EPOLLIN else 0))
                ready.append((key, mask & key.events))
        return ready

    def close(self) -> None:
        self._prompt.close()
        super().close()


class RoundLoop(asyncio.SelectorEventLoop):
    """asyncio's selector event loop on a :class:`DeferringSelector`."""

    def __init__(self) -> None:
        self._deferring = DeferringSelector()
        super().__init__(self._deferring)

    def defer_reads(self, sock) -> None:
        """Read this socket (a publisher's) only when the next round is due."""
        try:
            fd = sock.fileno()
        except (AttributeError, OSError, ValueError):
            return
        if fd >= 0:
            self._deferring.defer(fd)

    def defer_reads_until(self, t: float | None) -> None:
        """Deferred sockets are next read at ``t`` (``time.perf_counter`` seconds; None: read
        them as their data comes)."""
        self._deferring.until = t


def new_event_loop() -> asyncio.AbstractEventLoop:
    """The loop ``serve`` runs on: a RoundLoop where epoll exists, else asyncio's default."""
    return RoundLoop() if hasattr(select, "epoll") else asyncio.new_event_loop()
