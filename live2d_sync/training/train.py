"""Training: a causal LSTM from corpus folders, exported to ONNX with its settings as metadata.

Needs torch (the ``train`` extra); nothing at inference imports this module.

A training example is one to three corpus utterances joined by pauses, sped up or slowed
down, run through a random microphone-and-room chain (:mod:`.augment`), then featurised by the
same :class:`~live2d_sync.engine.features.FeatureStream` inference uses. Labels are the joint
classes of :mod:`live2d_sync.engine.visemes` at each hop's centre. The output at step ``t`` is trained to describe hop
``t - delay_hops``: the model gets that many hops of lookahead on top of the features' own.
"""
from __future__ import annotations

import json
import math
import os
import random
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from . import augment as aug
from .align import CLOSED_PHONES, STOP_PHONES, snap_closures
from .corpus import load_utterance, read_manifest
from live2d_sync.engine.features import FeatureConfig, compute_features, hop_centres_ms
from live2d_sync.engine.model import META_PREFIX
from live2d_sync.engine.visemes import JOINT, JOINT_NAMES, KNOWN_PHONES, N_JOINT, SILENCE, joint_segments, sample_segments, split_phone

CLOSED_CLASS = JOINT.index(("M", "A"))
# Targets of the auxiliary phone head: silence, then every phone the viseme tables know.
AUX_PHONES = ("sil",) + tuple(sorted(KNOWN_PHONES))


@dataclass
class TrainConfig:
    hidden_size: int = 200
    num_layers: int = 1
    delay_hops: int = 2
    epochs: int = 12
    steps_per_epoch: int = 300
    batch_size: int = 24
    seq_hops: int = 600              # 6 s training sequences
    lr: float = 3e-3
    weight_decay: float = 1e-4
    # Closures (M, B, P) are short and quiet yet what a viewer misses first; weight them up.
    closed_weight: float = 3.0
    # Rare classes get more weight, by (frequency ratio) ** -power; 0 = plain cross-entropy.
    class_weight_power: float = 0.5
    augment_prob: float = 0.85
    speed_range: tuple[float, float] = (0.88, 1.14)
    # Vocal tract length perturbation: share of sequences whose features see formants scaled
    # by a factor from the range. Speed perturbation moves formants, pitch and tempo together;
    # real speakers vary them apart, and a dozen synthetic voices span few vocal tracts.
    vtlp_prob: float = 0.7
    vtlp_range: tuple[float, float] = (0.88, 1.12)
    # Frequency masking: share of sequences with a run of up to mel_gap_max_bands mel bands
    # smoothed over (features.fill_mel_gap), so no one band's detail decides a shape.
    mel_gap_prob: float = 0.0
    mel_gap_max_bands: int = 8
    stream_start_prob: float = 0.25
    label_jitter_ms: float = 0.0
    # Weight of an auxiliary loss on the phone itself (a training-only head, not exported):
    # the visemes lump together phones that sound alike but look different (P, T and K are all
    # "a stop"); asking for the phone makes the LSTM keep the cues that tell them apart.
    aux_phone_weight: float = 0.0
    # Dropout on the LSTM's outputs in training (0 = off): a model that cannot rely on any one
    # unit's reading of the synthetic voices may carry over better to real ones.
    dropout: float = 0.0
    # Share of the loss that asks for a teacher model's probabilities (train's ``teacher``)
    # rather than the labels: an ensemble is better on real voices than any one member, but
    # costs each member's time at every hop; a single model taught by it may keep some of that.
    distill_weight: float = 0.0
    # Weight of a loss on the closed mouth's probability at the hops most often taken for a
    # closure on real voices: the stops and nasals made behind the lips (T D N K G, TH DH) and
    # the lip-teeth F V. Cross-entropy only asks for the right label to win there; this asks for
    # the closure itself to stay unlikely (0 = off, the default: see docs/experiments.md,
    # false-closure loss).
    false_closure_weight: float = 0.0
    # Move each M, B and P's edges to where the sound shows the lips close and open, within this
    # many ms (align.snap_closures; 0 = the synthesizer's own boundaries). The voices' databases
    # were cut by different conventions, up to 30 ms apart at a closure's edges.
    snap_closures_ms: float = 0.0
    snap_all_stops: bool = False     # the tongue's closures (T D K G N NG) too, not only the lips'
    val_sentences: float = 0.04      # share of sentences held out (all their voices)
    seed: int = 0
    threads: int = 2
    workers: int = 1
    features: FeatureConfig = field(default_factory=FeatureConfig)


def _labels(phones, n_hops: int, cfg: FeatureConfig, time_scale: float = 1.0,
            jitter_ms: float = 0.0, rng: np.random.Generator | None = None) -> np.ndarray:
    segs = [(s / time_scale, e / time_scale, j) for s, e, j in joint_segments(phones)]
    if jitter_ms and rng is not None and len(segs) > 1:
        # Move each boundary between two segments by up to +-jitter, never past a neighbour:
        # real boundaries are not as sharp as a synthesizer's, and human labels disagree by this much.
        bounds = np.array([e for _, e, _ in segs[:-1]])
        lo = np.array([s for s, _, _ in segs[:-1]])
        hi = np.array([e for _, e, _ in segs[1:]])
        shift = rng.uniform(-jitter_ms, jitter_ms, len(bounds)) / 1000.0
        # A closure's edges stay put: at 40-80 ms, a closure shifted by the jitter would lose
        # half its frames, and closures are what the model finds worst.
        closed = np.array([a == CLOSED_CLASS or b == CLOSED_CLASS for (_, _, a), (_, _, b) in zip(segs, segs[1:])])
        moved = np.clip(bounds + np.where(closed, 0.0, shift), lo, hi)
        starts = np.concatenate([[segs[0][0]], moved])
        ends = np.concatenate([moved, [segs[-1][1]]])
        segs = [(a, b, j) for a, b, (_, _, j) in zip(starts, ends, segs)]
    return sample_segments(segs, hop_centres_ms(n_hops, cfg) / 1000.0)


def _phone_labels(phones, n_hops: int, cfg: FeatureConfig, time_scale: float = 1.0) -> np.ndarray:
    """Index into AUX_PHONES at each hop's centre (0 for silence and gaps)."""
    segs = []
    for s, e, p in phones:
        base, _ = split_phone(p)
        if e > s and base not in SILENCE:
            segs.append((s / time_scale, e / time_scale, AUX_PHONES.index(base)))
    return sample_segments(segs, hop_centres_ms(n_hops, cfg) / 1000.0)


def split_ids(rows: list[dict], val_share: float, seed: int) -> tuple[list[str], list[str]]:
    """Hold out whole sentences, so validation never hears a sentence any voice trained on."""
    sentences = sorted({r.get("sentence") or r["id"] for r in rows})
    rng = random.Random(seed)
    rng.shuffle(sentences)
    held = set(sentences[: max(1, int(len(sentences) * val_share))]) if val_share > 0 else set()
    train = [r["id"] for r in rows if (r.get("sentence") or r["id"]) not in held]
    val = [r["id"] for r in rows if (r.get("sentence") or r["id"]) in held]
    return train, val


class _Examples:
    """Makes augmented (features, labels) training sequences; used from DataLoader workers."""

    def __init__(self, corpora: list[tuple[Path, str]], cfg: TrainConfig):
        self.corpora = corpora
        self.cfg = cfg

    def make(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cfg, fc = self.cfg, self.cfg.features
        target = cfg.seq_hops * fc.hop
        pieces, segs, t = [], [], 0.0
        while t * aug.SR < target * 1.1 and len(pieces) < 4:
            d, uid = self.corpora[rng.integers(len(self.corpora))]
            audio, phones = load_utterance(d, uid)
            phones = _label_phones(audio, phones, cfg)
            if pieces:  # a pause between sentences, as in real speech
                gap = np.zeros(int(rng.uniform(0.05, 0.8) * aug.SR), np.float32)
                pieces.append(gap)
                t += len(gap) / aug.SR
            segs += [(s + t, e + t, p) for s, e, p in phones]
            pieces.append(audio)
            t += len(audio) / aug.SR
        audio = np.concatenate(pieces)
        factor = 1.0
        if rng.random() < 0.6:
            factor = float(rng.uniform(*cfg.speed_range))
            audio = aug.speed(audio, factor)
        if rng.random() < cfg.augment_prob:
            audio = aug.augment(audio, rng)
        else:
            audio = aug.gain_db(audio, rng.uniform(-20, 3))
        alpha = float(rng.uniform(*cfg.vtlp_range)) if rng.random() < cfg.vtlp_prob else 1.0
        gap = None
        # No draw when off, so runs without masking draw the same augmentations as before it.
        if cfg.mel_gap_prob > 0 and rng.random() < cfg.mel_gap_prob:
            width = int(rng.integers(1, cfg.mel_gap_max_bands + 1))
            lo = int(rng.integers(0, fc.n_mels - width + 1))
            gap = (lo, lo + width)
        feats = compute_features(audio, fc, alpha, gap)
        labels = _labels(segs, len(feats), fc, factor, cfg.label_jitter_ms, rng)
        # Phone targets only feed the auxiliary head; without it they are all "ignore".
        phone = (_phone_labels(segs, len(feats), fc, factor) if cfg.aux_phone_weight > 0
                 else np.full(len(feats), -1))
        if len(feats) > cfg.seq_hops:
            # Some sequences keep the stream's true start (the window's zero padding, a fresh
            # state in silence), which a live stream always begins with.
            start = 0 if rng.random() < cfg.stream_start_prob else int(rng.integers(len(feats) - cfg.seq_hops + 1))
            cut = slice(start, start + cfg.seq_hops)
            feats, labels, phone = feats[cut], labels[cut], phone[cut]
        elif len(feats) < cfg.seq_hops:
            pad = cfg.seq_hops - len(feats)
            feats = np.concatenate([feats, np.repeat(feats[-1:], pad, 0)])
            labels = np.concatenate([labels, np.full(pad, -1)])  # -1: ignored by the loss
            phone = np.concatenate([phone, np.full(pad, -1)])
        return feats, labels, phone


def _torch_model(cfg: TrainConfig, mean: np.ndarray, std: np.ndarray):
    import torch
    from torch import nn

    class VisemeLSTM(nn.Module):
        def __init__(self):
            super().__init__()
            self.register_buffer("mean", torch.tensor(mean, dtype=torch.float32))
            self.register_buffer("std", torch.tensor(std, dtype=torch.float32))
            self.lstm = nn.LSTM(cfg.features.dim, cfg.hidden_size, cfg.num_layers, batch_first=True)
            self.out = nn.Linear(cfg.hidden_size, N_JOINT)
            # Training only: forward() (what ONNX exports) never uses it.
            self.aux = nn.Linear(cfg.hidden_size, len(AUX_PHONES)) if cfg.aux_phone_weight > 0 else None

        def hidden(self, x, h0, c0):
            y, (h, c) = self.lstm((x - self.mean) / self.std, (h0, c0))
            return y, h, c

        def forward(self, x, h0, c0):
            y, h, c = self.hidden(x, h0, c0)
            return self.out(y), h, c

    return VisemeLSTM()


class _StreamOfExamples(torch.utils.data.IterableDataset):
    def __init__(self, ex: _Examples, seed: int):
        super().__init__()
        self.ex, self.seed = ex, seed

    def __iter__(self):
        info = torch.utils.data.get_worker_info()
        rng = np.random.default_rng([self.seed, info.id if info else 0, os.getpid()])
        while True:
            x, y, phone = self.ex.make(rng)
            yield torch.from_numpy(x), torch.from_numpy(y.astype(np.int64)), torch.from_numpy(phone.astype(np.int64))


def _class_weights(label_counts: np.ndarray, cfg: TrainConfig) -> np.ndarray:
    freq = label_counts / max(1, label_counts.sum())
    present = freq > 0
    w = np.ones(N_JOINT)
    w[present] = (freq[present] / freq[present].mean()) ** -cfg.class_weight_power
    w = np.clip(w, 0.25, 4.0)
    w[CLOSED_CLASS] *= cfg.closed_weight
    return w / (w * freq).sum() * (freq.sum() if freq.sum() else 1)


def _label_phones(audio: np.ndarray, phones, cfg: TrainConfig):
    """The phones an utterance's labels are read from: the voice's own, or snapped to the sound."""
    if cfg.snap_closures_ms <= 0:
        return phones
    which = STOP_PHONES if cfg.snap_all_stops else CLOSED_PHONES
    return snap_closures(audio, phones, aug.SR, cfg.snap_closures_ms, which)


def _clean_set(corpora, ids, cfg: FeatureConfig, limit: int, seed: int,
               labels_from: TrainConfig | None = None):
    """Un-augmented (features, labels) of ``limit`` utterances, labelled as ``labels_from`` trains
    (by default from the voices' own phones)."""
    rng = random.Random(seed)
    picked = rng.sample(ids, min(limit, len(ids)))
    out = []
    for d, uid in picked:
        audio, phones = load_utterance(d, uid)
        if labels_from is not None:
            phones = _label_phones(audio, phones, labels_from)
        f = compute_features(audio, cfg)
        out.append((f, _labels(phones, len(f), cfg)))
    return out


def evaluate_hops(model, data, delay: int) -> dict:
    """Per-hop accuracy of a torch model on clean (features, labels) pairs."""
    import torch

    from live2d_sync.engine.visemes import joint_to_set_matrix

    canon = joint_to_set_matrix("canonical").argmax(1)
    rhub = joint_to_set_matrix("rhubarb").argmax(1)
    n = ok = okc = okr = closed = closed_hit = 0
    model.eval()
    with torch.no_grad():
        for f, y in data:
            x = torch.from_numpy(np.concatenate([f, np.repeat(f[-1:], delay, 0)]))[None]
            h = torch.zeros(model.lstm.num_layers, 1, model.lstm.hidden_size)
            logits, _, _ = model(x, h, h.clone())
            pred = logits[0, delay:].argmax(-1).numpy()
            n += len(y)
            ok += int((pred == y).sum())
            okc += int((canon[pred] == canon[y]).sum())
            okr += int((rhub[pred] == rhub[y]).sum())
            closed += int((y == CLOSED_CLASS).sum())
            closed_hit += int(((y == CLOSED_CLASS) & (pred == CLOSED_CLASS)).sum())
    model.train()
    return dict(joint=ok / n, canonical=okc / n, rhubarb=okr / n, closed_recall=closed_hit / max(1, closed))


def _load_onnx(model):
    """A path or an already loaded ModelProto -> ModelProto (so callers load a file once)."""
    import onnx

    if isinstance(model, onnx.ModelProto):
        return model
    if not Path(model).is_file():
        raise ValueError(f"{model}: no such model")
    try:
        return onnx.load(str(model))
    except Exception:  # protobuf's DecodeError and friends for a file that is not a model
        raise ValueError(f"{model} is not an ONNX model") from None


def _meta_of(model) -> dict[str, str]:
    """A model's live2d-sync metadata, keys without the prefix."""
    return {p.key[len(META_PREFIX):]: p.value for p in _load_onnx(model).metadata_props
            if p.key.startswith(META_PREFIX)}


def _set_meta(m, meta: dict[str, str]) -> None:
    """Set (add or overwrite) live2d-sync metadata entries of a ModelProto."""
    have = {p.key: p for p in m.metadata_props}
    for k, v in meta.items():
        prop = have.get(META_PREFIX + k)
        if prop is None:
            prop = m.metadata_props.add()
            prop.key = META_PREFIX + k
        prop.value = v


def _model_meta(name: str, cfg: TrainConfig, training: dict, closed_gain: float, **extra: str) -> dict[str, str]:
    """The metadata inference reads (:mod:`live2d_sync.engine.model`), for one model or an
    ensemble (``extra``)."""
    return {"name": name, "features": cfg.features.to_json(), "classes": json.dumps(list(JOINT_NAMES)),
            "delay_hops": str(cfg.delay_hops), "hidden_size": str(cfg.hidden_size),
            "num_layers": str(cfg.num_layers), "training": json.dumps(training),
            "closed_gain": repr(float(closed_gain)), **extra}


def _write_onnx(module, dim: int, state_size: int, path: str | Path, meta: dict) -> None:
    """Export ``module(features, h0, c0) -> (probabilities, h, c)`` with metadata."""
    import onnx
    import torch

    module.eval()
    x = torch.zeros(1, 5, dim)
    h = torch.zeros(1, 1, state_size)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp.onnx")
    torch.onnx.export(module, (x, h, h.clone()), str(tmp), input_names=["features", "h0", "c0"],
                      output_names=["probabilities", "h", "c"], opset_version=17, dynamo=False,
                      dynamic_axes={"features": {0: "batch", 1: "time"}, "h0": {1: "batch"},
                                    "c0": {1: "batch"}, "probabilities": {0: "batch", 1: "time"},
                                    "h": {1: "batch"}, "c": {1: "batch"}})
    m = onnx.load(str(tmp))
    _set_meta(m, meta)
    onnx.save(m, str(path))
    tmp.unlink()


class _Softmaxed(torch.nn.Module):
    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, features, h0, c0):
        logits, h, c = self.m(features, h0, c0)
        return torch.softmax(logits, -1), h, c


class _Ensemble(torch.nn.Module):
    """Member LSTMs side by side: their probabilities averaged, their states concatenated."""

    def __init__(self, members, weights):
        super().__init__()
        self.members = torch.nn.ModuleList(members)
        self.sizes = [m.lstm.hidden_size for m in members]
        self.weights = [float(w) for w in weights]

    def forward(self, features, h0, c0):
        hs, cs = torch.split(h0, self.sizes, dim=2), torch.split(c0, self.sizes, dim=2)
        probs, h_out, c_out = 0.0, [], []
        for m, w, h, c in zip(self.members, self.weights, hs, cs):
            logits, h2, c2 = m(features, h.contiguous(), c.contiguous())
            probs = probs + w * torch.softmax(logits, -1)
            h_out.append(h2)
            c_out.append(c2)
        return probs, torch.cat(h_out, 2), torch.cat(c_out, 2)


def export_onnx(model, cfg: TrainConfig, path: str | Path, name: str, training: dict,
                closed_gain: float = 1.0) -> None:
    """Write the ONNX model: softmax probabilities out, LSTM state as explicit inputs/outputs."""
    meta = _model_meta(name, cfg, training, closed_gain, train_config=json.dumps(asdict(cfg), default=str))
    _write_onnx(_Softmaxed(model), cfg.features.dim, cfg.hidden_size, path, meta)
    model.train()


def ensemble_onnx(paths: list[str | Path], out: str | Path, name: str | None = None,
                  closed_gain: float = 1.0, weights: list[float] | None = None) -> None:
    """One ONNX model that runs several models on the same features and averages them.

    Models trained apart make different mistakes on voices unlike their training voices, so
    their mean is right more often than either (see docs/experiments.md, ensembles). The
    members must share features and delay; the state is their states side by side, so the
    engine runs an ensemble exactly as it runs one model.
    """
    if len(paths) < 2:
        raise ValueError("an ensemble needs at least two models")
    protos = [_load_onnx(p) for p in paths]
    archs = [onnx_architecture(m) for m in protos]
    for p, a in zip(paths[1:], archs[1:]):
        for k in ("features", "delay_hops", "num_layers"):
            if a[k] != archs[0][k]:
                raise ValueError(f"{p} has another {k} than {paths[0]}; ensemble members must share it")
    weights = list(weights) if weights else [1.0] * len(paths)
    if len(weights) != len(paths) or min(weights) <= 0:
        raise ValueError("give one positive weight per model")
    weights = [w / sum(weights) for w in weights]
    members, records = [], []
    for p, m, a in zip(paths, protos, archs):
        members.append(_torch_from_onnx(m)[1])
        md = _meta_of(m)
        records.append({"model": Path(p).name, "name": md.get("name"), "hidden_size": a["hidden_size"],
                        "training": json.loads(md.get("training", "{}"))})
    sizes = [a["hidden_size"] for a in archs]
    whole = replace(TrainConfig(), **{**archs[0], "hidden_size": sum(sizes)})
    training = {"ensemble": records, "weights": weights, "created": time.strftime("%Y-%m-%d")}
    meta = _model_meta(name or Path(out).stem, whole, training, closed_gain, members=json.dumps(sizes))
    _write_onnx(_Ensemble(members, weights), whole.features.dim, sum(sizes), out, meta)


def onnx_architecture(path, member: int | None = None) -> dict:
    """The settings of a live2d-sync ONNX model (a path or a loaded ModelProto) that
    fine-tuning keeps (size, delay, features; the delay unless train's ``retarget_delay``).

    ``member``: of that member of an ensemble (ensembles are fine-tuned member by member).
    """
    meta = _meta_of(path)
    if "hidden_size" not in meta:
        raise ValueError(f"{path} is not a live2d-sync model (no {META_PREFIX}hidden_size metadata)")
    if "int8" in meta:
        source = json.loads(meta["int8"]).get("from", "the float model it was made from")
        raise ValueError(f"{path} has int8 LSTMs (live2d-sync quantize), which cannot be trained or "
                         f"combined; use {source} and quantize the result")
    members = json.loads(meta.get("members", "[]"))
    if member is None and len(members) > 1:
        raise ValueError(f"{path} is an ensemble; split it into its members (live2d-sync members) "
                         f"and fine-tune or average those")
    if member is not None and not 0 <= member < max(1, len(members)):
        raise ValueError(f"{path} has no member {member}")
    hidden = members[member] if member is not None and members else meta["hidden_size"]
    return _architecture(hidden, meta["num_layers"], meta["delay_hops"], meta["features"])


def _architecture(hidden_size, num_layers, delay_hops, features_json: str) -> dict:
    """The settings fine-tuning keeps, in one shape whether read from ONNX metadata or a checkpoint."""
    return dict(hidden_size=int(hidden_size), num_layers=int(num_layers), delay_hops=int(delay_hops),
                features=FeatureConfig.from_json(features_json))


def _load_checkpoint(path) -> dict:
    """A checkpoint written by ``train(checkpoint=...)``, or a clear error naming the file."""
    try:
        ck = torch.load(str(path), map_location="cpu")
    except FileNotFoundError:
        raise ValueError(f"{path}: no such checkpoint or model") from None
    except Exception:  # torch raises pickle, zip and runtime errors for a file that is not one
        raise ValueError(f"{path} is not a live2d-sync checkpoint or .onnx model") from None
    if not isinstance(ck, dict) or "state" not in ck:
        raise ValueError(f"{path} is not a live2d-sync checkpoint (no weights in it)")
    return ck


def _checkpoint_architecture(ck: dict, path) -> dict:
    """onnx_architecture's settings, from the training config a checkpoint was saved with."""
    c = ck.get("cfg")
    if not c:
        raise ValueError(f"{path} is not a live2d-sync checkpoint (no training settings in it)")
    return _architecture(c["hidden_size"], c["num_layers"], c["delay_hops"], json.dumps(c["features"]))


# The settings of onnx_architecture that decide the weights' shapes and meaning.
_WEIGHT_SETTINGS = ("hidden_size", "num_layers", "features")


def state_from_onnx(path, cfg: TrainConfig, member: int | None = None) -> dict:
    """Torch weights of a live2d-sync ONNX model (a path or a loaded ModelProto; or of one
    member of an ensemble), to fine-tune it; the shipped model's members included."""
    m = _load_onnx(path)
    arch = onnx_architecture(m, member)
    # The delay is not in the weights, so it is not compared: a fine-tune may move it
    # (train's retarget_delay).
    for k in _WEIGHT_SETTINGS:
        if getattr(cfg, k) != arch[k]:
            raise ValueError(f"{path} has {k}={arch[k]!r} but training asks for {getattr(cfg, k)!r}")
    if cfg.num_layers != 1:
        raise ValueError("fine-tuning from ONNX supports one-layer models")
    w = _weights_by_role(m, member=member)
    # ONNX orders the LSTM gates input, output, forget, cell; torch input, forget, cell, output.
    order = lambda a: np.concatenate([np.split(a, 4)[i] for i in (0, 2, 3, 1)])  # noqa: E731
    hsz = cfg.hidden_size
    state = {"mean": w["m.mean"], "std": w["m.std"],
             "lstm.weight_ih_l0": order(w["lstm.W"][0]), "lstm.weight_hh_l0": order(w["lstm.R"][0]),
             "lstm.bias_ih_l0": order(w["lstm.B"][0, :4 * hsz]), "lstm.bias_hh_l0": order(w["lstm.B"][0, 4 * hsz:]),
             "out.weight": w["out.W"].T, "out.bias": w["m.out.bias"]}
    return {k: torch.tensor(np.ascontiguousarray(v), dtype=torch.float32) for k, v in state.items()}


def _torch_from_onnx(m, member: int | None = None):
    """(TrainConfig, torch model) of a live2d-sync ONNX model or one member of an ensemble."""
    cfg = replace(TrainConfig(), **onnx_architecture(m, member))
    # The normalisation statistics are placeholders until the state (which has them) loads.
    model = _torch_model(cfg, np.zeros(cfg.features.dim), np.ones(cfg.features.dim))
    model.load_state_dict(state_from_onnx(m, cfg, member), strict=False)
    return cfg, model


def split_ensemble(path: str | Path, out_dir: str | Path) -> list[Path]:
    """Write each member of an ensemble as a model of its own (to fine-tune, then ensemble again)."""
    m = _load_onnx(path)
    meta = _meta_of(m)
    out_dir = Path(out_dir)
    written = []
    records = json.loads(meta.get("training", "{}")).get("ensemble", [])
    closed_gain = float(meta.get("closed_gain", "1.0"))
    for k in range(max(1, len(json.loads(meta.get("members", "[]"))))):
        cfg, model = _torch_from_onnx(m, k)
        rec = records[k] if k < len(records) else {}
        out = out_dir / f"{Path(path).stem}.member{k}.onnx"
        export_onnx(model, cfg, out, rec.get("name") or out.stem, rec.get("training", {}), closed_gain)
        written.append(out)
    return written


def _weights_by_role(m, names: bool = False, member: int | None = None) -> dict:
    """A model's weights by what they are, not by the exporter's numbered names (which change
    from one export to the next); ``member``: that member's of an ensemble. ``names``:
    initializer name -> role instead."""
    from onnx import numpy_helper

    k = member or 0
    nodes = m.graph.node
    # Found by the graph's shape, not by name: the exporter stores a tensor two members share
    # (fine-tunes of one start keep its normalisation) once, and the second reads it through
    # an Identity node.
    alias = {n.output[0]: n.input[0] for n in nodes if n.op_type == "Identity"}
    lstm = [n for n in nodes if n.op_type == "LSTM"][k]
    matmul = [n for n in nodes if n.op_type == "MatMul"][k]
    sub = [n for n in nodes if n.op_type == "Sub" and n.input[0] == "features"][k]
    div = next(n for n in nodes if n.op_type == "Div" and n.input[0] == sub.output[0])
    add = next(n for n in nodes if n.op_type == "Add" and matmul.output[0] in n.input)
    bias = next(i for i in add.input if i != matmul.output[0])
    roles = {lstm.input[1]: "lstm.W", lstm.input[2]: "lstm.R", lstm.input[3]: "lstm.B",
             matmul.input[1]: "out.W", bias: "m.out.bias", sub.input[1]: "m.mean", div.input[1]: "m.std"}
    if names:
        return roles
    init = {i.name: numpy_helper.to_array(i) for i in m.graph.initializer}
    return {role: init[alias.get(name, name)] for name, role in roles.items()}


def average_onnx(paths: list[str | Path], out: str | Path, name: str | None = None,
                 weights: list[float] | None = None, closed_gain: float | None = None) -> None:
    """Average the weights of models fine-tuned from one model (a "model soup").

    Fine-tunes of one starting point stay in one basin of the loss, so their mean is a model
    too, and usually a better one than each (it averages out what each run overfitted); it
    costs nothing at inference, unlike running them all. Models trained from different starts
    do not average: their units are in different orders. The normalisation statistics tell
    the two apart (fine-tuning keeps them), so they must be equal.
    """
    import onnx
    from onnx import numpy_helper

    if len(paths) < 2:
        raise ValueError("averaging needs at least two models")
    share = np.array(weights if weights else [1.0] * len(paths), dtype=np.float64)
    if len(share) != len(paths) or share.min() <= 0:
        raise ValueError("give one positive weight per model")
    share /= share.sum()
    models = [_load_onnx(p) for p in paths]
    archs = [onnx_architecture(m) for m in models]
    for p, a in zip(paths[1:], archs[1:]):
        if a != archs[0]:
            raise ValueError(f"{p} has other settings than {paths[0]}; only fine-tunes of one model average")
    tensors = [_weights_by_role(m) for m in models]
    for p, t in zip(paths[1:], tensors[1:]):
        if t.keys() != tensors[0].keys() or any(not np.array_equal(t[k], tensors[0][k]) for k in ("m.mean", "m.std")):
            raise ValueError(f"{p} was not fine-tuned from the same model as {paths[0]} "
                             f"(its normalisation statistics differ)")
    base = models[0]
    names = _weights_by_role(base, names=True)
    for init in base.graph.initializer:
        role = names.get(init.name)
        if role is None:
            continue
        mean = sum(w * t[role].astype(np.float64) for w, t in zip(share, tensors))
        init.CopyFrom(numpy_helper.from_array(mean.astype(tensors[0][role].dtype), init.name))
    records = []
    for p, m in zip(paths, models):
        md = _meta_of(m)
        rec = json.loads(md.get("training", "{}"))
        records.append({"model": Path(p).name, "name": md.get("name"),
                        **{k: rec.get(k) for k in ("corpus", "steps", "wall_s", "init", "final") if k in rec}})
    meta = {"name": name or Path(out).stem,
            "training": json.dumps({"averaged": records, "weights": share.tolist(),
                                    "created": time.strftime("%Y-%m-%d")})}
    if closed_gain is not None:
        meta["closed_gain"] = repr(float(closed_gain))
    _set_meta(base, meta)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    onnx.save(base, str(out))


def _teacher(path, cfg: TrainConfig):
    """The teacher as an inference model, checked to compute what the student computes."""
    from live2d_sync.engine.model import VisemeModel, shipped_float_model_path

    path = shipped_float_model_path() if str(path) == "shipped" else path
    t = VisemeModel(path, threads=cfg.threads)
    if t.info.features != cfg.features:
        raise ValueError(f"teacher {path} computes other features than the model being trained")
    if t.info.delay_hops != cfg.delay_hops:
        raise ValueError(f"teacher {path} has a delay of {t.info.delay_hops} hops, "
                         f"the model being trained {cfg.delay_hops}; they must describe the same hop")
    if t.info.classes != JOINT_NAMES:
        raise ValueError(f"teacher {path} has other classes than this version's")
    return t


def _teacher_probs(teacher, x: "torch.Tensor", delay_hops: int) -> "torch.Tensor":
    """The teacher's probabilities for a (B, T, dim) batch, from a fresh state as the student
    starts, without its first ``delay_hops`` outputs: (B, T - delay_hops, n_classes)."""
    probs, _ = teacher.run(x.numpy(), teacher.initial_state(x.shape[0]))
    return torch.from_numpy(probs[:, delay_hops:])


# Joint classes whose hops the false-closure loss covers (TrainConfig.false_closure_weight).
CONFUSABLE_WITH_CLOSED = (JOINT.index(("D", "B")), JOINT.index(("F", "G")))


def _false_closure_loss(logits, labels) -> "torch.Tensor":
    """Mean of -log(1 - P(closed)) over the hops labelled with a class in
    :data:`CONFUSABLE_WITH_CLOSED`; 0 when there are none. (B, T, classes), (B, T)."""
    on = torch.isin(labels, torch.tensor(CONFUSABLE_WITH_CLOSED))
    if not on.any():
        return logits.new_zeros(())
    lg = logits[on]
    others = torch.cat([lg[:, :CLOSED_CLASS], lg[:, CLOSED_CLASS + 1:]], 1)
    return (torch.logsumexp(lg, -1) - torch.logsumexp(others, -1)).mean()


def _soft_loss(logits, probs, labels, class_w) -> "torch.Tensor":
    """Cross-entropy against the teacher's probabilities, each hop weighted as its label is in
    the hard loss (so closures keep their weight) and padding (label -1) left out."""
    hop_w = torch.where(labels >= 0, class_w[labels.clamp(min=0)], torch.zeros(()))
    per_hop = -(probs * torch.log_softmax(logits, -1)).sum(-1)
    return (per_hop * hop_w).sum() / hop_w.sum().clamp(min=1e-9)


def train(corpus_dirs: list[str | Path], out: str | Path, cfg: TrainConfig = TrainConfig(),
          name: str | None = None, log=print, checkpoint: str | Path | None = None,
          init: str | Path | None = None, retarget_delay: bool = False,
          teacher: str | Path | None = None) -> dict:
    """Train on the corpus folders and write the ONNX model to ``out``; returns a report.

    ``checkpoint``: where to save the torch weights after each epoch; ``init``: a checkpoint or
    an ONNX model to start from (fine-tuning: same architecture, its normalisation statistics
    are kept). ``retarget_delay``: fine-tune an ONNX model to ``cfg.delay_hops`` instead of its
    own delay (the weights carry over; the labels move, and the model learns to wait longer or
    shorter). ``teacher``: an ONNX model (an ensemble, say) whose probabilities on the same
    augmented features make ``cfg.distill_weight`` of the loss; it must share the features
    and delay.
    """
    import torch

    t0 = time.time()
    if init and str(init) == "shipped":
        from live2d_sync.engine.model import shipped_float_model_path
        init = shipped_float_model_path()
    init_proto = _load_onnx(init) if init and str(init).endswith(".onnx") else None
    init_ck = _load_checkpoint(init) if init and init_proto is None else None
    if init_proto is not None or init_ck is not None:
        # Fine-tuning keeps the model's architecture and features, whatever cfg said.
        arch = onnx_architecture(init_proto) if init_proto is not None else _checkpoint_architecture(init_ck, init)
        if retarget_delay and arch["delay_hops"] != cfg.delay_hops:
            log(f"fine-tuning {init} from delay {arch['delay_hops']} to {cfg.delay_hops} hops")
            arch["delay_hops"] = cfg.delay_hops
        changed = {k: v for k, v in arch.items() if getattr(cfg, k) != v}
        if changed:
            log(f"fine-tuning {init}: using its " + ", ".join(sorted(changed)))
        cfg = replace(cfg, **arch)
    if cfg.distill_weight and not teacher:
        raise ValueError("a distillation weight needs a teacher model")
    # Checked before the corpora load, so a wrong teacher fails at once.
    teacher_model = _teacher(teacher, cfg) if teacher else None
    if teacher_model is not None:
        log(f"taught by {teacher} (distillation weight {cfg.distill_weight})")
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)
    corpora, val_ids, hours = [], [], 0.0
    for d in corpus_dirs:
        rows = read_manifest(d)
        tr, va = split_ids(rows, cfg.val_sentences, cfg.seed)
        corpora += [(Path(d), u) for u in tr]
        val_ids += [(Path(d), u) for u in va]
        hours += sum(float(r["duration_s"]) for r in rows) / 3600
    if not corpora:
        raise ValueError("the corpus folders hold no training utterances")
    log(f"{len(corpora)} training and {len(val_ids)} validation utterances, {hours:.1f} h of audio")

    fc = cfg.features
    if fc.cmn_ms and not fc.cmn_init and not init:
        # The running cepstral mean starts at the training voices' mean, so a stream's first
        # seconds are normalised as training normalised them once the mean had settled.
        raw = _clean_set(corpora, corpora, replace(fc, cmn_ms=0), 300, cfg.seed)
        mfcc = np.concatenate([f[:, :fc.n_mfcc] for f, _ in raw])
        cfg = replace(cfg, features=replace(fc, cmn_init=tuple(round(float(v), 4) for v in mfcc.mean(0))))
    # Normalisation statistics and class frequencies from a clean sample of the training set.
    sample = _clean_set(corpora, corpora, cfg.features, 300, cfg.seed, cfg)
    allf = np.concatenate([f for f, _ in sample])
    mean, std = allf.mean(0), allf.std(0) + 1e-3
    counts = np.bincount(np.concatenate([y for _, y in sample]), minlength=N_JOINT).astype(float)
    weights = _class_weights(counts, cfg)
    val = _clean_set(val_ids or corpora, val_ids or corpora, cfg.features, 200, cfg.seed + 1, cfg)

    model = _torch_model(cfg, mean, std)
    previous = None
    if init_proto is not None:
        # strict=False: an ONNX model has no auxiliary head; a new one starts from scratch.
        missing = model.load_state_dict(state_from_onnx(init_proto, cfg), strict=False).missing_keys
        assert all(k.startswith("aux.") for k in missing), missing
        previous = json.loads(_meta_of(init_proto).get("training", "{}")) or None
    elif init_ck is not None:
        # A phone head, trained or not, may be on either side: only it may be missing or extra.
        keys = model.load_state_dict(init_ck["state"], strict=False)
        assert all(k.startswith("aux.") for k in keys.missing_keys + keys.unexpected_keys), keys
        previous = init_ck.get("report")
        log(f"initialised from {init}")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    total_steps = cfg.epochs * cfg.steps_per_epoch
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 200) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / total_steps))))
    class_w = torch.tensor(weights, dtype=torch.float32)
    loss_fn = torch.nn.CrossEntropyLoss(weight=class_w, ignore_index=-1)
    aux_loss_fn = torch.nn.CrossEntropyLoss(ignore_index=-1)
    loader = torch.utils.data.DataLoader(_StreamOfExamples(_Examples(corpora, cfg), cfg.seed),
                                         batch_size=cfg.batch_size, num_workers=cfg.workers,
                                         persistent_workers=cfg.workers > 0)
    it = iter(loader)
    d = cfg.delay_hops
    h0 = torch.zeros(cfg.num_layers, cfg.batch_size, cfg.hidden_size)
    history = []
    best = None
    for epoch in range(cfg.epochs):
        te, losses = time.time(), []
        for _ in range(cfg.steps_per_epoch):
            x, y, phone = next(it)
            hid, _, _ = model.hidden(x, h0, h0)
            # Output t describes hop t - d: drop the first d outputs and the last d labels.
            hid = hid[:, d:]
            if cfg.dropout > 0:
                hid = torch.nn.functional.dropout(hid, cfg.dropout, training=True)
            logits, target = model.out(hid), y[:, : y.shape[1] - d]
            loss = loss_fn(logits.reshape(-1, N_JOINT), target.reshape(-1))
            if teacher_model is not None:
                soft = _soft_loss(logits, _teacher_probs(teacher_model, x, d), target, class_w)
                loss = (1 - cfg.distill_weight) * loss + cfg.distill_weight * soft
            if cfg.false_closure_weight > 0:
                loss = loss + cfg.false_closure_weight * _false_closure_loss(logits, target)
            if model.aux is not None:
                loss = loss + cfg.aux_phone_weight * aux_loss_fn(
                    model.aux(hid).reshape(-1, len(AUX_PHONES)), phone[:, : phone.shape[1] - d].reshape(-1))
            opt.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
            opt.step()
            sched.step()
            losses.append(loss.item())
        scores = evaluate_hops(model, val, d)
        history.append(dict(epoch=epoch + 1, loss=float(np.mean(losses)), **scores,
                            seconds=round(time.time() - te, 1)))
        log(json.dumps(history[-1]))
        best = scores
        if checkpoint:
            torch.save({"state": model.state_dict(), "cfg": asdict(cfg), "epoch": epoch + 1}, checkpoint)
    elapsed = time.time() - t0
    report = dict(corpus=[str(c) for c in corpus_dirs], hours=round(hours, 2), utterances=len(corpora),
                  epochs=cfg.epochs, steps=total_steps, wall_s=round(elapsed), final=best, history=history,
                  created=time.strftime("%Y-%m-%d"), init=str(init) if init else None,
                  # Every training setting, so the model says how it was made (the features
                  # have their own entry, which inference reads).
                  settings={k: v for k, v in asdict(cfg).items() if k != "features"},
                  previous=previous)
    if teacher_model is not None:
        report["teacher"] = {"model": str(teacher), "name": teacher_model.info.name,
                             "distill_weight": cfg.distill_weight}
    if checkpoint:
        torch.save({"state": model.state_dict(), "cfg": asdict(cfg), "epoch": cfg.epochs,
                    "report": {k: v for k, v in report.items() if k != "previous"}}, checkpoint)
    export_onnx(model, cfg, out, name or Path(out).stem, report)
    log(f"wrote {out} in {elapsed / 60:.1f} min")
    return report
