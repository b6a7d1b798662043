"""The live service end to end: a real server on port 0, real websocket clients, the real engine."""
import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf
from websockets.asyncio.client import connect

from server.app import ServerConfig
from server.testing import ServerThread, http

DATA = Path(__file__).parent / "data" / "real"
CLIP = DATA / "LJ001-0002.wav"
CLIP2 = DATA / "bobby.wav"
ROOT = Path(__file__).resolve().parents[1]
TIMEOUT_S = 30


@pytest.fixture(scope="module")
def srv():
    with ServerThread(ServerConfig(port=0)) as s:
        yield s


def run(coro, timeout_s=120):
    return asyncio.run(asyncio.wait_for(coro, timeout_s))


def pcm16_chunks(path, chunk_ms=20):
    x, rate = sf.read(str(path), dtype="int16")
    step = int(rate * chunk_ms / 1000)
    return rate, [x[i:i + step].astype("<i2").tobytes() for i in range(0, len(x), step)]


def expected_frames(path=CLIP, fmt_fps=24, mouth_set="canonical"):
    """The entries of `export --format frames` for the file."""
    from live2d_sync.engine.formats import format_track
    from live2d_sync.engine.lipsync import track_file
    return json.loads(format_track(track_file(path, fps=fmt_fps, mouth_set=mouth_set), "frames"))["frames"]


def as_export_entry(ev):
    """A viseme event in the shape of an export entry (t in seconds, no type or canonical)."""
    return {"frame": ev["frame"], "t": round(ev["t_ms"] / 1000.0, 6), "viseme": ev["viseme"],
            "probabilities": ev["probabilities"], "intensity": ev["intensity"]}


async def recv_json(ws, timeout_s=TIMEOUT_S):
    return json.loads(await asyncio.wait_for(ws.recv(), timeout_s))


async def publish(url, hello, chunks, end=True, paced_s=0.0):
    """Send a hello and chunks (paced_s apart), then end; return (ready, events up to and including end)."""
    async with connect(url, max_size=None, max_queue=None) as ws:
        await ws.send(json.dumps(hello))
        ready = await recv_json(ws)
        assert ready["type"] == "ready", ready
        t0 = time.perf_counter()
        for i, c in enumerate(chunks):
            if paced_s:
                await asyncio.sleep(max(0.0, t0 + (i + 1) * paced_s - time.perf_counter()))
            await ws.send(c)
        events = []
        if end:
            await ws.send(json.dumps({"type": "end"}))
            while True:
                ev = await recv_json(ws)
                events.append(ev)
                if ev["type"] in ("end", "error"):
                    break
        return ready, events


async def collect_until_end(ws, n_ends=1):
    events = []
    ends = 0
    while ends < n_ends:
        ev = await recv_json(ws)
        events.append(ev)
        if ev["type"] == "end":
            ends += 1
    return events


def visemes(events):
    return [e for e in events if e["type"] == "viseme"]


def test_ready_describes_the_stream(srv):
    """ready carries protocol, fps, mouth set, its visemes and the engine's lookahead."""
    from live2d_sync.engine.lipsync import LipSync
    rate, chunks = pcm16_chunks(CLIP)
    ready, events = run(publish(f"{srv.ws_url}/v1/stream?room=ready", {"type": "hello", "sample_rate": rate}, []))
    assert ready["protocol"] == 1 and ready["fps"] == 24 and ready["mouth_set"] == "canonical"
    assert ready["lookahead_ms"] == pytest.approx(LipSync(sample_rate=rate).lookahead_ms)
    assert "Neutral" in ready["visemes"] and len(ready["visemes"]) == 12
    assert events[-1]["type"] == "end"


def test_stream_frames_equal_export_frames(srv):
    """A stream of a file in 20 ms messages gets exactly the frames `export --format frames` gives."""
    rate, chunks = pcm16_chunks(CLIP)
    hello = {"type": "hello", "sample_rate": rate, "format": "pcm16", "channels": 1}
    ready, events = run(publish(f"{srv.ws_url}/v1/stream?room=equal", hello, chunks))
    got = [as_export_entry(e) for e in visemes(events)]
    want = expected_frames()
    assert len(got) == len(want) > 30
    assert got == want
    assert [e["frame"] for e in visemes(events)] == list(range(len(want)))
    end = events[-1]
    assert end["type"] == "end" and end["frames"] == len(want)
    assert end["duration_ms"] == pytest.approx(1000 * sf.info(str(CLIP)).duration)


def test_stream_independent_of_message_sizes(srv):
    """Odd-length messages of random sizes give the same frames as 20 ms messages."""
    data = sf.read(str(CLIP), dtype="int16")[0].astype("<i2").tobytes()
    rng = np.random.default_rng(1)
    cuts = np.sort(rng.choice(np.arange(1, len(data)), size=150, replace=False))
    chunks = [data[a:b] for a, b in zip(np.r_[0, cuts], np.r_[cuts, len(data)])]
    assert any(len(c) % 2 for c in chunks)
    _, events = run(publish(f"{srv.ws_url}/v1/stream?room=sizes", {"type": "hello", "sample_rate": 16000}, chunks))
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames()


def test_f32_48k_stream_matches_offline(srv):
    """An f32 stream at 48 kHz (a browser's rate) equals the offline track of the same samples."""
    import soxr
    from live2d_sync.engine.lipsync import track_samples
    x, rate = sf.read(str(CLIP), dtype="float32")
    x48 = soxr.resample(x, rate, 48000).astype(np.float32)
    chunks = [x48[i:i + 960].astype("<f4").tobytes() for i in range(0, len(x48), 960)]
    hello = {"type": "hello", "sample_rate": 48000, "format": "f32"}
    _, events = run(publish(f"{srv.ws_url}/v1/stream?room=f32", hello, chunks))
    want = [f.to_dict() for f in track_samples(np.clip(x48, -1, 1), 48000).frames]
    assert [as_export_entry(e) for e in visemes(events)] == want


def test_mouth_set_and_fps_from_hello(srv):
    """A hello asking for Rhubarb at 30 fps gets the frames export gives for those options."""
    rate, chunks = pcm16_chunks(CLIP)
    hello = {"type": "hello", "sample_rate": rate, "mouth_set": "rhubarb", "fps": 30}
    ready, events = run(publish(f"{srv.ws_url}/v1/stream?room=rhubarb", hello, chunks))
    assert ready["mouth_set"] == "rhubarb" and ready["fps"] == 30 and "X" in ready["visemes"]
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames(fmt_fps=30, mouth_set="rhubarb")


def test_unsupported_fps_refused_by_engine(srv):
    """An fps the engine does not support is an unsupported_fps error naming it."""
    async def go():
        async with connect(f"{srv.ws_url}/v1/stream?room=fps") as ws:
            await ws.send(json.dumps({"type": "hello", "sample_rate": 16000, "fps": 25}))
            ev = await recv_json(ws)
            assert ev["code"] == "unsupported_fps" and "25" in ev["message"]
    run(go())


def test_watchers_get_the_same_events(srv):
    """Watchers that join before the publisher receive the publisher's events, end included."""
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        watchers = [await connect(f"{srv.ws_url}/v1/watch?room=shared", max_queue=None) for _ in range(5)]
        try:
            for w in watchers:
                hi = await recv_json(w)
                assert hi == {"type": "watching", "protocol": 1, "room": "shared", "streaming": False}
            tasks = [asyncio.ensure_future(collect_until_end(w)) for w in watchers]
            ready, events = await publish(f"{srv.ws_url}/v1/stream?room=shared",
                                          {"type": "hello", "sample_rate": rate}, chunks)
            seen = await asyncio.gather(*tasks)
        finally:
            for w in watchers:
                await w.close()
        return ready, events, seen

    ready, events, seen = run(go())
    for s in seen:
        assert s == [ready] + events


def test_watcher_sees_successive_streams(srv):
    """A watcher open all evening sees each new publisher's stream."""
    rate, chunks = pcm16_chunks(CLIP2)

    async def go():
        async with connect(f"{srv.ws_url}/v1/watch?room=evening", max_queue=None) as w:
            await recv_json(w)
            task = asyncio.ensure_future(collect_until_end(w, n_ends=2))
            for _ in range(2):
                await publish(f"{srv.ws_url}/v1/stream?room=evening", {"type": "hello", "sample_rate": rate}, chunks)
            return await task

    seen = run(go())
    assert [e["type"] for e in seen].count("ready") == 2
    assert len(visemes(seen)) == 2 * len(expected_frames(CLIP2))


def test_new_hello_after_end_starts_a_new_stream(srv):
    """After end, the same connection may send a new hello and stream again from frame 0."""
    rate, chunks = pcm16_chunks(CLIP2)

    async def go():
        async with connect(f"{srv.ws_url}/v1/stream?room=again", max_queue=None) as ws:
            out = []
            for _ in range(2):
                await ws.send(json.dumps({"type": "hello", "sample_rate": rate}))
                assert (await recv_json(ws))["type"] == "ready"
                for c in chunks:
                    await ws.send(c)
                await ws.send('{"type": "end"}')
                out.append(await collect_until_end(ws))
            return out

    a, b = run(go())
    assert visemes(a) == visemes(b) and visemes(a)[0]["frame"] == 0


def test_python_client_streams_a_file(srv):
    """The Python client streams a file and gets the export's frames, with latencies measured."""
    from server.client import stream_file
    result = run(stream_file(srv.ws_url, "pyclient", CLIP, realtime=False))
    assert [as_export_entry(e) for e in result.frames] == expected_frames()
    assert result.end["frames"] == len(result.frames)


def test_python_client_realtime_latency(srv):
    """Paced in real time, visemes arrive within the lookahead plus a margin (the benchmark measures the target)."""
    from server.client import stream_file
    result = run(stream_file(srv.ws_url, "paced", CLIP, realtime=True))
    lat = result.latencies_ms()
    assert len(lat) > 20
    # Generous: the machine is shared; benchmarks/bench_latency.py holds the 150 ms target.
    assert np.median(lat) <= result.ready["lookahead_ms"] + 100, lat


def test_cli_stream_file(srv):
    """`stream --file` prints the events as JSON lines and exits 0."""
    out = subprocess.run([sys.executable, "-m", "server", "stream", "--room", "cli", "--file", str(CLIP2),
                          "--url", srv.http_url, "--json", "--fast"], capture_output=True, text=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    events = [json.loads(line) for line in out.stdout.splitlines() if line.strip()]
    assert events[-1]["type"] == "end"
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames(CLIP2)


def test_cli_stream_raw_stdin(srv):
    """`stream --file - --raw-rate` streams raw PCM from a pipe (a TTS engine) as it arrives."""
    from live2d_sync.engine.lipsync import track_samples
    x, rate = sf.read(str(CLIP2), dtype="int16")
    out = subprocess.run([sys.executable, "-m", "server", "stream", "--room", "pipe", "--file", "-",
                          "--raw-rate", str(rate), "--url", srv.http_url, "--json"], input=x.astype("<i2").tobytes(),
                         capture_output=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    events = [json.loads(line) for line in out.stdout.decode().splitlines() if line.strip()]
    want = [f.to_dict() for f in track_samples(x.astype(np.float32) / 32768, rate).frames]
    assert [as_export_entry(e) for e in visemes(events)] == want


def test_cli_stream_wav_on_stdin(srv):
    """`stream --file -` also takes a whole WAV file on stdin."""
    out = subprocess.run([sys.executable, "-m", "server", "stream", "--room", "pipewav", "--file", "-", "--fast",
                          "--url", srv.http_url, "--json"], input=CLIP2.read_bytes(), capture_output=True,
                         timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr
    events = [json.loads(line) for line in out.stdout.decode().splitlines() if line.strip()]
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames(CLIP2)


def test_cli_stream_reports_refusal(srv):
    """`stream` against a bad room exits 1 with the server's error."""
    out = subprocess.run([sys.executable, "-m", "server", "stream", "--room", "../x", "--file", str(CLIP2),
                          "--url", srv.http_url, "--fast"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 1 and "bad_room" in out.stderr


def test_cli_stream_names_a_missing_or_unreadable_file(srv, tmp_path):
    """`stream --file` with a file that is not there or not audio says so, naming the file (it
    used to report a missing file as a failure to connect to the server)."""
    notes = tmp_path / "notes.wav"
    notes.write_text("not audio\n" * 50)
    for path, msg in [(tmp_path / "nope.wav", "nope.wav: no such file"), (notes, "notes.wav: not readable audio")]:
        out = subprocess.run([sys.executable, "-m", "server", "stream", "--room", "files", "--file", str(path),
                              "--url", srv.http_url, "--fast"], capture_output=True, text=True, timeout=120, cwd=ROOT)
        assert out.returncode == 1 and msg in out.stderr and "connect" not in out.stderr, out.stderr


@pytest.mark.parametrize("fmt", ["json", "tsv", "xml", "dat", "frames"])
def test_export_endpoint_formats(srv, fmt):
    """POST /v1/export returns what `export` writes for the same file, in each format."""
    from live2d_sync.engine.formats import format_track
    from live2d_sync.engine.lipsync import track_file
    status, headers, body = http(srv, f"/v1/export?format={fmt}", CLIP.read_bytes(), method="POST")
    assert status == 200, body
    track = track_file(CLIP)
    track.sound_file = ""
    assert body.decode() == format_track(track, fmt)


def test_export_multipart(srv):
    """A multipart form upload with a 'file' field works like a raw body."""
    boundary = "xBOUNDARYx"
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"file\"; filename=\"s.wav\"\r\n"
            f"Content-Type: audio/wav\r\n\r\n").encode() + CLIP.read_bytes() + f"\r\n--{boundary}--\r\n".encode()
    status, _, out = http(srv, "/v1/export?format=frames&mouth_set=preston-blair", body,
                          {"Content-Type": f"multipart/form-data; boundary={boundary}"}, "POST")
    assert status == 200
    frames = json.loads(out)["frames"]
    assert frames == expected_frames(mouth_set="preston-blair")


@pytest.mark.parametrize("query,body,code,status", [
    ("format=json", b"", "bad_audio", 400),
    ("format=json", b"this is not audio at all" * 10, "bad_audio", 400),
    ("format=mp4", b"x", "bad_format", 400),
    ("mouth_set=klingon", b"x", "unsupported_mouth_set", 400),
    ("fps=abc", b"x", "unsupported_fps", 400),
])
def test_export_errors(srv, query, body, code, status):
    """Bad uploads and parameters get a JSON error naming the problem."""
    got, _, out = http(srv, f"/v1/export?{query}", body, method="POST")
    assert got == status
    err = json.loads(out)
    assert err["type"] == "error" and err["code"] == code and err["message"]
    assert err["message"].count("upload") <= 1


def test_pages_and_static(srv):
    """The mic, OBS and index pages and their scripts are served; other paths are not."""
    for path, kind in [("/", "text/html"), ("/mic?room=a", "text/html"), ("/obs?room=a", "text/html"),
                       ("/static/viewer.js", "javascript"), ("/static/capture-worklet.js", "javascript")]:
        status, headers, body = http(srv, path)
        assert status == 200 and kind in headers["Content-Type"], path
    for path in ["/static/..%2fapp.py", "/static/app.py", "/static/.hidden.js", "/mic?room=../../etc"]:
        status, _, _ = http(srv, path)
        assert status in (400, 404), path


def test_obs_page_is_transparent_and_scrollless():
    """The OBS page declares a transparent background and hides overflow."""
    html = (ROOT / "server" / "static" / "obs.html").read_text()
    assert "background: transparent" in html and "overflow: hidden" in html


def test_info(srv):
    """/v1/info lists the protocol, formats, characters and the lookahead."""
    status, _, body = http(srv, "/v1/info")
    info = json.loads(body)
    assert status == 200 and info["protocol"] == 1 and info["lookahead_ms"] > 0
    assert info["default_character"] in info["characters"]


def test_stats_and_character(srv):
    """/v1/stats reports the engine and memory; /v1/characters/NAME the character's size."""
    status, _, body = http(srv, "/v1/stats")
    st = json.loads(body)
    assert status == 200 and st["engine"]["backend"] == "thread" and st["rss_bytes"] > 0
    status, _, body = http(srv, "/v1/info")
    name = json.loads(body)["default_character"]
    status, _, body = http(srv, f"/v1/characters/{name}")
    ch = json.loads(body)
    assert status == 200 and ch["name"] == name and ch["width"] > 0
    status, _, body = http(srv, "/v1/characters/nobody-here")
    assert status == 404 and json.loads(body)["code"] == "unknown_character"


# --- OBS frames -------------------------------------------------------------------------------

async def obs_session(url, until_end=True, max_msgs=5000):
    """Read an OBS socket: (stage message, {state id: png}, [frame messages])."""
    import struct
    sprites, frames = {}, []
    async with connect(url, max_size=None, max_queue=None) as ws:
        stage = await recv_json(ws)
        for _ in range(max_msgs):
            msg = await asyncio.wait_for(ws.recv(), TIMEOUT_S)
            if isinstance(msg, bytes):
                sid = struct.unpack("<I", msg[:4])[0]
                assert sid not in sprites, "a state's PNG is sent once per viewer"
                sprites[sid] = msg[4:]
                continue
            m = json.loads(msg)
            assert m["type"] == "frame", m
            assert m["state"] in sprites, "a state's PNG comes before its first frame"
            frames.append(m)
            if until_end and m.get("event") == "end":
                break
    return stage, sprites, frames


def test_obs_frames_follow_the_stream(srv):
    """An OBS socket gets the character's size, a PNG with alpha per state, and a frame per viseme."""
    import cv2
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        obs = asyncio.ensure_future(obs_session(f"{srv.ws_url}/v1/obs?room=obs1"))
        await asyncio.sleep(0.3)
        _, events = await publish(f"{srv.ws_url}/v1/stream?room=obs1", {"type": "hello", "sample_rate": rate},
                                  chunks, paced_s=0.02)
        return events, await obs

    events, (stage, sprites, frames) = run(go())
    assert stage["type"] == "stage" and stage["width"] > 0 and stage["height"] > 0
    streamed = [f for f in frames if "frame" in f]
    assert [f["frame"] for f in streamed] == [e["frame"] for e in visemes(events)]
    assert len({f["state"] for f in streamed}) >= 2, "the mouth changes over the clip"
    for png in sprites.values():
        img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
        assert img.shape == (stage["height"], stage["width"], 4)
        assert img[0, 0, 3] == 0 and img[..., 3].max() == 255, "transparent around an opaque character"
    # Equal mouths get equal pictures; different pictures are different states.
    assert len(set(sprites.values())) == len(sprites)


def test_obs_unpaced_stream_drops_but_keeps_order(srv):
    """Frames faster than real time may be dropped for OBS, never reordered, and the end arrives."""
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        obs = asyncio.ensure_future(obs_session(f"{srv.ws_url}/v1/obs?room=fast"))
        await asyncio.sleep(0.3)
        await publish(f"{srv.ws_url}/v1/stream?room=fast", {"type": "hello", "sample_rate": rate}, chunks)
        return await obs
    _, _, frames = run(go())
    numbers = [f["frame"] for f in frames if "frame" in f]
    assert numbers == sorted(numbers) and frames[-1].get("event") == "end"


def test_obs_encodes_each_state_once_for_all_viewers(srv):
    """Twenty viewers of a room cost one encode per distinct state, not one per viewer."""
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        viewers = [asyncio.ensure_future(obs_session(f"{srv.ws_url}/v1/obs?room=many")) for _ in range(20)]
        await asyncio.sleep(0.5)
        await publish(f"{srv.ws_url}/v1/stream?room=many", {"type": "hello", "sample_rate": rate}, chunks,
                      paced_s=0.02)
        return await asyncio.gather(*viewers)

    results = run(go())
    encodes, states = srv.call(lambda s: ({n: a.encodes for n, a in s.arts.items()},
                                          {n: len(a.sprites) for n, a in s.arts.items()}))
    assert encodes == states, "one encode per distinct state"
    seen = [frozenset(sprites) for _, sprites, _ in results]
    assert len(set(seen)) == 1, "every viewer got the same states"
    for _, sprites, frames in results:
        assert len(frames) >= 40 and frames[-1].get("event") == "end"


def test_obs_unknown_character(srv):
    """An unknown character is an unknown_character error naming it."""
    async def go():
        async with connect(f"{srv.ws_url}/v1/obs?room=x&character=nobody-here") as ws:
            ev = await recv_json(ws)
            await asyncio.wait_for(ws.wait_closed(), TIMEOUT_S)
            return ev, ws.close_code
    ev, code = run(go())
    assert ev["code"] == "unknown_character" and "nobody-here" in ev["message"] and code == 1008


def test_obs_idle_shows_the_character(srv):
    """An OBS viewer of an empty room gets the resting character at once."""
    async def go():
        async with connect(f"{srv.ws_url}/v1/obs?room=idle", max_size=None) as ws:
            stage = await recv_json(ws)
            first = await asyncio.wait_for(ws.recv(), TIMEOUT_S)
            second = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT_S))
            return stage, first, second
    stage, first, second = run(go())
    assert isinstance(first, bytes) and first[4:12] == b"\x89PNG\r\n\x1a\n"
    assert second["type"] == "frame" and second["mouth"] == "Neutral"


# --- the serve command --------------------------------------------------------------------------

def test_serve_command_prints_urls_and_serves():
    """`serve --port 0` prints the mic and OBS URLs, serves them, and stops on SIGTERM."""
    import re
    import signal
    proc = subprocess.Popen([sys.executable, "-m", "server", "serve", "--port", "0", "--room", "demo"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("Ctrl-C" in l for l in lines):
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
        text = "".join(lines)
        assert "/mic?room=demo" in text and "/obs?room=demo" in text, text + proc.stderr.read()
        base = re.search(r"(http://127\.0\.0\.1:\d+)", text).group(1)
        status, _, _ = http(base, "/mic?room=demo")
        assert status == 200
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 0


def test_serve_refuses_public_address_without_token():
    """`serve --host 0.0.0.0` without a token exits 2 and says why."""
    out = subprocess.run([sys.executable, "-m", "server", "serve", "--host", "0.0.0.0", "--port", "0"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT,
                         env={k: v for k, v in os.environ.items() if k != "LIVE2D_SYNC_TOKEN"})
    assert out.returncode == 2 and "--token" in out.stderr


def test_a_longer_round_period_gives_the_same_frames():
    """`serve --round-ms 80` (fewer, longer engine rounds: less CPU per stream, more wait)
    changes when frames are made, not which: concurrent streams still get the export's frames."""
    rate, chunks = pcm16_chunks(CLIP)
    with ServerThread(ServerConfig(port=0, round_ms=80)) as s:
        async def go():
            return await asyncio.gather(*(publish(f"{s.ws_url}/v1/stream?room=slow{i}", {"type": "hello",
                                                  "sample_rate": rate}, chunks) for i in range(3)))
        want = expected_frames()
        for _, events in run(go()):
            assert [as_export_entry(e) for e in visemes(events)] == want
        assert json.loads(http(s, "/v1/stats")[2])["engine"]["round_period_ms"] == 80


def test_serve_refuses_a_round_period_out_of_range():
    with pytest.raises(ValueError, match="--round-ms 500"):
        ServerConfig(round_ms=500).check()
    out = subprocess.run([sys.executable, "-m", "server", "serve", "--port", "0", "--round-ms", "-1"],
                         capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "--round-ms -1 is outside 0..250 ms" in out.stderr


def test_serve_refuses_an_engine_fill_it_cannot_use():
    with pytest.raises(ValueError, match="--engine-fill 0"):
        ServerConfig(engine="process", engine_fill_streams=0).check()
    out = subprocess.run([sys.executable, "-m", "server", "serve", "--port", "0", "--engine", "thread",
                          "--engine-fill", "4"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "--engine-fill needs --engine process" in out.stderr
    with pytest.raises(ValueError, match="--engine-inline -1"):
        ServerConfig(engine="process", engine_inline_streams=-1).check()
    out = subprocess.run([sys.executable, "-m", "server", "serve", "--port", "0", "--engine", "thread",
                          "--engine-inline", "4"], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert out.returncode == 2 and "--engine-inline needs --engine process" in out.stderr


# --- the engine in a child process -------------------------------------------------------------

@pytest.fixture(scope="module")
def srv_process():
    with ServerThread(ServerConfig(port=0, engine="process")) as s:
        yield s


def test_process_engine_frames_equal_export(srv_process):
    """With the engine in a child process, concurrent streams still get exactly the export's frames."""
    rate, chunks = pcm16_chunks(CLIP)
    hello = {"type": "hello", "sample_rate": rate}

    async def go():
        return await asyncio.gather(*(publish(f"{srv_process.ws_url}/v1/stream?room=proc{i}", hello, chunks)
                                      for i in range(4)))
    want = expected_frames()
    for _, events in run(go()):
        assert [as_export_entry(e) for e in visemes(events)] == want
    stats = json.loads(http(srv_process, "/v1/stats")[2])
    assert stats["engine"]["backend"] == "process"


@pytest.mark.parametrize("fill, spread", [(1, [2, 2]), (3, [3, 1])])
def test_engine_processes_share_the_streams_and_each_gets_the_export_frames(fill, spread):
    """With two engine processes, both load the model at start-up, concurrent streams fill the
    first process up to its share before the second takes any, and every stream still gets
    exactly the export's frames."""
    rate, chunks = pcm16_chunks(CLIP)
    with ServerThread(ServerConfig(port=0, engine="process", engine_processes=2, engine_fill_streams=fill,
                                   engine_inline_streams=0)) as s:
        children = s.server.worker.backend._children
        assert all(c.proc is not None and c.proc.is_alive() for c in children)  # warmed before accepting

        async def go():
            return await asyncio.gather(*(publish(f"{s.ws_url}/v1/stream?room=pp{i}", {"type": "hello",
                                                  "sample_rate": rate}, chunks, paced_s=0.01) for i in range(4)))
        want = expected_frames()
        held = []

        def spy(srv):
            held.append([len(c.streams) for c in srv.worker.backend._children])
        results = []

        async def watch_spread():
            task = asyncio.ensure_future(go())
            for _ in range(100):     # until all four are placed (a busy machine connects slowly)
                await asyncio.sleep(0.05)
                s.call(spy)
                if sum(held[-1]) == 4:
                    break
            results.extend(await task)
        run(watch_spread())
        for _, events in results:
            assert [as_export_entry(e) for e in visemes(events)] == want
        assert held[-1] == spread
        assert json.loads(http(s, "/v1/stats")[2])["engine"]["processes"] == 2


def test_the_start_up_probes_are_let_go_before_any_stream_arrives():
    """The streams that load the model in each engine process at start-up are dropped at once,
    not with the first stream's audio, so they never count toward a process's share."""
    with ServerThread(ServerConfig(port=0, engine="process", engine_processes=2, engine_fill_streams=3)) as s:
        held = None
        for _ in range(100):
            held = s.call(lambda srv: [len(c.streams) for c in srv.worker.backend._children])
            if held == [0, 0]:
                break
            time.sleep(0.02)
        assert held == [0, 0]


def test_a_dead_engine_process_loses_only_its_own_streams():
    """An engine process killed mid-stream fails the streams it held, with an error naming
    what happened; the other process's streams go on to the export's frames, and a new stream
    afterwards works."""
    import signal
    rate, chunks = pcm16_chunks(CLIP)
    with ServerThread(ServerConfig(port=0, engine="process", engine_processes=2, engine_fill_streams=1,
                                   engine_inline_streams=0)) as s:
        backend = s.server.worker.backend

        async def publish_through(room):
            """Publish, reading events as they come, until end, an error or the server closes."""
            from websockets.exceptions import ConnectionClosed
            async with connect(f"{s.ws_url}/v1/stream?room={room}", max_size=None) as ws:
                await ws.send(json.dumps({"type": "hello", "sample_rate": rate}))
                assert (await recv_json(ws))["type"] == "ready"
                events = []

                async def reader():
                    try:
                        async for m in ws:
                            events.append(json.loads(m))
                            if events[-1]["type"] in ("end", "error"):
                                return
                    except ConnectionClosed:
                        pass
                task = asyncio.ensure_future(reader())
                try:
                    for c in chunks:
                        await asyncio.sleep(0.01)
                        await ws.send(c)
                    await ws.send(json.dumps({"type": "end"}))
                except ConnectionClosed:
                    pass
                await asyncio.wait_for(task, 60)
                return events

        async def go():
            tasks = [asyncio.ensure_future(publish_through(f"dead{i}")) for i in range(2)]
            await asyncio.sleep(1.0)
            victim = next(c for c in backend._children if c.streams)
            os.kill(victim.proc.pid, signal.SIGKILL)
            return await asyncio.gather(*tasks)
        outs = run(go())
        ends = [events[-1] for events in outs]
        failed = [e for e in ends if e["type"] == "error"]
        ok = [events for events, e in zip(outs, ends) if e["type"] == "end"]
        assert len(failed) == 1 and failed[0]["code"] == "internal_error" and "engine process died" in failed[0]["message"]
        assert len(ok) == 1 and [as_export_entry(e) for e in visemes(ok[0])] == expected_frames()
        _, events = run(publish(f"{s.ws_url}/v1/stream?room=after", {"type": "hello", "sample_rate": rate}, chunks))
        assert [as_export_entry(e) for e in visemes(events)] == expected_frames()


def test_the_first_streams_run_on_the_loop_and_move_to_the_engine_processes_past_its_share():
    """With the process engine, the first streams run on the event loop (no engine process holds
    them); the stream that takes the count past that share sends them to the engine processes
    mid-stream, and every stream, moved or not, gets exactly the export's frames."""
    rate, chunks = pcm16_chunks(CLIP)
    hello = {"type": "hello", "sample_rate": rate}
    with ServerThread(ServerConfig(port=0, engine="process", engine_processes=2, engine_inline_streams=2)) as s:
        def placed(srv):
            b = srv.worker.backend
            return len(b._on_loop), [len(c.streams) for c in b._children]
        seen = []

        async def go():
            # Paced at real time: the clip's 1.9 s leave the move well inside both streams.
            first = [asyncio.ensure_future(publish(f"{s.ws_url}/v1/stream?room=loop{i}", hello, chunks, paced_s=0.02))
                     for i in range(2)]
            for _ in range(200):
                await asyncio.sleep(0.02)
                seen.append(s.call(placed))
                if seen[-1] == (2, [0, 0]):
                    break
            await asyncio.sleep(0.2)
            third = asyncio.ensure_future(publish(f"{s.ws_url}/v1/stream?room=loop2", hello, chunks, paced_s=0.02))
            await asyncio.sleep(0.3)
            seen.append(s.call(placed))
            return await asyncio.gather(*first, third)
        outs = run(go())
        assert (2, [0, 0]) in seen
        assert seen[-1][0] == 0 and sum(seen[-1][1]) == 3
        want = expected_frames()
        for _, events in outs:
            assert [as_export_entry(e) for e in visemes(events)] == want
        engine = json.loads(http(s, "/v1/stats")[2])["engine"]
        assert engine["streams_moved"] == 2 and engine["streams_on_loop"] == 0


def test_a_stream_the_server_resamples_runs_in_an_engine_process():
    """A stream not at the model's rate (its resampler's state cannot move) never runs on the
    event loop, so it cannot keep a heavy load there."""
    import soxr
    x, rate = sf.read(str(CLIP), dtype="float32")
    y = (np.clip(soxr.resample(x, rate, 48000), -1, 1) * 32767).astype("<i2")
    chunks = [y[i:i + 960].tobytes() for i in range(0, len(y), 960)]
    with ServerThread(ServerConfig(port=0, engine="process", engine_inline_streams=4)) as s:
        held = []

        async def go():
            async with connect(f"{s.ws_url}/v1/stream?room=r48") as ws:
                await ws.send(json.dumps({"type": "hello", "sample_rate": 48000}))
                assert (await recv_json(ws))["type"] == "ready"
                for c in chunks[:20]:
                    await ws.send(c)
                held.append(s.call(lambda srv: (len(srv.worker.backend._on_loop),
                                                [len(c.streams) for c in srv.worker.backend._children])))
        run(go())
        assert held == [(0, [1])]


def test_process_engine_refusal_and_disconnect(srv_process):
    """The child process reports the engine's refusals, and a vanished stream does not disturb the next."""
    rate, chunks = pcm16_chunks(CLIP)

    async def go():
        async with connect(f"{srv_process.ws_url}/v1/stream?room=pfps") as ws:
            await ws.send(json.dumps({"type": "hello", "sample_rate": rate, "fps": 25}))
            refused = await recv_json(ws)
        ws = await connect(f"{srv_process.ws_url}/v1/stream?room=pgone")
        await ws.send(json.dumps({"type": "hello", "sample_rate": rate}))
        await recv_json(ws)
        for c in chunks[:30]:
            await ws.send(c)
        ws.transport.abort()
        _, events = await publish(f"{srv_process.ws_url}/v1/stream?room=pgone", {"type": "hello", "sample_rate": rate},
                                  chunks)
        return refused, events
    refused, events = run(go())
    assert refused["code"] == "unsupported_fps"
    assert [as_export_entry(e) for e in visemes(events)] == expected_frames()


def test_concurrent_streams_batched_exactly(srv, monkeypatch):
    """Streams pushed together in one engine round (batched LSTM steps, and a dozen of them on
    arrays of every stream: the array stages, or a bank of steady streams) each get exactly
    their export frames."""
    from live2d_sync.engine import lipsync
    rate, chunks = pcm16_chunks(CLIP)
    rate2, chunks2 = pcm16_chunks(CLIP2)
    together = []
    real, real_bank = lipsync._finish_many, lipsync._Bank._back
    monkeypatch.setattr(lipsync, "_finish_many", lambda s, p: together.append(len(s)) or real(s, p))
    monkeypatch.setattr(lipsync._Bank, "_back", lambda self, x: together.append(len(x)) or real_bank(self, x))

    async def go():
        return await asyncio.gather(*(publish(f"{srv.ws_url}/v1/stream?room=batch{i}",
                                              {"type": "hello", "sample_rate": rate if i % 2 else rate2},
                                              chunks if i % 2 else chunks2, paced_s=0.005) for i in range(12)))
    results = run(go())
    assert together and max(together) >= 8
    want = {True: expected_frames(), False: expected_frames(CLIP2)}
    for i, (_, events) in enumerate(results):
        assert [as_export_entry(e) for e in visemes(events)] == want[bool(i % 2)]
    engine = json.loads(http(srv, "/v1/stats")[2])["engine"]
    assert engine["batched"] and engine["round_size_max"] > 1


class _FakeMicrophone:
    """A stand-in for the sounddevice module: an input device that 'hears' a WAV file.

    The machine has no sound card, so PortAudio cannot be exercised here; this drives the
    client's real capture path (callback thread -> queue -> websocket) with known samples.
    """

    class PortAudioError(Exception):
        pass

    def __init__(self, path, on_done):
        self.samples, self.rate = sf.read(str(path), dtype="int16")
        self.on_done = on_done

    def query_devices(self, device=None, kind=None):
        return {"name": "fake mic", "default_samplerate": float(self.rate), "max_input_channels": 1}

    def check_input_settings(self, device=None, channels=1, dtype="int16", samplerate=None):
        if samplerate != self.rate:
            raise self.PortAudioError(f"{samplerate} Hz not supported")

    def InputStream(self, samplerate, channels, dtype, blocksize, latency, device, callback):  # noqa: N802
        import contextlib
        import threading

        mic = self

        @contextlib.contextmanager
        def stream():
            def run():
                for i in range(0, len(mic.samples), blocksize):
                    callback(mic.samples[i:i + blocksize].reshape(-1, 1), blocksize, None, None)
                    time.sleep(0.002)
                time.sleep(0.3)  # let the last blocks reach the queue before stopping
                mic.on_done()
            t = threading.Thread(target=run, daemon=True)
            t.start()
            yield
            t.join(5)
        return stream()


def test_python_client_streams_the_microphone(srv, monkeypatch):
    """`stream` from a microphone sends what the device captures and gets the export's frames."""
    from server.client import stream_mic

    async def go():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        fake = _FakeMicrophone(CLIP, lambda: loop.call_soon_threadsafe(stop.set))
        monkeypatch.setitem(sys.modules, "sounddevice", fake)
        return await stream_mic(srv.ws_url, "mic", stop=stop)

    result = run(go())
    assert result.ready["sample_rate"] == 16000
    assert [as_export_entry(e) for e in result.frames] == expected_frames()


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="counts threads in /proc")
def test_python_m_server_keeps_blas_to_one_thread():
    """`python -m server serve` limits BLAS to one thread, as `live2d-sync serve` does: an idle
    OpenBLAS worker spins, and it took a whole core of a two-core server."""
    from server.testing import _free_port

    def threads(**env_extra) -> int:
        env = {k: v for k, v in os.environ.items() if k not in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")}
        env.update(env_extra)
        port = _free_port()
        proc = subprocess.Popen([sys.executable, "-m", "server", "serve", "--port", str(port)], env=env,
                                stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                cwd=Path(__file__).resolve().parents[1])
        try:
            for line in proc.stdout:
                if "Ctrl-C" in line:
                    break
            return len(os.listdir(f"/proc/{proc.pid}/task"))
        finally:
            proc.terminate()
            proc.wait(30)

    assert threads() == threads(OPENBLAS_NUM_THREADS="1") < threads(OPENBLAS_NUM_THREADS="2")


def test_serve_refuses_a_character_that_does_not_exist():
    """`serve --character` with a name that cannot load stops at once with the names there are,
    instead of serving an OBS page that would show nothing."""
    r = subprocess.run([sys.executable, "-m", "server", "serve", "--port", "0", "--character", "mochii"],
                       capture_output=True, text=True, timeout=60, cwd=Path(__file__).resolve().parents[1])
    assert r.returncode == 2 and "mochii" in r.stderr and "mochi" in r.stderr.replace("mochii", "")
    assert "serving on" not in r.stdout


def test_rounds_keep_their_period_when_the_worker_wakes_late():
    """The engine's rounds stay on a 40 ms grid however late each wake-up is, so a stream's
    20 ms messages go two to a round (rounds that drifted to 41 ms gave one push in 20 three
    messages); a round a period late or more, or one of few streams, starts a new grid."""
    from server.engine import RoundClock
    clock = RoundClock(0.040, full_streams=16)
    assert clock.due() is None                        # the first round starts at once
    t, starts = 10.0, []
    for k in range(100):
        starts.append(t)
        clock.started(t, 40)
        t = clock.due() + 0.0005 + 0.0015 * (k % 3)   # woken 0.5-3.5 ms late
    assert starts[-1] - starts[0] < 99 * 0.040 + 0.004
    assert all(abs(b - a - 0.040) < 0.004 for a, b in zip(starts, starts[1:]))
    due = clock.due()
    clock.started(due + 0.5, 40)                      # after a pause: a new grid from there
    assert clock.due() == pytest.approx(due + 0.540)
    clock.started(clock.due() + 0.001, 4)             # 4 streams wait a quarter of the period
    assert clock.due() == pytest.approx(due + 0.550)
    clock.started(clock.due(), 0)                     # a round of new streams only: none waits
    assert clock.due() is None


def test_a_round_takes_16_bit_audio_in_whole_samples_up_to_its_limit():
    """A stream's waiting 16-bit blocks are joined for its round and cut at the round's limit on
    a sample boundary, the rest waiting for the next round, as float32 blocks are."""
    from server.engine import StreamJob, samples_in
    pcm = np.arange(960, dtype="<i2").tobytes()
    for blocks in ([pcm[:640], pcm[640:1280], pcm[1280:]], [np.arange(320, dtype=np.float32)] * 3):
        job = StreamJob(None, lambda frames: None, max_round_samples=500)
        for b in blocks:
            job.pending.append(b)
            job.fed_s.append(0.0)
            job.pending_samples += samples_in(b)
        first, second = job.take(), job.take()
        assert samples_in(first) == 500 and samples_in(second) == 460 and job.take() is None
        assert job.pending_samples == 0
        if type(first) is bytes:
            assert first + second == pcm


def test_a_message_at_the_rounds_edge_waits_for_the_next_round():
    """A stream whose third 20 ms message arrives just before its round (its messages at the
    rounds' edge) pushes 40 ms and keeps that message for the next round, so its pushes keep
    the round's size; an older message, a flush or a round of less audio than that takes all."""
    from server.engine import HOLD_S, StreamJob, samples_in
    block = np.zeros(320, "<i2").tobytes()

    def job_with(arrived):
        job = StreamJob(None, lambda frames: None, max_round_samples=4000)
        for t in arrived:
            job.pending.append(block)
            job.fed_s.append(t)
            job.pending_samples += 320
        return job

    now = 100.0
    job = job_with([now - 0.041, now - 0.021, now - 0.001])
    assert samples_in(job.take(now, round_samples=640)) == 640 and job.pending_samples == 320
    assert list(job.fed_s) == [now - 0.001]
    assert samples_in(job_with([now - 0.041, now - 0.021, now - 2 * HOLD_S]).take(now, 640)) == 960
    assert samples_in(job_with([now - 0.041, now - 0.021, now - 0.001]).take(now, 0)) == 960   # a flush
    assert samples_in(job_with([now - 0.021, now - 0.001]).take(now, 640)) == 640


def test_a_stream_read_in_batches_holds_one_block_until_it_is_on_time_again():
    """Read once per round (RoundLoop), every block is just read: a stream that brought a round
    and a block keeps the block for the next round, and stays a block behind while its reads
    vary (a stream at the round's edge); after CATCH_UP_ROUNDS reads of exactly a round's
    audio it pushes everything it has, once, and is on time again."""
    from server.engine import CATCH_UP_ROUNDS, StreamJob, samples_in
    block = np.zeros(320, "<i2").tobytes()
    job = StreamJob(None, lambda frames: None, max_round_samples=4000)
    now, period = 100.0, 0.040

    def read(n):
        for _ in range(n):
            job.pending.append(block)
            job.fed_s.append(now - 0.0005)
            job.pending_samples += 320

    read(2)
    assert samples_in(job.take(now, 640, period)) == 640 and not job.pending   # on time: all of it
    now += period
    read(3)
    assert samples_in(job.take(now, 640, period)) == 640 and job.pending_samples == 320
    now += period
    read(1)                                           # the edge's other side: still two to push
    assert samples_in(job.take(now, 640, period)) == 640 and not job.pending
    now += period
    read(3)
    pushes = [samples_in(job.take(now, 640, period))]
    for _ in range(CATCH_UP_ROUNDS):
        now += period
        read(2)
        pushes.append(samples_in(job.take(now, 640, period)))
    assert pushes == [640] * CATCH_UP_ROUNDS + [960] and not job.pending
    now += period
    read(2)
    assert samples_in(job.take(now, 640, period)) == 640 and not job.pending


def test_many_streams_read_once_per_round_get_their_export_frames(srv):
    """With enough streams for full-period rounds the server reads the publishers' audio once
    per round (the rounds say so in /v1/stats), and every stream still gets exactly its export
    frames."""
    rate, chunks = pcm16_chunks(CLIP)
    rate2, chunks2 = pcm16_chunks(CLIP2)
    n = 20

    async def go():
        return await asyncio.gather(*(publish(f"{srv.ws_url}/v1/stream?room=batched{i}",
                                              {"type": "hello", "sample_rate": rate if i % 2 else rate2},
                                              chunks if i % 2 else chunks2, paced_s=0.02) for i in range(n)))
    before = json.loads(http(srv, "/v1/stats")[2])["engine"]["rounds_read_batched"]
    results = run(go(), timeout_s=180)
    want = {True: expected_frames(), False: expected_frames(CLIP2)}
    for i, (_, events) in enumerate(results):
        assert [as_export_entry(e) for e in visemes(events)] == want[bool(i % 2)]
    assert json.loads(http(srv, "/v1/stats")[2])["engine"]["rounds_read_batched"] > before + 20


def test_the_loops_link_to_an_engine_process_reads_its_answers_in_order_however_they_arrive():
    """Answers framed as multiprocessing frames them, arriving a byte at a time or two in one
    read, resolve the requests in order; a closed socket fails what is still waiting."""
    import pickle
    from multiprocessing.connection import Connection

    from server.engine import _Link

    class Transport:
        def __init__(self):
            self.sent = b""

        def write(self, data):
            self.sent += data

        def is_closing(self):
            return False

    async def go():
        link = _Link()
        link.connection_made(Transport())
        first, second, third = link.request(("new", 1)), link.request(("round", [], [])), link.request(("x",))
        # What the engine process reads: the same frames its Connection.recv() takes.
        a, b = __import__("socket").socketpair()
        a.sendall(link.transport.sent)
        got = [Connection(os.dup(b.fileno())).recv() for _ in range(3)]
        assert got == [("new", 1), ("round", [], []), ("x",)]
        frames = b"".join(len(p).to_bytes(4, "big", signed=True) + p
                          for p in (pickle.dumps((72.5, None)), pickle.dumps([(None, None)] * 3)))
        for i in range(len(frames)):
            link.data_received(frames[i:i + 1])
        assert await first == (72.5, None) and await second == [(None, None)] * 3 and not third.done()
        link.connection_lost(None)
        with pytest.raises(EOFError):
            await third
        a.close()
        b.close()
    asyncio.run(go())
