"""Bad clients, limits and access control: each gets a clear error, and other streams go on."""
import asyncio
import json
import struct
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed, InvalidStatus

from server.app import ServerConfig, make_app
from server.protocol import Limits
from server.testing import ServerThread

DATA = Path(__file__).parent / "data" / "real"
CLIP = DATA / "LJ001-0002.wav"
TIMEOUT_S = 30


def run(coro, timeout_s=120):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


@pytest.fixture(scope="module")
def srv():
    limits = Limits(max_rooms=8, max_connections=40, max_watchers_per_room=3, hello_timeout_s=1.5,
                    max_message_bytes=64 * 1024)
    with ServerThread(ServerConfig(port=0, limits=limits)) as s:
        yield s


@pytest.fixture(scope="module")
def tokened():
    with ServerThread(ServerConfig(port=0, token="s3cret-token", allow_origins=("http://overlay.test:3000",))) as s:
        yield s


def clip_chunks(chunk_ms=20):
    x, rate = sf.read(str(CLIP), dtype="int16")
    step = int(rate * chunk_ms / 1000)
    return rate, [x[i:i + step].astype("<i2").tobytes() for i in range(0, len(x), step)]


def expected():
    from live2d_sync.engine.lipsync import track_file
    return [f.to_dict() for f in track_file(CLIP).frames]


def entries(events):
    return [{"frame": e["frame"], "t": round(e["t_ms"] / 1000, 6), "viseme": e["viseme"],
             "probabilities": e["probabilities"], "intensity": e["intensity"]} for e in events if e["type"] == "viseme"]


async def recv_json(ws):
    return json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT_S))


async def error_of(url, *messages, **kw):
    """Send messages; return (the error message, the close code)."""
    async with connect(url, max_size=None, **kw) as ws:
        for m in messages:
            try:
                await ws.send(m)
            except ConnectionClosed:
                break
        ev = None
        while True:
            try:
                got = await recv_json(ws)
            except ConnectionClosed:
                break
            if got["type"] == "error":
                ev = got
        await asyncio.wait_for(ws.wait_closed(), TIMEOUT_S)
        return ev, ws.close_code


async def good_stream(url, paced=False):
    """A well-behaved publisher: returns its viseme entries."""
    rate, chunks = clip_chunks()
    async with connect(url, max_size=None, max_queue=None) as ws:
        await ws.send(json.dumps({"type": "hello", "sample_rate": rate}))
        assert (await recv_json(ws))["type"] == "ready"
        for c in chunks:
            await ws.send(c)
            if paced:
                await asyncio.sleep(0.02)
        await ws.send('{"type": "end"}')
        events = []
        while not events or events[-1]["type"] != "end":
            events.append(await recv_json(ws))
        return entries(events)


HELLO = json.dumps({"type": "hello", "sample_rate": 16000})


@pytest.mark.parametrize("first,code,close", [
    ("this is not json", "bad_json", 1003),
    ('["hello"]', "bad_json", 1003),
    ('{"type": "hello", "sample_rate": "fast"}', "bad_hello", 1008),
    ('{"type": "hello", "sample_rate": 16000, "channels": true}', "bad_hello", 1008),
    ('{"type": "hello", "sample_rate": 16000, "format": 1}', "bad_hello", 1008),
    ('{"type": "hello", "sample_rate": 2000}', "unsupported_rate", 1008),
    ('{"type": "hello", "sample_rate": 16000, "format": "ulaw"}', "unsupported_format", 1008),
    ('{"type": "hello", "sample_rate": 16000, "channels": 9}', "unsupported_channels", 1008),
    ('{"type": "hello", "sample_rate": 16000, "mouth_set": "x"}', "unsupported_mouth_set", 1008),
    ('{"type": "start"}', "bad_hello", 1008),
    (b"\x00\x01" * 100, "no_hello", 1008),
    ('{"type": "hello", "sample_rate": 16000, "client": "' + "x" * 5000 + '"}', "too_large", 1009),
])
def test_bad_first_message(srv, first, code, close):
    """A malformed, mistyped, unsupported or binary first message gets its error code, then a close code."""
    ev, got_close = run(error_of(f"{srv.ws_url}/v1/stream?room=bad", first))
    assert ev["code"] == code and ev["message"]
    assert got_close == close


def test_unsupported_rate_names_the_rate(srv):
    """The unsupported_rate message names the rate and the supported range."""
    ev, _ = run(error_of(f"{srv.ws_url}/v1/stream?room=rate", json.dumps({"type": "hello", "sample_rate": 200000})))
    assert "200000" in ev["message"] and "8000" in ev["message"] and "96000" in ev["message"]


def test_oversized_audio_message(srv):
    """An audio message over the limit is too_large (1009)."""
    ev, close = run(error_of(f"{srv.ws_url}/v1/stream?room=big", HELLO, b"\x00" * (65 * 1024)))
    assert ev["code"] == "too_large" and str(65 * 1024) in ev["message"] and str(64 * 1024) in ev["message"]
    assert close == 1009


def test_huge_message_closed_by_websocket_layer(srv):
    """A message far over the limit is cut off by the websocket layer (1009) without buffering it."""
    async def go():
        async with connect(f"{srv.ws_url}/v1/stream?room=huge", max_size=None) as ws:
            await ws.send(HELLO)
            await recv_json(ws)
            try:
                await ws.send(b"\x00" * (2 * 1024 * 1024))
            except ConnectionClosed:
                pass
            await asyncio.wait_for(ws.wait_closed(), TIMEOUT_S)
            return ws.close_code
    assert run(go()) == 1009


def test_unknown_text_during_stream(srv):
    """A text message other than end during a stream is bad_message."""
    ev, close = run(error_of(f"{srv.ws_url}/v1/stream?room=txt", HELLO, b"\x00\x00" * 160, '{"type": "pause"}'))
    assert ev["code"] == "bad_message" and "pause" in ev["message"] and close == 1003


def test_nan_f32_audio(srv):
    """f32 audio with NaN is bad_audio."""
    hello = json.dumps({"type": "hello", "sample_rate": 16000, "format": "f32"})
    ev, _ = run(error_of(f"{srv.ws_url}/v1/stream?room=nan", hello, np.array([0, np.nan], "<f4").tobytes()))
    assert ev["code"] == "bad_audio"


def test_odd_length_tail_is_reported(srv):
    """A stream ending on half a sample reports the dropped byte in its end message."""
    async def go():
        async with connect(f"{srv.ws_url}/v1/stream?room=odd") as ws:
            await ws.send(HELLO)
            await recv_json(ws)
            await ws.send(b"\x00\x01" * 800 + b"\x07")
            await ws.send('{"type": "end"}')
            while True:
                ev = await recv_json(ws)
                if ev["type"] == "end":
                    return ev
    end = run(go())
    assert end["dropped_bytes"] == 1 and end["duration_ms"] == pytest.approx(50.0)


def test_hello_timeout(srv):
    """A publisher that never says hello is closed after the hello timeout."""
    ev, close = run(error_of(f"{srv.ws_url}/v1/stream?room=slow"))
    assert ev["code"] == "hello_timeout" and close == 1008


@pytest.mark.parametrize("query,code", [("", "bad_room"), ("room=", "bad_room"), ("room=../../etc", "bad_room"),
                                        ("room=" + "a" * 65, "bad_room"), ("room=a%2Fb", "bad_room")])
def test_bad_room_names(srv, query, code):
    """Missing, empty, path-like or overlong room names are bad_room on every endpoint."""
    for path in ("/v1/stream", "/v1/watch", "/v1/obs"):
        ev, close = run(error_of(f"{srv.ws_url}{path}?{query}"))
        assert ev["code"] == code and close == 1008, path


@pytest.mark.parametrize("name", ["../../etc/passwd", "..", "a.b", "x" * 65])
def test_bad_character_names(srv, name):
    """A character name that could be a path is bad_character, never looked up on disk."""
    from urllib.parse import quote
    ev, _ = run(error_of(f"{srv.ws_url}/v1/obs?room=r&character={quote(name, safe='')}"))
    assert ev["code"] == "bad_character"


def test_second_publisher_is_refused_and_first_unharmed(srv):
    """A second publisher in a room is room_busy; the first one's frames are unchanged."""
    async def go():
        first = asyncio.ensure_future(good_stream(f"{srv.ws_url}/v1/stream?room=busy", paced=True))
        await asyncio.sleep(0.3)
        err = await error_of(f"{srv.ws_url}/v1/stream?room=busy", HELLO)
        return err, await first
    (ev, close), frames = run(go())
    assert ev["code"] == "room_busy" and close == 1013
    assert frames == expected()


def test_disconnect_mid_stream(srv):
    """A publisher vanishing mid-stream ends the stream for watchers; the room is free again."""
    rate, chunks = clip_chunks()

    async def go():
        async with connect(f"{srv.ws_url}/v1/watch?room=drop", max_queue=None) as w:
            await recv_json(w)
            ws = await connect(f"{srv.ws_url}/v1/stream?room=drop")
            await ws.send(HELLO)
            await recv_json(ws)
            for c in chunks[:40]:
                await ws.send(c)
            await asyncio.sleep(0.3)
            ws.transport.abort()  # no close handshake: the TCP connection just dies
            seen = []
            while not seen or seen[-1]["type"] != "end":
                seen.append(await recv_json(w))
            again = await good_stream(f"{srv.ws_url}/v1/stream?room=drop")
            return seen, again
    seen, again = run(go())
    assert seen[-1]["reason"] == "disconnected" and seen[-1]["frames"] > 0
    assert again == expected()


def test_too_many_watchers(srv):
    """A room's watcher limit is enforced with too_many_watchers."""
    async def go():
        keep = [await connect(f"{srv.ws_url}/v1/watch?room=full") for _ in range(3)]
        try:
            for k in keep:
                await recv_json(k)
            return await error_of(f"{srv.ws_url}/v1/watch?room=full")
        finally:
            for k in keep:
                await k.close()
    ev, close = run(go())
    assert ev["code"] == "too_many_watchers" and close == 1013


def test_too_many_rooms(srv):
    """The room count is bounded with too_many_rooms; rooms free up when left."""
    async def go():
        keep = []
        try:
            for i in range(8):
                ws = await connect(f"{srv.ws_url}/v1/watch?room=r{i}")
                await recv_json(ws)
                keep.append(ws)
            return await error_of(f"{srv.ws_url}/v1/watch?room=one-more")
        finally:
            for k in keep:
                await k.close()
    ev, close = run(go())
    assert ev["code"] == "too_many_rooms" and close == 1013


def test_watchers_only_listen(srv):
    """A watcher that sends a message is told it may not."""
    ev, close = run(error_of(f"{srv.ws_url}/v1/watch?room=talk", '{"type": "hello"}'))
    assert ev["code"] == "bad_message"


def test_connection_flood_leaves_a_stream_alone(srv):
    """A flood of idle connections hits too_many_connections and the hello timeout; a live stream is unaffected."""
    async def idle(i):
        try:
            async with connect(f"{srv.ws_url}/v1/stream?room=flood{i % 50}x", open_timeout=TIMEOUT_S) as ws:
                try:
                    return (await recv_json(ws)).get("code")
                except ConnectionClosed:
                    return "closed"
        except (OSError, InvalidStatus, asyncio.TimeoutError):
            return "refused"

    async def go():
        stream = asyncio.ensure_future(good_stream(f"{srv.ws_url}/v1/stream?room=floodstream", paced=True))
        await asyncio.sleep(0.2)
        codes = await asyncio.gather(*(idle(i) for i in range(80)))
        return codes, await stream

    codes, frames = run(go())
    assert frames == expected()
    assert codes.count("too_many_connections") + codes.count("too_many_rooms") >= 40
    assert codes.count("hello_timeout") >= 1
    # ... and the server takes new streams afterwards.
    assert run(good_stream(f"{srv.ws_url}/v1/stream?room=after")) == expected()


def test_bad_clients_do_not_disturb_a_stream(srv):
    """Garbage, oversized, binary-first and vanishing clients beside a paced stream leave its frames exact."""
    async def vandal(kind):
        url = f"{srv.ws_url}/v1/stream?room=v{kind}"
        try:
            if kind == 0:
                await error_of(url, "garbage")
            elif kind == 1:
                await error_of(url, HELLO, b"\x00" * (100 * 1024))
            elif kind == 2:
                await error_of(url, b"\x01\x02\x03")
            else:
                ws = await connect(url)
                await ws.send(HELLO)
                await ws.send(b"\x00\x10" * 3000)
                ws.transport.abort()
        except (ConnectionClosed, OSError):
            pass

    async def go():
        stream = asyncio.ensure_future(good_stream(f"{srv.ws_url}/v1/stream?room=victim", paced=True))
        for _ in range(3):
            await asyncio.gather(*(vandal(k) for k in range(4)))
        return await stream

    assert run(go()) == expected()


def test_http_to_websocket_endpoint(srv):
    """A plain GET of a websocket endpoint is a 400 with a JSON error."""
    import urllib.error
    import urllib.request
    with pytest.raises(urllib.error.HTTPError) as e:
        urllib.request.urlopen(f"{srv.http_url}/v1/stream?room=x", timeout=TIMEOUT_S)
    assert e.value.code == 400 and json.loads(e.value.read())["type"] == "error"


def test_slow_viewer_holds_bounded_frames():
    """An OBS viewer that never reads keeps at most its queue's few frames; older ones are dropped."""
    from server.stage import Sprite, Viewer

    async def go():
        never = asyncio.Event()

        async def blocked(_):
            await never.wait()
        v = Viewer(blocked, blocked, maxlen=4)
        task = asyncio.ensure_future(v.run())
        sprite = Sprite(0, "k", struct.pack("<I", 0) + b"png")
        for i in range(10_000):
            v.offer(sprite, f'{{"frame": {i}}}')
            if i % 100 == 0:
                await asyncio.sleep(0)
        task.cancel()
        return v
    v = run(go())
    assert len(v.queue) <= 4 and v.dropped >= 10_000 - 5


# --- access control ------------------------------------------------------------------------------

def http(url, headers=None, data=None, method=None):
    import urllib.error
    import urllib.request
    req = urllib.request.Request(url, headers=headers or {}, data=data, method=method)
    try:
        with urllib.request.urlopen(req, timeout=TIMEOUT_S) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def test_public_bind_without_token_refused():
    """Binding a non-loopback address without a token is refused before anything listens."""
    with pytest.raises(ValueError, match="--token"):
        make_app(ServerConfig(host="0.0.0.0"))
    with pytest.raises(ValueError):
        ServerConfig(host="192.0.2.7").check()
    ServerConfig(host="0.0.0.0", token="t").check()
    ServerConfig(host="::1").check()


def test_token_required_on_http(tokened):
    """With a token, HTTP requests without it are 401; ?token= and Bearer both work."""
    base = tokened.http_url
    for path in ("/", "/mic?room=a", "/obs?room=a", "/v1/info", "/static/viewer.js"):
        status, body = http(base + path)
        assert status == 401 and json.loads(body)["code"] == "unauthorized", path
    assert http(base + "/mic?room=a&token=s3cret-token")[0] == 200
    assert http(base + "/v1/info", {"Authorization": "Bearer s3cret-token"})[0] == 200
    assert http(base + "/v1/info?token=wrong")[0] == 401
    assert http(base + "/v1/export?format=json", data=CLIP.read_bytes(), method="POST")[0] == 401


def test_token_required_on_websockets(tokened):
    """With a token, websockets without it are refused with 401; with it they stream."""
    async def go():
        for path in ("/v1/stream?room=a", "/v1/watch?room=a", "/v1/obs?room=a"):
            with pytest.raises(InvalidStatus) as e:
                async with connect(f"{tokened.ws_url}{path}"):
                    pass
            assert e.value.response.status_code == 401
        frames = await good_stream(f"{tokened.ws_url}/v1/stream?room=a&token=s3cret-token")
        async with connect(f"{tokened.ws_url}/v1/watch?room=a",
                           additional_headers={"Authorization": "Bearer s3cret-token"}) as w:
            assert (await recv_json(w))["type"] == "watching"
        return frames
    assert run(go()) == expected()


def test_origin_allow_list(tokened, srv):
    """A page of another origin cannot open a websocket; same-origin and --allow-origin pages can."""
    async def status_of(url, origin):
        try:
            async with connect(url, origin=origin) as ws:
                await recv_json(ws)
                return 101
        except InvalidStatus as e:
            return e.response.status_code

    async def go():
        base = f"{srv.ws_url}/v1/watch?room=o"
        tok = f"{tokened.ws_url}/v1/watch?room=o&token=s3cret-token"
        return [await status_of(base, "http://evil.example"),
                await status_of(base, f"http://127.0.0.1:{srv.port + 1}"),
                await status_of(base, "null"),
                await status_of(base, f"http://127.0.0.1:{srv.port}"),
                await status_of(tok, "http://overlay.test:3000"),
                await status_of(tok, "http://evil.example")]
    assert run(go()) == [403, 403, 403, 101, 101, 403]
    status, body = http(f"{srv.http_url}/v1/export", {"Origin": "http://evil.example"}, b"x", "POST")
    assert status == 403 and json.loads(body)["code"] == "bad_origin"


def test_dns_rebinding_host_refused(srv):
    """Without a token, a request whose Host is not a loopback name is refused (DNS rebinding)."""
    status, body = http(f"{srv.http_url}/v1/info", {"Host": f"evil.example:{srv.port}"})
    assert status == 403 and json.loads(body)["code"] == "bad_host"
    assert http(f"{srv.http_url}/v1/info", {"Host": f"localhost:{srv.port}"})[0] == 200
