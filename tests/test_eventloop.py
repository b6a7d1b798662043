"""The server's event loop (server/eventloop.py): publishers' sockets read once per round, every
other socket as its data comes."""
import asyncio
import selectors
import socket
import time

import pytest

from server.eventloop import DeferringSelector, RoundLoop


def _pair():
    a, b = socket.socketpair()
    a.setblocking(False)
    b.setblocking(False)
    return a, b


@pytest.fixture
def sel():
    """A DeferringSelector with ``watch(name, deferred=False)``: a registered socket and the peer
    that writes to it, both closed with the selector at the end."""
    selector, opened = DeferringSelector(), []

    def watch(name, deferred=False):
        sock, peer = _pair()
        opened.extend((sock, peer))
        selector.register(sock, selectors.EVENT_READ, name)
        if deferred:
            selector.defer(sock.fileno())
        return sock, peer

    selector.watch = watch
    yield selector
    selector.close()
    for s in opened:
        s.close()


def test_a_deferred_socket_is_reported_only_once_its_time_has_come(sel):
    """Until the time given, select() reports the other sockets' data and waits no longer than
    asked; from then on the deferred socket's data is reported too, all at once."""
    _, pub_peer = sel.watch("publisher", deferred=True)
    _, other_peer = sel.watch("watcher")
    pub_peer.send(b"audio")
    sel.until = time.perf_counter() + 30.0
    t = time.perf_counter()
    assert sel.select(0.05) == []                        # only deferred data waits: nothing yet
    assert time.perf_counter() - t < 5.0                 # the loop's own timeout still holds
    other_peer.send(b"ping")
    assert [k.data for k, _ in sel.select(10.0)] == ["watcher"]
    assert [k.data for k, _ in sel.select(0)] == ["watcher"]   # a busy loop's polls: the same
    sel.until = time.perf_counter() - 0.001              # the round is due
    assert sorted(k.data for k, _ in sel.select(0)) == ["publisher", "watcher"]
    sel.until = None                                     # no rounds: everything as it comes
    assert sorted(k.data for k, _ in sel.select(0)) == ["publisher", "watcher"]


def test_a_wait_that_reaches_the_time_reads_everything_in_the_same_call(sel):
    """A wait cut short by nothing but reaching ``until`` reports the deferred data in that same
    select(), before the loop runs the timers due then (the round's own timer among them)."""
    _, peer = sel.watch("publisher", deferred=True)
    peer.send(b"audio")
    sel.until = time.perf_counter() + 0.02
    assert [k.data for k, _ in sel.select(1.0)] == ["publisher"]


def test_writes_waiting_on_a_deferred_socket_are_reported_at_once(sel):
    """Only reads wait: a deferred socket that has output waiting is told when it can write."""
    pub, peer = sel.watch("publisher", deferred=True)
    sel.modify(pub, selectors.EVENT_READ | selectors.EVENT_WRITE, "publisher")
    peer.send(b"audio")
    sel.until = time.perf_counter() + 30.0
    ready = sel.select(1.0)
    assert [(k.data, ev) for k, ev in ready] == [("publisher", selectors.EVENT_WRITE)]


def test_a_closed_sockets_number_starts_undeferred_for_the_next_socket(sel):
    pub, peer = sel.watch("publisher", deferred=True)
    sel.unregister(pub)
    pub.close()
    peer.close()
    _, new_peer = sel.watch("next")
    new_peer.send(b"hello")
    sel.until = time.perf_counter() + 30.0
    assert [k.data for k, _ in sel.select(1.0)] == ["next"]


def test_the_loop_delivers_a_publishers_data_at_its_round_and_the_rest_at_once():
    """On a RoundLoop a deferred socket's data reaches its protocol once the round is due, and
    another socket's as it comes; the loop's timers and threadsafe calls are not held up."""
    loop = RoundLoop()
    got: dict[str, float] = {}

    class Recorder(asyncio.Protocol):
        def __init__(self, name):
            self.name = name

        def data_received(self, data):
            got.setdefault(self.name, time.perf_counter())

    async def main():
        (pub, pub_peer), (other, other_peer) = _pair(), _pair()
        t_pub, _ = await loop.create_connection(lambda: Recorder("publisher"), sock=pub)
        t_other, _ = await loop.create_connection(lambda: Recorder("watcher"), sock=other)
        until = time.perf_counter() + 1.5
        loop.defer_reads(t_pub.get_extra_info("socket"))
        loop.defer_reads_until(until)
        pub_peer.send(b"audio")
        other_peer.send(b"ping")
        timer = loop.create_future()
        loop.call_later(0.05, timer.set_result, time.perf_counter())
        threadsafe = loop.create_future()
        import threading
        threading.Thread(target=lambda: loop.call_soon_threadsafe(threadsafe.set_result, time.perf_counter())).start()
        fired_at = await timer
        await threadsafe
        while "publisher" not in got:
            await asyncio.sleep(0.01)
        for t in (t_pub, t_other):
            t.close()
        pub_peer.close()
        other_peer.close()
        return until, fired_at

    try:
        until, fired_at = loop.run_until_complete(main())
    finally:
        loop.close()
    assert got["publisher"] >= until                  # held until its round
    assert got["watcher"] < until and fired_at < until
