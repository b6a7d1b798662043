"""`live2d-sync vts` against a stand-in for VTube Studio's plugin API (tests/vts_standin.py):
authentication, the saved token, refusal, injection rate and ranges, rest, reconnection."""
from __future__ import annotations

import asyncio
import json
import threading
import time

import numpy as np
import pytest

from live2d_sync.apps.follow import Mouth, Script, drive
from live2d_sync.apps.vts import VOWEL_PARAMS, TokenStore, VTSPlugin, live2d_config
from live2d_sync.engine.visemes import CANONICAL
from tests.vts_standin import VTSStandIn

CLIP = "tests/data/real/LJ001-0002.wav"


@pytest.fixture
def config_home(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "cfg"))
    return tmp_path / "cfg"


def onehot(name, intensity=0.8):
    p = np.zeros(len(CANONICAL), np.float32)
    p[CANONICAL.index(name)] = 1.0
    return p, intensity


def run_cli(*args) -> int:
    from live2d_sync.cli import main
    return main(list(args))


def values(standin, pid):
    return np.array([v[pid] for _, v in standin.injections if pid in v])


def rate_hz(standin, skip_s=0.2):
    t = np.array([t for t, _ in standin.injections])
    t = t[t > t[0] + skip_s]
    return (len(t) - 1) / (t[-1] - t[0])


def test_first_run_asks_for_a_token_saves_it_and_the_second_run_reuses_it(config_home):
    with VTSStandIn() as vts:
        assert run_cli("vts", "--file", CLIP, "--vts-url", vts.url, "-q") == 0
        assert vts.requests[:3] == ["APIStateRequest", "AuthenticationTokenRequest", "AuthenticationRequest"]
        assert vts.token_requests == 1 and vts.auth_requests == [True]
        saved = json.loads((config_home / "live2d-sync" / "vts-token.json").read_text())
        assert saved == {f"{vts.url}|live2d-sync": next(iter(vts.tokens))}
        assert (config_home / "live2d-sync" / "vts-token.json").stat().st_mode & 0o077 == 0

        # The whole clip: MouthOpen 0..1 (it opens while speaking), MouthSmile 0..1, at ~60 Hz.
        mo, ms = values(vts, "MouthOpen"), values(vts, "MouthSmile")
        assert len(mo) > 60 and mo.min() >= 0 and mo.max() <= 1 and mo.max() > 0.3
        assert ms.min() >= 0 and ms.max() <= 1
        assert 40 <= rate_hz(vts) <= 66
        assert mo[-1] < 0.05, "the mouth rests after the file"
        assert not vts.errors

        n = len(vts.injections)
        assert run_cli("vts", "--file", CLIP, "--vts-url", vts.url, "-q") == 0
        assert vts.token_requests == 1, "the saved token is reused: no second pop-up"
        assert vts.auth_requests == [True, True]
        assert len(vts.injections) > n + 60


def test_a_token_vts_no_longer_accepts_gets_a_new_one(config_home):
    with VTSStandIn() as vts:
        TokenStore().put(vts.url, "revoked-token")
        assert run_cli("vts", "--file", "tests/data/real/bobby.wav", "--vts-url", vts.url, "-q") == 0
        assert vts.auth_requests == [False, True] and vts.token_requests == 1
        assert TokenStore().get(vts.url) in vts.tokens


def test_refused_authorization_is_one_clear_line_and_a_failure(config_home, capsys):
    with VTSStandIn(deny=True) as vts:
        code = run_cli("vts", "--file", "tests/data/real/bobby.wav", "--vts-url", vts.url, "-q")
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err == ["live2d-sync vts: VTube Studio refused the plugin: the user denied it in VTube Studio's pop-up"]
    assert vts.errors == [50] and not vts.injections
    assert TokenStore().get(vts.url) is None


def test_the_standin_refuses_injection_before_authentication():
    async def go(url):
        import websockets
        async with websockets.connect(url) as ws:
            await ws.send(json.dumps({"apiName": "VTubeStudioPublicAPI", "apiVersion": "1.0", "requestID": "x",
                                      "messageType": "InjectParameterDataRequest",
                                      "data": {"mode": "set", "parameterValues": [{"id": "MouthOpen", "value": 0.5}]}}))
            return json.loads(await ws.recv())
    with VTSStandIn() as vts:
        reply = asyncio.run(go(vts.url))
    assert reply["messageType"] == "APIError" and reply["data"]["errorID"] == 8 and reply["requestID"] == "x"


def _plugin_run(vts_url, script, *, vowels=False, during=None, log=None):
    """Drive a stand-in from scripted frames; ``during(plugin)`` runs in a thread meanwhile."""
    lines = log if log is not None else []

    async def main():
        rigs = ["live2d", "vowels"] if vowels else ["live2d"]
        mouth = Mouth(rigs, script.fps, {"live2d": live2d_config()})
        plugin = VTSPlugin(mouth, vts_url, vowels=vowels, log=lines.append, max_backoff_s=0.5)
        stop = asyncio.Event()
        th = None
        if during:
            th = threading.Thread(target=during, args=(plugin,), daemon=True)
            th.start()
        await drive(mouth, lambda s: script.run(mouth, s), plugin.send, stop=stop, extra=[plugin.run(stop)],
                    linger_s=0.8)
        if th:
            th.join(30)
        return plugin

    return asyncio.run(main())


def test_vowels_are_created_as_custom_parameters_and_driven(config_home):
    frames = [onehot("Ah")] * 24 + [onehot("Oh")] * 24 + [onehot("W-Oo")] * 24
    with VTSStandIn() as vts:
        _plugin_run(vts.url, Script(frames, 24), vowels=True)
    assert set(vts.custom) == set(VOWEL_PARAMS.values())
    assert all(v == (0.0, 1.0, 0.0) for v in vts.custom.values())
    a, o, u = (values(vts, VOWEL_PARAMS[k]) for k in "AOU")
    assert a.max() > 0.7 and o.max() > 0.7 and u.max() > 0.7
    assert a.min() >= 0 and a.max() <= 1 and not vts.errors


def test_it_reconnects_when_vts_restarts_and_reauthenticates_with_the_saved_token(config_home):
    frames = [onehot("Ah")] * (24 * 6)
    vts = VTSStandIn().start()

    def restart(plugin):
        deadline = time.monotonic() + 10
        while len(vts.injections) < 30 and time.monotonic() < deadline:
            time.sleep(0.05)
        vts.stop()
        time.sleep(0.6)
        vts.start()   # the same port

    lines = []
    try:
        plugin = _plugin_run(vts.url, Script(frames, 24), during=restart, log=lines)
    finally:
        vts.stop()
    assert vts.connections >= 2 and plugin.connections >= 2
    assert vts.token_requests == 1 and vts.auth_requests.count(True) >= 2
    t = np.array([t for t, _ in vts.injections])
    assert (t > t[0] + 1.0).sum() > 30, "injection resumed after the restart"
    assert any("reconnecting" in ln or "cannot reach" in ln for ln in lines)


def test_mouth_rests_when_the_room_goes_quiet(config_home):
    """A room that stops sending (no end event): after ~0.5 s the mouth eases shut."""
    from server.app import ServerConfig
    from server.client import stream_file
    from server.testing import ServerThread

    from live2d_sync.apps.follow import follow_room

    with ServerThread(ServerConfig(port=0)) as srv, VTSStandIn() as vts:
        async def main():
            mouth = Mouth(["live2d"], 24, {"live2d": live2d_config()})
            plugin = VTSPlugin(mouth, vts.url, log=lambda s: None)
            stop = asyncio.Event()

            async def publish_then_quit():
                await asyncio.sleep(0.5)
                await stream_file(srv.http_url.replace("http", "ws"), "main", CLIP, realtime=True)
                await asyncio.sleep(1.5)
                stop.set()

            await drive(mouth, lambda s: follow_room(mouth, srv.http_url, "main", stop=s, log=lambda x: None),
                        plugin.send, stop=stop, extra=[plugin.run(stop), publish_then_quit()])
        asyncio.run(main())
    mo = values(vts, "MouthOpen")
    assert mo.max() > 0.3, "the room's speech opened the mouth"
    assert mo[-1] < 0.05 and np.all(mo[-20:] < 0.1), "and it rests once the room is quiet"
    assert 40 <= rate_hz(vts) <= 66
