"""The int8 model: each stream's numbers are its own, and it reads as the float model does."""
import json

import numpy as np
import pytest

from live2d_sync.cli import main
from live2d_sync.engine.features import compute_features
from live2d_sync.engine.model import (SHIPPED_MODEL, SHIPPED_VNNI_MODEL, VisemeModel, cpu_flags, int8_products_exact,
                                      shipped_float_model_path, shipped_model_path)

pytest.importorskip("onnx", reason="quantizing needs the 'train' extra")

from live2d_sync.training.quantize import _weight_tensors, check_rows_alone, weights_as_uint8  # noqa: E402


def _lstm_weights(path) -> dict:
    import onnx
    from onnx import numpy_helper

    proto = onnx.load(str(path))
    names = _weight_tensors(proto)
    return {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer if t.name in names}


@pytest.fixture(scope="module")
def speech_features(speech_16k):
    return compute_features(speech_16k).astype(np.float32)


def test_shipped_model_is_int8_and_says_what_it_came_from():
    info = VisemeModel(shipped_model_path()).info
    assert info.int8 and info.int8["from"] == shipped_float_model_path().name and len(info.members) == 2
    float_info = VisemeModel(shipped_float_model_path()).info
    assert float_info.int8 is None and float_info.classes == info.classes
    assert float_info.closed_gain == info.closed_gain and float_info.features == info.features


def test_shipped_model_computes_each_stream_alone(speech_features):
    """The same bits alone or beside other streams, in one call or cut into 1, 4 and 7 steps:
    what makes a live stream give its export's frames (onnxruntime's own int8 LSTM does not)."""
    check_rows_alone(shipped_model_path(), speech_features, steps=150)


def test_other_streams_with_loud_or_odd_features_change_nothing(speech_features):
    """A neighbour far outside the training range (clipped inputs, saturated units) in the same call."""
    m = VisemeModel(shipped_model_path())
    x = speech_features[None, :200]
    alone, _ = m.run(x, m.initial_state(1))
    loud = np.concatenate([x, 50 * x[:, ::-1], np.zeros_like(x)])
    beside, _ = m.run(loud, m.initial_state(3))
    assert np.array_equal(beside[0], alone[0])


def _models_dir():
    return shipped_float_model_path().parent


def test_int8_weights_are_stored_as_uint8_so_every_cpu_computes_them_exactly(tmp_path):
    """uint8 x int8 products saturate on x86 CPUs without VNNI (about 0.005 from the float model
    instead of 0.0007); the shipped portable model and what quantize writes hold uint8 weights,
    and the re-encoding keeps every weight's step."""
    import onnx
    from onnx import numpy_helper

    portable = _models_dir() / SHIPPED_MODEL
    shipped = _lstm_weights(portable)
    assert len(shipped) == 8 and all(a.dtype == np.uint8 for a in shipped.values())
    proto = onnx.load(str(portable))
    for t in proto.graph.initializer:           # back to int8, as onnxruntime's quantizer writes
        if t.name in shipped:
            t.CopyFrom(numpy_helper.from_array((shipped[t.name].astype(np.int16) - 128).astype(np.int8), t.name))
    assert weights_as_uint8(proto) == 8
    again = {t.name: numpy_helper.to_array(t) for t in proto.graph.initializer if t.name in shipped}
    assert all(np.array_equal(again[k], shipped[k]) for k in shipped)
    zero_points = [a for k, a in shipped.items() if k.endswith("zero_point")]
    assert zero_points and all((z == 128).all() for z in zero_points)


def test_the_vnni_file_holds_the_same_steps_as_int8():
    u8, s8 = _lstm_weights(_models_dir() / SHIPPED_MODEL), _lstm_weights(_models_dir() / SHIPPED_VNNI_MODEL)
    assert u8.keys() == s8.keys() and all(a.dtype == np.int8 for a in s8.values())
    assert all(np.array_equal(u8[k].astype(np.int16) - 128, s8[k]) for k in u8)
    a, b = VisemeModel(_models_dir() / SHIPPED_MODEL).info, VisemeModel(_models_dir() / SHIPPED_VNNI_MODEL).info
    assert (a.name, a.members, a.features, a.closed_gain) == (b.name, b.members, b.features, b.closed_gain)


def test_which_processors_take_the_int8_weights():
    avx2 = {"avx", "avx2", "fma", "f16c"}
    avx512 = avx2 | {"avx512f", "avx512bw", "avx512dq", "avx512vl"}
    assert not int8_products_exact(frozenset(avx2))                              # Zen 3, Haswell
    assert not int8_products_exact(frozenset(avx512))                            # Skylake-SP
    assert int8_products_exact(frozenset(avx512 | {"avx512_vnni"}))              # Zen 4 and 5, Ice Lake
    assert int8_products_exact(frozenset(avx2 | {"avx_vnni"}))                   # Alder Lake's AVX-VNNI
    assert not int8_products_exact(frozenset(avx512 | {"avx_vnni"}))             # AVX-512 takes its own kernel
    assert not int8_products_exact(frozenset({"fp", "asimd", "asimddp"}))        # ARM: the uint8 file (not measured there)
    assert not int8_products_exact(frozenset())                                  # no /proc/cpuinfo


def test_the_int8_weights_are_chosen_exactly_where_this_processor_adds_them_in_32_bits(speech_features):
    """On this machine: where the rule says int8 products are exact, the int8 file gives the
    uint8 file's probabilities; on an x86 processor where it says not, they differ (the
    saturation it avoids; off x86 nothing is asserted, as nothing was measured there)."""
    import platform

    x = speech_features[None]
    u8, s8 = VisemeModel(_models_dir() / SHIPPED_MODEL), VisemeModel(_models_dir() / SHIPPED_VNNI_MODEL)
    diff = np.abs(u8.run(x, u8.initial_state(1))[0] - s8.run(x, s8.initial_state(1))[0]).max()
    exact = int8_products_exact(cpu_flags())
    assert shipped_model_path().name == (SHIPPED_VNNI_MODEL if exact else SHIPPED_MODEL)
    if exact:
        assert diff < 1e-5
    elif platform.machine().lower() in ("x86_64", "amd64"):
        assert diff > 1e-3


def test_int8_model_reads_as_its_float_model(speech_features):
    q, f = VisemeModel(shipped_model_path()), VisemeModel(shipped_float_model_path())
    x = speech_features[None]
    pq, _ = q.run(x, q.initial_state(1))
    pf, _ = f.run(x, f.initial_state(1))
    assert np.abs(pq - pf).mean() < 0.003
    assert (pq.argmax(-1) == pf.argmax(-1)).mean() > 0.97


def test_quantize_writes_a_model_export_runs(tmp_path, real_dir, speech_wav, capsys):
    out, twin = tmp_path / "q.onnx", tmp_path / "q_vnni.onnx"
    assert main(["quantize", "-o", str(out), "--calibration", str(real_dir), "--name", "mine",
                 "--vnni-output", str(twin)]) == 0
    assert "int8 LSTMs" in capsys.readouterr().out
    m = VisemeModel(out)
    assert m.info.name == "mine" and m.info.hidden_size == sum(m.info.members)
    u8, s8 = _lstm_weights(out), _lstm_weights(twin)
    assert all(a.dtype == np.uint8 for a in u8.values()) and all(a.dtype == np.int8 for a in s8.values())
    assert all(np.array_equal(u8[k].astype(np.int16) - 128, s8[k]) for k in u8)
    assert "VNNI" in VisemeModel(twin).info.int8["lstm_weights"] and VisemeModel(twin).info.name == "mine"
    track = tmp_path / "t.json"
    assert main(["export", str(speech_wav), "-o", str(track), "--model", str(out), "-q"]) == 0
    assert json.loads(track.read_text())["mouthCues"]


def test_quantize_refuses_what_it_cannot_use(tmp_path, real_dir, capsys):
    assert main(["quantize", "-o", str(tmp_path / "q.onnx"), "--calibration", str(tmp_path)]) != 0
    assert "no .wav files" in capsys.readouterr().err
    assert main(["quantize", str(shipped_model_path()), "-o", str(tmp_path / "q.onnx"),
                 "--calibration", str(real_dir)]) != 0
    assert "already has int8 LSTMs" in capsys.readouterr().err
    assert not (tmp_path / "q.onnx").exists()


def test_training_tools_refuse_an_int8_model_and_name_its_float_one():
    from live2d_sync.training.train import onnx_architecture

    with pytest.raises(ValueError, match="int8.*" + shipped_float_model_path().name):
        onnx_architecture(shipped_model_path(), member=0)


def test_one_member_quantizes_too(tmp_path, real_dir, speech_features):
    """A single LSTM (no state split among members), as `members` writes one."""
    pytest.importorskip("torch", reason="splitting an ensemble needs the 'train' extra")
    from live2d_sync.training.quantize import quantize_onnx
    from live2d_sync.training.train import split_ensemble

    member = split_ensemble(shipped_float_model_path(), tmp_path)[0]
    out = tmp_path / "member-int8.onnx"
    report = quantize_onnx(member, out, [real_dir])
    m, f = VisemeModel(out), VisemeModel(member)
    assert all(a.dtype == np.uint8 for a in _lstm_weights(out).values())
    assert m.info.members == (f.info.hidden_size + 2,) and report["argmax_agreement"] > 0.95
    check_rows_alone(out, speech_features, steps=60)


def test_quantize_without_onnx_says_so_in_one_line(monkeypatch, tmp_path, capsys):
    import sys

    monkeypatch.setitem(sys.modules, "onnx", None)   # import -> ImportError
    assert main(["quantize", "-o", str(tmp_path / "q.onnx"), "--calibration", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "train" in err and len(err.splitlines()) == 1
