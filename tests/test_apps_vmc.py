"""`live2d-sync vmc` received by python-osc's own OSC server: names, ranges, rate, Apply after
every tick, closures, from a file and from a room of a real server."""
from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest

from live2d_sync.apps.follow import Mouth, Script, drive, follow_room
from live2d_sync.apps.vmc import VMCSender, config_for, rig_of
from live2d_sync.engine.rigs import rig_names
from live2d_sync.engine.visemes import CANONICAL

CLIP = "tests/data/real/LJ001-0002.wav"


class Receiver:
    """A real OSC parser (python-osc's server) on a free port; ticks split at each Apply."""

    def __init__(self):
        from pythonosc.dispatcher import Dispatcher
        from pythonosc.osc_server import ThreadingOSCUDPServer
        self.ticks: list[tuple[float, dict]] = []
        self.current: dict = {}
        self.orphans = 0
        self.lock = threading.Lock()
        d = Dispatcher()
        d.map("/VMC/Ext/Blend/Val", self._val)
        d.map("/VMC/Ext/Blend/Apply", self._apply)
        d.set_default_handler(self._other)
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), d)
        self.port = self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def _val(self, address, name, value):
        with self.lock:
            assert isinstance(name, str) and isinstance(value, float)
            self.current[name] = value

    def _apply(self, address, *args):
        with self.lock:
            self.ticks.append((time.perf_counter(), self.current))
            self.current = {}

    def _other(self, address, *args):
        self.orphans += 1

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.server.shutdown()
        self.server.server_close()

    def series(self, name):
        return np.array([v[name] for _, v in self.ticks if name in v])

    def rate_hz(self, skip_s=0.2):
        t = np.array([t for t, _ in self.ticks])
        t = t[t > t[0] + skip_s]
        return (len(t) - 1) / (t[-1] - t[0])


def run_cli(*args) -> int:
    from live2d_sync.cli import main
    return main(list(args))


@pytest.mark.parametrize("names,expected", [("vrm0", ["A", "I", "U", "E", "O"]),
                                            ("vrm1", ["aa", "ih", "ou", "ee", "oh"]),
                                            ("arkit", rig_names("arkit"))])
def test_a_file_sends_every_shape_then_apply_at_60_hz(names, expected):
    with Receiver() as rx:
        assert run_cli("vmc", "--file", CLIP, "--port", str(rx.port), "--names", names, "-q") == 0
        time.sleep(0.2)
    assert rx.orphans == 0 and not rx.current, "every tick ends with Apply"
    assert len(rx.ticks) > 90
    assert all(list(v) == expected for _, v in rx.ticks), "each tick names every shape, in order"
    allv = np.array([list(v.values()) for _, v in rx.ticks])
    assert allv.min() >= 0.0 and allv.max() <= 1.0
    opening = ["jawOpen"] if names == "arkit" else expected
    assert max(max(v[n] for n in opening) for _, v in rx.ticks) > 0.3, "speech opens the mouth"
    assert 40 <= rx.rate_hz() <= 66
    last = rx.ticks[-1][1]
    if names != "arkit":
        assert max(last.values()) < 0.05, "the mouth rests after the file"


def test_single_messages_without_a_bundle_keep_the_order():
    with Receiver() as rx:
        assert run_cli("vmc", "--file", "tests/data/real/bobby.wav", "--port", str(rx.port), "--no-bundle", "-q") == 0
        time.sleep(0.2)
    assert len(rx.ticks) > 60 and all(list(v) == ["A", "I", "U", "E", "O"] for _, v in rx.ticks)


def onehot(name, intensity=0.9):
    p = np.zeros(len(CANONICAL), np.float32)
    p[CANONICAL.index(name)] = 1.0
    return p, intensity


def _scripted(rx, names, frames, fps=24):
    async def main():
        rig = rig_of(names)
        mouth = Mouth([rig], fps, {rig: config_for(names)})
        sender = VMCSender(mouth, "127.0.0.1", rx.port, names)
        await drive(mouth, lambda s: Script(frames, fps).run(mouth, s), sender.send, linger_s=0.0)
    asyncio.run(main())
    time.sleep(0.1)


def test_a_closure_shuts_the_mouth():
    """Open vowels, then one M frame: the tick after the M carries a shut mouth."""
    frames = [onehot("Ah")] * 12 + [onehot("M")] + [onehot("Ah")] * 12
    with Receiver() as rx:
        _scripted(rx, "vrm0", frames)
    a = rx.series("A")
    assert a.max() > 0.8
    shut = [max(v.values()) for _, v in rx.ticks]
    # Between the two open runs, some tick has all vowels near 0.
    open_ticks = np.nonzero(a > 0.8)[0]
    gap = shut[open_ticks[0]:open_ticks[-1]]
    assert min(gap) < 0.05, f"closest to shut between the vowels: {min(gap):.3f}"


def test_arkit_closure_closes_the_lips():
    frames = [onehot("Ah")] * 10 + [onehot("M")] * 3 + [onehot("Ah")] * 10
    with Receiver() as rx:
        _scripted(rx, "arkit", frames)
    assert rx.series("jawOpen").max() > 0.5
    assert rx.series("mouthClose").max() > 0.5
    assert rx.series("jawOpen")[np.argmax(rx.series("mouthClose"))] < 0.05


def test_no_frames_for_half_a_second_rests_the_mouth():
    """A publisher that vanishes without an end: the mouth eases shut after ~0.5 s."""
    mouth = Mouth(["vowels"], 24, {"vowels": config_for("vrm0")})
    t = 100.0
    for k in range(12):
        mouth.on_frame(*onehot("Ah"), now=t + k / 24)
    t_last = t + 11 / 24
    mouth.tick(t_last + 0.3)
    assert mouth.value("vowels", "A") > 0.8, "still speaking 0.3 s after the last frame"
    mouth.tick(t_last + 0.9)
    assert mouth.values["vowels"].max() < 0.05


def test_it_follows_a_room_of_a_real_server_and_rests_after_the_stream():
    from server.app import ServerConfig
    from server.client import stream_file
    from server.testing import ServerThread

    with ServerThread(ServerConfig(port=0)) as srv, Receiver() as rx:
        async def main():
            mouth = Mouth(["vowels"], 24, {"vowels": config_for("vrm1")})
            sender = VMCSender(mouth, "127.0.0.1", rx.port, "vrm1")
            stop = asyncio.Event()
            record = []

            async def publish_twice():
                await asyncio.sleep(0.4)
                for _ in range(2):   # two streams in a row: a publisher change is followed too
                    await stream_file(srv.ws_url, "main", "tests/data/real/bobby.wav", realtime=True)
                    await asyncio.sleep(0.3)
                await asyncio.sleep(1.2)
                stop.set()

            await drive(mouth, lambda s: follow_room(mouth, srv.http_url, "main", stop=s, log=lambda x: None),
                        sender.send, stop=stop, record=record, extra=[publish_twice()])
            return record
        record = asyncio.run(main())
        time.sleep(0.1)
    aa = rx.series("aa")
    assert aa.max() > 0.3 and all(list(v) == ["aa", "ih", "ou", "ee", "oh"] for _, v in rx.ticks)
    assert max(rx.ticks[-1][1].values()) < 0.05
    assert 40 <= rx.rate_hz() <= 66
    # Each tick carries the newest frame; a frame goes out with the first tick after it arrives.
    seqs = [r.seq for r in record]
    assert seqs == sorted(seqs) and max(seqs) >= 2 * 20
    first = {}
    for r in record:
        if r.recv_s is not None and r.seq not in first:
            first[r.seq] = r.send_s - r.recv_s
    waits = np.array(list(first.values()))
    assert waits.min() >= 0 and np.median(waits) < 1 / 60 + 0.005


def test_the_microphone_drives_vmc_through_the_engine(monkeypatch):
    """--mic: the engine runs in-process on what the microphone hears (a stand-in device that
    plays a WAV through sounddevice's callback API, as tests/test_server.py's client test does)."""
    import sys

    from test_server import _FakeMicrophone

    from live2d_sync.apps.follow import follow_mic

    with Receiver() as rx:
        async def main():
            loop = asyncio.get_running_loop()
            heard = asyncio.Event()
            monkeypatch.setitem(sys.modules, "sounddevice",
                                _FakeMicrophone(CLIP, lambda: loop.call_soon_threadsafe(heard.set)))
            mouth = Mouth([rig_of("vrm0")], 24, {rig_of("vrm0"): config_for("vrm0")})
            sender = VMCSender(mouth, "127.0.0.1", rx.port, "vrm0")
            await drive(mouth, lambda s: follow_mic(mouth, stop=heard, log=lambda *a: None), sender.send)
        asyncio.run(main())
        time.sleep(0.2)
    assert len(rx.ticks) > 30 and rx.orphans == 0
    assert all(list(v) == ["A", "I", "U", "E", "O"] for _, v in rx.ticks)
    assert max(max(v.values()) for _, v in rx.ticks) > 0.3, "the heard speech opens the mouth"
    assert max(rx.ticks[-1][1].values()) < 0.05, "the mouth rests when the microphone stops"
