"""int8 LSTMs that compute every row alone: the shipped model's quantized form.

onnxruntime's int8 LSTM (``DynamicQuantizeLSTM``) quantizes its inputs with a scale taken from
each call's own range: the input over every row and step of the call, the recurrent state over
every row at each step. A stream's mouths would then depend on the other streams in its round
and on how its audio was cut. This module fixes both ranges, so a row's numbers are its own:

* the input: each member's normalisation is widened so that the calibration audio's features
  reach +-1 at :data:`INPUT_RANGE_QUANTILE` in every dimension (the LSTM's input weights are
  widened to match, so the float model's arithmetic is unchanged), the input is clipped to
  +-1, and two constant input columns sit at exactly +1 and -1 in every row and step;
* the state: two extra units per member hold h at exactly +1 and -1 (their output and forget
  gates saturated open, their input weights zero, their cells at +-:data:`CELL_ANCHOR`); the
  graph writes them into the incoming state on every call, so a fresh (zero) state works.

Every tensor the LSTM quantizes then spans exactly [-1, 1], whatever else is in the call, and
integer products are exact, so any row, batch and cut of the steps gives the same bits. The
int8 weights are stored as uint8 (:func:`weights_as_uint8`), so that the products are exact on
every CPU, not only on those with VNNI. The
anchors' columns of every weight matrix are zero: they change no other unit. The float model
stays the one training starts from (``adapt``, ``train --init``, ``members``).
"""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np

from live2d_sync.engine.features import compute_features
from live2d_sync.engine.model import META_PREFIX

# Units and input columns added to each member; one held at +1, one at -1.
ANCHOR_UNITS = 2
# A gate bias that makes float32's sigmoid exactly 1.0, and a cell whose tanh is exactly 1.0.
GATE_OPEN = 100.0
CELL_ANCHOR = 100.0
# Each input dimension's quantized range: the share of calibration frames inside it, and a cap
# in the normalised features' standard deviations (wider ranges make every int8 step coarser;
# both chosen on held-out voices, docs/experiments.md, int8 LSTMs).
INPUT_RANGE_QUANTILE = 0.9999
INPUT_RANGE_MAX = 5.0
# Calibration audio: this many clips at most (their features are kept in memory).
MAX_CALIBRATION_CLIPS = 2000


def _onnx():
    import onnx
    from onnx import helper, numpy_helper
    return onnx, helper, numpy_helper


def calibration_features(paths: list[Path], cfg) -> np.ndarray:
    """(n_frames, dim) features of the calibration clips (wav files or folders of them)."""
    from live2d_sync.engine.audio import load_audio

    wavs: list[Path] = []
    for p in map(Path, paths):
        wavs += sorted(p.rglob("*.wav")) if p.is_dir() else [p]
    if not wavs:
        raise ValueError(f"no .wav files in {', '.join(map(str, paths))} to calibrate on")
    wavs = wavs[:MAX_CALIBRATION_CLIPS]
    return np.concatenate([compute_features(load_audio(w, cfg.sample_rate), cfg) for w in wavs])


def _producer(graph, name: str):
    for n in graph.node:
        if name in n.output:
            return n
    raise ValueError(f"no node makes {name}")


def _consumers(graph, name: str) -> list:
    return [n for n in graph.node if name in n.input]


def anchored_graph(model, features: np.ndarray, quantile: float = INPUT_RANGE_QUANTILE,
                   max_range: float = INPUT_RANGE_MAX):
    """The float model (a ModelProto, changed in place) with fixed input ranges and anchor
    units; its probabilities equal the original's up to the clipped inputs and float rounding.

    Expects the graph the trainer writes: per member ``Sub(mean) -> Div(std) -> Transpose ->
    LSTM -> Squeeze -> Transpose -> MatMul``, the state split among members by ``Split``.
    Returns the member sizes (units, anchors included) and the input ranges (per member).
    """
    onnx, helper, numpy_helper = _onnx()
    g = model.graph
    inits = {i.name: i for i in g.initializer}

    def get(name):
        return numpy_helper.to_array(inits[name])

    def put(name, a):
        inits[name].CopyFrom(numpy_helper.from_array(np.ascontiguousarray(a, np.float32), name))

    lstms = [n for n in g.node if n.op_type == "LSTM"]
    if not lstms:
        raise ValueError("the model has no LSTM to quantize")
    sizes, ranges, extra = [], [], []
    for k, n in enumerate(lstms):
        hidden = next(a.i for a in n.attribute if a.name == "hidden_size")
        trans = _producer(g, n.input[0])
        div = _producer(g, trans.input[0])
        sub = _producer(g, div.input[0])
        if (trans.op_type, div.op_type, sub.op_type) != ("Transpose", "Div", "Sub") or sub.input[0] != "features":
            raise ValueError("the model's graph is not one live2d-sync writes (normalisation before each LSTM)")
        mean, std = get(sub.input[1]).astype(np.float64), get(div.input[1]).astype(np.float64)
        x = (features - mean) / std
        # Each dimension's range at the quantile, so that every one uses the int8 steps alike.
        rng = np.clip(np.quantile(np.abs(x), quantile, axis=0), 1e-3, max_range)
        ranges.append(rng)
        w, r, b = (get(n.input[i])[0] for i in (1, 2, 3))   # (4H, I), (4H, H), (8H,); gates i, o, f, c
        n_in, h2 = w.shape[1], hidden + ANCHOR_UNITS
        w2 = np.zeros((4 * h2, n_in + ANCHOR_UNITS), np.float32)
        r2 = np.zeros((4 * h2, h2), np.float32)
        b2 = np.zeros(8 * h2, np.float32)
        for gate in range(4):
            rows, src = slice(gate * h2, gate * h2 + hidden), slice(gate * hidden, (gate + 1) * hidden)
            w2[rows, :n_in] = w[src] * rng[None, :].astype(np.float32)   # the input is divided by rng
            r2[rows, :hidden] = r[src]
            b2[rows] = b[src]
            b2[4 * h2 + gate * h2:4 * h2 + gate * h2 + hidden] = b[4 * hidden + gate * hidden:4 * hidden + (gate + 1) * hidden]
        for gate in (1, 2):   # output and forget gates of the anchor units, open
            b2[gate * h2 + hidden:(gate + 1) * h2] = GATE_OPEN
        put(n.input[1], w2[None])
        put(n.input[2], r2[None])
        put(n.input[3], b2[None])
        for a in n.attribute:
            if a.name == "hidden_size":
                a.i = h2
        # The anchor inputs arrive as zero columns; a mean of -2 and +2 makes them +2 and -2,
        # which the clip turns into exactly +1 and -1.
        put(sub.input[1], np.concatenate([mean, [-2.0, 2.0]]))
        put(div.input[1], np.concatenate([std * rng, [1.0, 1.0]]))
        lo, hi, clipped = f"anchor.{k}.clip_lo", f"anchor.{k}.clip_hi", f"anchor.{k}.input"
        extra += [numpy_helper.from_array(np.float32(-1.0), lo), numpy_helper.from_array(np.float32(1.0), hi)]
        g.node.append(helper.make_node("Clip", [n.input[0], lo, hi], [clipped]))
        n.input[0] = clipped
        # The output layer reads the anchor units with zero weights.
        squeeze = _consumers(g, n.output[0])[0]
        back = _consumers(g, squeeze.output[0])[0]
        matmul = _consumers(g, back.output[0])[0]
        if matmul.op_type != "MatMul":
            raise ValueError("the model's graph is not one live2d-sync writes (an output MatMul after each LSTM)")
        wo = get(matmul.input[1])
        put(matmul.input[1], np.concatenate([wo, np.zeros((ANCHOR_UNITS, wo.shape[1]), np.float32)]))
        sizes.append(h2)

    pads = "anchor.pads"
    extra.append(numpy_helper.from_array(np.array([0, 0, 0, 0, 0, ANCHOR_UNITS], np.int64), pads))
    g.node.append(helper.make_node("Pad", ["features", pads], ["anchor.features"]))
    for n in g.node:
        if n.op_type == "Sub" and n.input[0] == "features":
            n.input[0] = "anchor.features"

    # The state: each member's anchor units written into it on every call (Max then Min with
    # the same value there, -inf and +inf elsewhere).
    total = sum(sizes)
    for state, value in (("h0", 1.0), ("c0", CELL_ANCHOR)):
        lo, hi = np.full(total, -np.inf, np.float32), np.full(total, np.inf, np.float32)
        end = 0
        for s in sizes:
            end += s
            lo[end - 2] = hi[end - 2] = value
            lo[end - 1] = hi[end - 1] = -value
        extra += [numpy_helper.from_array(lo, f"anchor.{state}.lo"), numpy_helper.from_array(hi, f"anchor.{state}.hi")]
        users = _consumers(g, state)
        g.node.append(helper.make_node("Max", [state, f"anchor.{state}.lo"], [f"anchor.{state}.max"]))
        g.node.append(helper.make_node("Min", [f"anchor.{state}.max", f"anchor.{state}.hi"], [f"anchor.{state}"]))
        for u in users:
            u.input[:] = [f"anchor.{state}" if i == state else i for i in u.input]
            if u.op_type == "Split":   # an ensemble's state, split among its members
                sizes_in = u.input[1] if len(u.input) > 1 else ""
                split = np.array(sizes, np.int64)
                if sizes_in in inits:
                    inits[sizes_in].CopyFrom(numpy_helper.from_array(split, sizes_in))
                elif sizes_in and _producer(g, sizes_in).op_type == "Constant":
                    _producer(g, sizes_in).attribute[0].t.CopyFrom(numpy_helper.from_array(split))
                else:
                    raise ValueError("the model's state split has no sizes to change")
    g.initializer.extend(extra)
    for io in list(g.input) + list(g.output):
        if io.name in ("h0", "c0", "h", "c"):
            io.type.tensor_type.shape.dim[2].dim_value = total
    _sort_nodes(g)
    return sizes, ranges


def _sort_nodes(g) -> None:
    """Topological order (the new nodes were appended at the end)."""
    known = {i.name for i in g.initializer} | {i.name for i in g.input} | {""}
    todo, order = list(g.node), []
    while todo:
        ready = [n for n in todo if all(i in known for i in n.input)]
        if not ready:
            raise ValueError("the graph has a cycle")
        for n in ready:
            order.append(n)
            known.update(n.output)
            todo.remove(n)
    del g.node[:]
    g.node.extend(order)


# DynamicQuantizeLSTM's inputs that hold quantized weights and their zero points (W, R).
_WEIGHT_INPUTS = (1, 2, 9, 11)
# How the weights are stored, in the model's int8 record.
UINT8_WEIGHTS = "int8 steps per output unit, stored as uint8 around 128"
VNNI_WEIGHTS = "int8 steps per output unit, stored as int8 (for processors with VNNI)"


def _weight_tensors(proto) -> set[str]:
    return {n.input[i] for n in proto.graph.node if n.op_type == "DynamicQuantizeLSTM"
            for i in _WEIGHT_INPUTS if i < len(n.input) and n.input[i]}


def weights_as_uint8(proto) -> int:
    """Store the int8 LSTM weights of ``proto`` as uint8 around 128: the same steps (w + 128
    with zero point 128), so the same model. On x86 CPUs without VNNI, onnxruntime adds uint8 x
    int8 products in pairs in 16 bits, which saturate (two inputs near 255 times weights near
    127); uint8 x uint8 products are widened first. Returns the tensors changed."""
    return _shift_weights(proto, np.int8, np.uint8, 128)


def weights_as_int8(proto) -> int:
    """The reverse of :func:`weights_as_uint8`: the form that is exact, and faster, only where
    onnxruntime adds uint8 x int8 products in 32 bits (VNNI; ``engine.model.int8_products_exact``)."""
    return _shift_weights(proto, np.uint8, np.int8, -128)


def _shift_weights(proto, src, dst, by: int) -> int:
    _, _, numpy_helper = _onnx()
    names, changed = _weight_tensors(proto), 0
    for t in proto.graph.initializer:
        if t.name in names:
            a = numpy_helper.to_array(t)
            if a.dtype == src:
                t.CopyFrom(numpy_helper.from_array((a.astype(np.int16) + by).astype(dst), t.name))
                changed += 1
    return changed


def check_rows_alone(path: str | Path, features: np.ndarray, steps: int = 400, seed: int = 0) -> None:
    """Raise unless a row's probabilities are the same bits alone and beside other rows, in
    one call and cut into calls of 1, 4 and 7 steps (what the anchors are for)."""
    from live2d_sync.engine.model import VisemeModel

    m = VisemeModel(path)
    rng = np.random.default_rng(seed)
    starts = rng.integers(0, max(1, len(features) - steps), 5)
    x = np.stack([features[s:s + steps] for s in starts]).astype(np.float32)
    whole, _ = m.run(x, m.initial_state(len(x)))
    alone, _ = m.run(x[:1], m.initial_state(1))
    if not np.array_equal(whole[0], alone[0]):
        raise RuntimeError(f"{path}: a row's probabilities depend on the rows beside it")
    for cut in (1, 4, 7):
        state, parts = m.initial_state(2), []
        for t in range(0, steps, cut):
            p, state = m.run(x[1:3, t:t + cut], state)
            parts.append(p)
        if not np.array_equal(np.concatenate(parts, axis=1), whole[1:3]):
            raise RuntimeError(f"{path}: probabilities depend on how the steps are cut ({cut} at a time)")


def quantize_onnx(src: str | Path, out: str | Path, calibration: list[str | Path],
                  name: str | None = None, quantile: float = INPUT_RANGE_QUANTILE,
                  max_range: float = INPUT_RANGE_MAX, vnni_out: str | Path | None = None) -> dict:
    """Write ``out``: the float model ``src`` with int8 LSTMs that compute each row alone
    (and ``vnni_out``, when given: the same steps stored as int8, see :func:`weights_as_int8`).

    ``calibration``: wav files or folders whose features set each input dimension's range
    (speech like the training data's, not the audio the model is validated on). Returns a
    report: the input ranges, and how far the int8 model's probabilities are from the float
    model's on the calibration audio.
    """
    onnx, _, _ = _onnx()
    from onnxruntime.quantization import QuantType, quantize_dynamic

    from live2d_sync.engine.model import VisemeModel

    t0 = time.time()
    float_model = VisemeModel(src)
    proto = onnx.load(str(src))
    if any(n.op_type == "DynamicQuantizeLSTM" for n in proto.graph.node):
        raise ValueError(f"{src} already has int8 LSTMs; quantize the float model it was made from")
    cfg = float_model.info.features
    feats = calibration_features([Path(p) for p in calibration], cfg)
    sizes, ranges = anchored_graph(proto, feats, quantile, max_range)
    meta = {p.key: p.value for p in proto.metadata_props}
    info = {"from": Path(src).name, "from_name": meta.get(META_PREFIX + "name"),
            "lstm_weights": UINT8_WEIGHTS, "inputs_and_state": "uint8, fixed ranges",
            "anchor_units": ANCHOR_UNITS, "input_range_quantile": quantile, "input_range_max": max_range,
            "calibration_frames": int(len(feats)), "created": time.strftime("%Y-%m-%d")}
    meta.update({META_PREFIX + "hidden_size": str(sum(sizes)), META_PREFIX + "members": json.dumps(sizes),
                 META_PREFIX + "name": name or Path(out).stem, META_PREFIX + "int8": json.dumps(info)})
    with tempfile.TemporaryDirectory() as tmp:
        anchored = Path(tmp) / "anchored.onnx"
        onnx.save(proto, str(anchored))
        quantize_dynamic(str(anchored), str(out), op_types_to_quantize=["LSTM"], per_channel=True,
                         weight_type=QuantType.QInt8)
    q = onnx.load(str(out))
    weights_as_uint8(q)
    del q.metadata_props[:]
    for k, v in meta.items():
        q.metadata_props.add(key=k, value=v)
    onnx.save(q, str(out))
    check_rows_alone(out, feats)
    if vnni_out:
        weights_as_int8(q)
        for p in q.metadata_props:
            if p.key == META_PREFIX + "int8":
                p.value = json.dumps({**info, "lstm_weights": VNNI_WEIGHTS})
        onnx.save(q, str(vnni_out))
    # How far the int8 probabilities are from the float ones, on the calibration audio.
    x = feats[None, :min(len(feats), 60_000)].astype(np.float32)
    want, _ = float_model.run(x, float_model.initial_state(1))
    qm = VisemeModel(out)
    got, _ = qm.run(x, qm.initial_state(1))
    diff = np.abs(got - want)
    return {"path": str(out), "members": sizes, "input_range": [r.tolist() for r in ranges],
            "mean_abs_diff": float(diff.mean()), "p99_abs_diff": float(np.quantile(diff, 0.99)),
            "argmax_agreement": float((got.argmax(-1) == want.argmax(-1)).mean()),
            "seconds": round(time.time() - t0, 1)}
