"""Rooms across replicas (``serve --redis``): a real redis-server on a free port, two replicas
of the server, real websocket clients, the real engine."""
import asyncio
import json
import shutil
import signal
import socket
import subprocess
import time
import urllib.request

import pytest
from websockets.asyncio.client import connect

from server.app import ServerConfig
from server.testing import ServerProcess, ServerThread
from test_server import CLIP, as_export_entry, collect_until_end, expected_frames, obs_session, pcm16_chunks, \
    publish, recv_json, run, visemes

pytestmark = pytest.mark.skipif(shutil.which("redis-server") is None,
                                reason="needs redis-server (scripts/setup-test-deps.sh installs it)")
TIMEOUT_S = 30


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class RedisServer:
    """``redis-server`` on a free port, without persistence; stop() and start() again keep the port."""

    def __init__(self):
        self.port = free_port()
        self.proc = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> None:
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                                      "--save", "", "--appendonly", "no"],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if self.command("PING") == "+PONG":
                return
            time.sleep(0.05)
        raise RuntimeError("redis-server did not answer PING")

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            self.proc.wait(10)
        self.proc = None

    def command(self, *args: str) -> str | None:
        """One command over a raw socket: the first line of the answer (None if unreachable)."""
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=1) as s:
                s.sendall(("*%d\r\n" % len(args) + "".join(f"${len(a)}\r\n{a}\r\n" for a in args)).encode())
                data = s.recv(65536).decode()
                if data.startswith("$") and not data.startswith("$-1"):
                    return data.split("\r\n")[1]
                return data.split("\r\n")[0]
        except OSError:
            return None


@pytest.fixture(scope="module")
def redis_server():
    r = RedisServer()
    r.start()
    try:
        yield r
    finally:
        r.stop()


def warmed(srv):
    """Wait until the replica has composited its default character's states (at start, in the
    background), so OBS frame timing does not depend on the machine's speed."""
    wait_for(lambda: srv.call(lambda s: all(t.done() for t in s._warming)), timeout_s=120)
    return srv


@pytest.fixture(scope="module")
def replicas(redis_server):
    with ServerThread(ServerConfig(port=0, redis_url=redis_server.url)) as a, \
            ServerThread(ServerConfig(port=0, redis_url=redis_server.url)) as b:
        yield a, warmed(b)


def stats(srv):
    with urllib.request.urlopen(f"{srv.http_url}/v1/stats", timeout=10) as r:
        return json.loads(r.read())


def wait_for(pred, timeout_s=10.0, step_s=0.05):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        v = pred()
        if v:
            return v
        time.sleep(step_s)
    raise AssertionError("condition not met in time")


async def wait_subscribed(srv, room, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while room not in srv.call(lambda s: set(s.sharing.bus.subscribed)):
        assert time.monotonic() < deadline, f"room {room} never subscribed"
        await asyncio.sleep(0.05)


async def until(ws, pred, timeout_s=TIMEOUT_S):
    """Events up to and including the first one pred accepts."""
    out = []
    deadline = time.monotonic() + timeout_s
    while True:
        ev = await recv_json(ws, max(0.1, deadline - time.monotonic()))
        out.append(ev)
        if pred(ev):
            return out


def test_remote_watcher_and_obs_viewer_get_the_export_frames(replicas):
    """A publisher on replica A; a watcher and an OBS viewer on replica B get exactly its frames
    (those `export --format frames` gives), and B composites each state once for its viewers."""
    a, b = replicas
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        async with connect(f"{b.ws_url}/v1/watch?room=shared", max_queue=None) as w:
            assert await recv_json(w) == {"type": "watching", "protocol": 1, "room": "shared", "streaming": False}
            obs = [asyncio.ensure_future(obs_session(f"{b.ws_url}/v1/obs?room=shared")) for _ in range(3)]
            watched = asyncio.ensure_future(collect_until_end(w))
            await asyncio.sleep(0.5)
            pub = asyncio.ensure_future(publish(f"{a.ws_url}/v1/stream?room=shared",
                                                {"type": "hello", "sample_rate": rate}, chunks, paced_s=0.02))
            await asyncio.sleep(1.0)
            # A watcher joining B mid-stream learns the stream from Redis.
            async with connect(f"{b.ws_url}/v1/watch?room=shared", max_queue=None) as late:
                hi = await recv_json(late)
                first = await recv_json(late)
                rest = await collect_until_end(late)
            ready, events = await pub
            return ready, events, await watched, await asyncio.gather(*obs), hi, first, rest

    ready, events, seen, obs, hi, first, rest = run(go())
    assert seen == [ready] + events
    assert [as_export_entry(e) for e in visemes(seen)] == expected_frames()
    assert hi["streaming"] is True and first == ready
    assert rest[-1] == events[-1] and visemes(rest) == visemes(events)[-len(visemes(rest)):]
    for _, sprites, frames in obs:
        streamed = [f for f in frames if "frame" in f]
        assert [f["frame"] for f in streamed] == [e["frame"] for e in visemes(events)]
        assert frames[-1].get("event") == "end"
    encodes, states = b.call(lambda s: ({n: x.encodes for n, x in s.arts.items()},
                                        {n: len(x.sprites) for n, x in s.arts.items()}))
    assert encodes == states, "one encode per distinct state on the replica, not per viewer"
    st = stats(b)["redis"]
    assert st["connected"] is True and st["received"] >= len(events)


def test_one_publisher_per_room_across_replicas(replicas, redis_server):
    """A publisher on A holds the room on every replica: a second one on B gets room_busy; once
    A's leaves, B's may publish at once (released, not left to expire)."""
    a, b = replicas
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        async with connect(f"{a.ws_url}/v1/stream?room=owned") as first:
            await first.send(json.dumps({"type": "hello", "sample_rate": rate}))
            assert (await recv_json(first))["type"] == "ready"
            assert redis_server.command("GET", "live2d:room:owned:publisher") == a.server.sharing.bus.replica_id
            async with connect(f"{b.ws_url}/v1/stream?room=owned") as second:
                err = await recv_json(second)
                await asyncio.wait_for(second.wait_closed(), TIMEOUT_S)
                busy = err, second.close_code
        # The owner key is deleted on disconnect (compare-and-delete), not left to its TTL.
        t0 = time.monotonic()
        while redis_server.command("GET", "live2d:room:owned:publisher") not in ("$-1", None):
            assert time.monotonic() - t0 < 2.0
            await asyncio.sleep(0.02)
        ready, events = await publish(f"{b.ws_url}/v1/stream?room=owned", {"type": "hello", "sample_rate": rate},
                                      chunks)
        return busy, events

    (err, code), events = run(go())
    assert err["code"] == "room_busy" and "another replica" in err["message"] and code == 1013
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames()


def test_killed_replica_lets_its_room_go(redis_server):
    """Replica A (a process) is killed mid-stream: B's watchers are told within a few seconds
    (end, reason publisher_lost) and the room can be claimed again."""
    rate, chunks = pcm16_chunks(CLIP)
    with ServerThread(ServerConfig(port=0, redis_url=redis_server.url)) as b, \
            ServerProcess("--redis", redis_server.url) as a:
        async def go():
            async with connect(f"{b.ws_url}/v1/watch?room=crash", max_queue=None) as w:
                await recv_json(w)
                async with connect(f"{a.ws_url}/v1/stream?room=crash") as pub:
                    await pub.send(json.dumps({"type": "hello", "sample_rate": rate}))
                    assert (await recv_json(pub))["type"] == "ready"
                    for c in chunks[:40]:
                        await pub.send(c)
                        await asyncio.sleep(0.02)
                    # Frames reached B; now the replica dies without releasing anything.
                    got = await until(w, lambda e: e["type"] == "viseme" and e["frame"] >= 5)
                    a.proc.send_signal(signal.SIGKILL)
                    t0 = time.monotonic()
                    more = await until(w, lambda e: e["type"] == "end", timeout_s=15)
                    told_s = time.monotonic() - t0
                ready, events = await publish(f"{b.ws_url}/v1/stream?room=crash",
                                              {"type": "hello", "sample_rate": rate}, chunks)
                return got + more, told_s, events

        seen, told_s, events = run(go())
    end = seen[-1]
    assert seen[0]["type"] == "ready"
    assert end["reason"] == "publisher_lost" and end["frames"] == visemes(seen)[-1]["frame"] + 1
    assert told_s < 8.0, f"watchers told after {told_s:.1f} s"
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames()
    print(f"watchers told {told_s:.2f} s after the replica was killed")


def test_redis_outage_is_reported_and_survived(replicas, redis_server):
    """Redis stops: stats and every socket say so, local streams go on unchanged, remote streams
    end with publisher_lost; Redis returns: sockets are told, and rooms are shared again."""
    a, b = replicas
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        wa = await connect(f"{a.ws_url}/v1/watch?room=outage", max_queue=None)
        wb = await connect(f"{b.ws_url}/v1/watch?room=outage", max_queue=None)
        try:
            await recv_json(wa)
            await recv_json(wb)
            # A remote stream is open when Redis goes.
            pub = await connect(f"{a.ws_url}/v1/stream?room=outage")
            await pub.send(json.dumps({"type": "hello", "sample_rate": rate}))
            assert (await recv_json(pub))["type"] == "ready"
            for c in chunks[:20]:
                await pub.send(c)
            await until(wb, lambda e: e["type"] == "viseme")
            redis_server.stop()
            t0 = time.monotonic()
            on_b = await until(wb, lambda e: e.get("code") == "redis_unavailable", timeout_s=10)
            told_s = time.monotonic() - t0
            on_b += await until(wb, lambda e: e["type"] == "end", timeout_s=5)
            # The publisher on A is told too; its stream and A's local watcher go on.
            for c in chunks[20:]:
                await pub.send(c)
            await pub.send(json.dumps({"type": "end"}))
            pub_events = await until(pub, lambda e: e["type"] == "end")
            await pub.close()
            local = await until(wa, lambda e: e["type"] == "end")
            st_a, st_b = await asyncio.to_thread(stats, a), await asyncio.to_thread(stats, b)
            # A new stream during the outage: local watchers only, frames unchanged.
            _, during = await publish(f"{a.ws_url}/v1/stream?room=outage", {"type": "hello", "sample_rate": rate},
                                      chunks)
            local2 = await until(wa, lambda e: e["type"] == "end")
            redis_server.start()
            back = await until(wb, lambda e: e.get("code") == "redis_restored", timeout_s=10)
            await until(wa, lambda e: e.get("code") == "redis_restored", timeout_s=10)
            await asyncio.to_thread(wait_for, lambda: stats(a)["redis"]["connected"] and stats(b)["redis"]["connected"])
            ready, after = await publish(f"{a.ws_url}/v1/stream?room=outage", {"type": "hello", "sample_rate": rate},
                                         chunks)
            remote_after = await until(wb, lambda e: e["type"] == "end")
            return dict(on_b=on_b, told_s=told_s, pub_events=pub_events, local=local, st_a=st_a, st_b=st_b,
                        during=during, local2=local2, back=back, ready=ready, after=after, remote_after=remote_after)
        finally:
            await wa.close()
            await wb.close()

    r = run(go())
    assert r["told_s"] < 5.0
    warning = [e for e in r["on_b"] if e["type"] == "warning"][0]
    assert warning["code"] == "redis_unavailable" and "Redis" in warning["message"]
    assert r["on_b"][-1]["type"] == "end" and r["on_b"][-1]["reason"] == "publisher_lost"
    for st in (r["st_a"], r["st_b"]):
        assert st["redis"]["connected"] is False and st["redis"]["error"]
        assert st["redis"]["url"] == redis_server.url
    pub_warnings = [e for e in r["pub_events"] if e["type"] == "warning"]
    assert [w["code"] for w in pub_warnings] == ["redis_unavailable"]
    # A's local watcher got the whole stream (and the warning), exactly as without Redis.
    want = expected_frames()
    assert [as_export_entry(e) for e in visemes(r["local"])] == want
    assert [as_export_entry(e) for e in visemes(r["during"])] == want
    assert [as_export_entry(e) for e in visemes(r["local2"])] == want
    assert [e["code"] for e in r["during"] if e["type"] == "warning"] == ["redis_unavailable"]
    # Shared again once Redis is back.
    assert r["remote_after"][-1] == r["after"][-1]
    assert [as_export_entry(e) for e in visemes(r["remote_after"])] == want
    assert r["remote_after"][0] == r["ready"]
    print(f"redis outage told in {r['told_s']:.2f} s")


def test_without_redis_stats_have_no_redis_and_the_module_is_not_imported():
    """Without --redis nothing changes: no redis key in stats, redis not imported."""
    code = ("import sys, asyncio\n"
            "from server.app import ServerConfig, make_app, SERVER\n"
            "app = make_app(ServerConfig(port=0, preload=False))\n"
            "assert app[SERVER].sharing is None\n"
            "assert 'redis' not in sys.modules and 'server.redis_bus' not in sys.modules, sorted(sys.modules)\n")
    import sys
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
