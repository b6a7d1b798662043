"""``live2d-sync adapt``: the ONNX -> torch loader, the command end to end on a few seconds of
flite speech, its result as an ordinary model (export --model, serve's named models), and the
mic page's recordings endpoint."""
import asyncio
import json
import sys
import urllib.error
import urllib.request

import numpy as np
import pytest

pytest.importorskip("torch")

from live2d_sync.cli import main  # noqa: E402


@pytest.fixture(scope="module")
def flite_dir(tmp_path_factory):
    """A handful of flite renderings: audio with its .txt beside it, which is what adapt reads."""
    from live2d_sync.training.corpus import build_corpus

    out = tmp_path_factory.mktemp("flite")
    text = out / "text.txt"
    text.write_text("a1\tBring the blue map back before the meeting.\n"
                    "a2\tMy mother made plum jam by the window.\n")
    build_corpus(text, out / "c", variants_per_voice=1, engines=("flite",), progress=False, jobs=1)
    return out / "c"


@pytest.fixture(scope="module")
def adapted(flite_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("adapted") / "mine.onnx"
    rc = main(["adapt", str(flite_dir), "-o", str(out), "--steps", "3", "--batch", "2",
               "--synthetic", str(flite_dir), "--threads", "1", "-q"])
    assert rc == 0 and out.is_file()
    return out


def test_onnx_weights_load_into_torch_exactly():
    """The shipped float ensemble's members, loaded into torch (ONNX iofc gates -> torch ifgo), give
    onnxruntime's probabilities to 1e-5 on random features."""
    import torch

    from live2d_sync.engine.model import VisemeModel, shipped_float_model_path
    from live2d_sync.training.train import _Ensemble, _load_onnx, _meta_of, _torch_from_onnx

    proto = _load_onnx(shipped_float_model_path())
    meta = _meta_of(proto)
    sizes = json.loads(meta["members"])
    members = [_torch_from_onnx(proto, k)[1].eval() for k in range(len(sizes))]
    weights = json.loads(meta["training"]).get("weights") or [1 / len(sizes)] * len(sizes)
    ens = _Ensemble(members, weights).eval()
    ort = VisemeModel(shipped_float_model_path())
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((2, 150, ort.info.features.dim)) * 3).astype(np.float32)
    want, _ = ort.run(x, ort.initial_state(2))
    h = torch.zeros(1, 2, sum(sizes))
    with torch.no_grad():
        got, _, _ = ens(torch.from_numpy(x), h, h.clone())
    assert np.abs(got.numpy() - want).max() < 1e-5


def test_adapt_without_torch_says_so_in_one_line(monkeypatch, capsys, tmp_path):
    monkeypatch.setitem(sys.modules, "live2d_sync.training.adapt", None)   # import -> ImportError
    assert main(["adapt", str(tmp_path), "-o", str(tmp_path / "x.onnx")]) == 2
    err = capsys.readouterr().err.strip()
    assert "train" in err and "torch" in err and len(err.splitlines()) == 1


def test_adapt_refuses_a_folder_without_transcripts(tmp_path, capsys):
    assert main(["adapt", str(tmp_path), "-o", str(tmp_path / "x.onnx"), "--no-synthetic"]) == 2
    assert "transcript" in capsys.readouterr().err


def test_adapted_model_is_an_ordinary_model(adapted, flite_dir, tmp_path):
    """Loads, keeps the shipped model's shape and closure factor, and runs through export --model."""
    from live2d_sync.engine.model import VisemeModel, shipped_model_path

    m, ship = VisemeModel(adapted), VisemeModel(shipped_model_path())
    assert m.info.classes == ship.info.classes and m.info.features == ship.info.features
    assert m.info.delay_hops == ship.info.delay_hops
    # The closure factor is recalibrated on the synthetic speech, within the searched range.
    assert 0.4 * ship.info.closed_gain - 1e-6 <= m.info.closed_gain <= 2.0 * ship.info.closed_gain + 1e-6
    wav = sorted(flite_dir.glob("*.wav"))[0]
    out = tmp_path / "t.json"
    assert main(["export", str(wav), "-o", str(out), "--model", str(adapted), "-q"]) == 0
    track = json.loads(out.read_text())
    assert track["mouthCues"]
    rec = json.loads([p.value for p in __import__("onnx").load(str(adapted)).metadata_props
                      if p.key.endswith("training")][0])
    assert rec["adapt"]["steps"] == 3 and rec["adapt"]["recordings"] >= 5
    assert abs(rec["adapt"]["closed_gain"] - m.info.closed_gain) < 1e-3


def test_server_streams_with_a_named_model_and_saves_recordings(adapted, tmp_path):
    from websockets.asyncio.client import connect

    from server.app import ServerConfig
    from server.testing import ServerThread

    rec_dir = tmp_path / "rec"
    with ServerThread(ServerConfig(port=0, models={"mine": str(adapted)}, recordings_dir=str(rec_dir))) as s:
        async def hello(model):
            async with connect(f"{s.ws_url}/v1/stream?room=r{model}") as ws:
                await ws.send(json.dumps({"type": "hello", "sample_rate": 16000, "model": model}))
                return json.loads(await asyncio.wait_for(ws.recv(), 30))

        ready = asyncio.run(hello("mine"))
        assert ready["type"] == "ready" and ready["model"] == "mine"
        err = asyncio.run(hello("nosuch"))
        assert err["type"] == "error" and err["code"] == "unknown_model"
        info = json.loads(urllib.request.urlopen(f"{s.http_url}/v1/info").read())
        assert info["models"] == ["mine"] and info["recordings"] is True
        prompts = json.loads(urllib.request.urlopen(f"{s.http_url}/v1/prompts").read())["prompts"]
        assert len(prompts) == 100
        import io

        import soundfile as sf
        buf = io.BytesIO()
        sf.write(buf, np.zeros(16000, np.int16), 16000, format="WAV", subtype="PCM_16")
        q = "name=p001&text=" + urllib.parse.quote(prompts[0][1])
        req = urllib.request.Request(f"{s.http_url}/v1/recordings?{q}", data=buf.getvalue(), method="POST")
        assert json.loads(urllib.request.urlopen(req).read())["saved"] == "p001"
        assert (rec_dir / "p001.wav").is_file() and (rec_dir / "p001.txt").read_text().strip() == prompts[0][1]
        bad = urllib.request.Request(f"{s.http_url}/v1/recordings?name=../x&text=hi", data=buf.getvalue(), method="POST")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(bad)
        assert e.value.code == 400
    with ServerThread(ServerConfig(port=0)) as s:
        req = urllib.request.Request(f"{s.http_url}/v1/recordings?name=a&text=hi", data=buf.getvalue(), method="POST")
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req)
        assert e.value.code == 403
        body = json.loads(e.value.read())
        assert body["code"] == "recordings_off" and "--recordings DIR" in body["message"], body


def test_hello_model_field_is_a_name():
    from server.protocol import ProtocolError, parse_hello

    assert parse_hello('{"type": "hello", "sample_rate": 16000, "model": "alice_1"}').model == "alice_1"
    assert parse_hello('{"type": "hello", "sample_rate": 16000}').model is None
    for bad in ('"../x"', '3', '""'):
        with pytest.raises(ProtocolError) as e:
            parse_hello('{"type": "hello", "sample_rate": 16000, "model": %s}' % bad)
        assert e.value.code == "bad_model"
