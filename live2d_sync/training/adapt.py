"""``live2d-sync adapt``: the shipped model fine-tuned to one performer's voice.

The performer's recordings (audio files with their transcripts beside them) are labelled by
the transcript-aware alignment (:func:`live2d_sync.engine.transcript.align_file`: the script's
visemes, in its order, aligned to the starting model's own per-hop probabilities), so no phone
timings are needed. Every member of the starting model (the shipped ensemble's two LSTMs) is
fine-tuned on them, and two things keep it from forgetting the other voices:

* rehearsal: part of every batch is synthetic speech with exact labels, as the model was
  trained (``--synthetic`` corpus folders; without them a small flite corpus of the shipped
  prompts is rendered once and cached, about 40 s);
* an L2 pull of every weight towards the starting model's (L2-SP), so a few minutes of one
  voice move the weights only as far as the labels are worth.

The result is an ordinary model file (the ensemble again, with the starting model's closure
factor), for ``serve --model``, ``export --model`` and ``eval --model``. Needs torch (the
``train`` extra).
"""
from __future__ import annotations

import json
import math
import os
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch

from . import augment as aug
from .corpus import read_manifest
from .train import (CLOSED_CLASS, TrainConfig, _Examples, _load_onnx, _meta_of, _torch_from_onnx, ensemble_onnx,
                    export_onnx)
from live2d_sync.engine.features import compute_features
from live2d_sync.engine.visemes import N_JOINT

AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".mp3", ".m4a", ".opus", ".aac", ".webm")
PROMPTS = Path(__file__).with_name("prompts.txt")


@dataclass
class AdaptConfig:
    steps: int | None = None          # None: from the minutes of speech (steps_for)
    batch_size: int = 12
    seq_hops: int = 400               # 4 s sequences
    lr: float = 5e-4
    # Share of each batch from the performer's recordings; the rest is synthetic speech.
    own_share: float = 0.5
    # Weight of the L2 pull to the starting weights (sum of squared differences).
    l2_init: float = 0.05
    closed_weight: float = 2.0
    augment_prob: float = 0.6         # the performer's audio through a random microphone and room
    vtlp_prob: float = 0.3
    threads: int = 2
    seed: int = 0
    # Set the closure factor so synthetic speech gets the starting model's share of closures.
    calibrate: bool = True


def steps_for(minutes: float) -> int:
    """Default fine-tuning steps: more speech, more steps, capped so ten minutes of speech
    adapt within about 15 minutes on two cores."""
    return int(min(450, max(60, 120 + 35 * minutes)))


def find_recordings(folder: str | Path) -> list[tuple[Path, str]]:
    """(audio, transcript) pairs: every audio file of the folder with a .txt beside it."""
    d = Path(folder)
    if not d.is_dir():
        raise ValueError(f"{d}: no such folder")
    out = []
    for p in sorted(d.iterdir()):
        if p.suffix.lower() in AUDIO_SUFFIXES and p.with_suffix(".txt").is_file():
            text = p.with_suffix(".txt").read_text(encoding="utf-8").strip()
            if text:
                out.append((p, text))
    if not out:
        raise ValueError(f"{d} has no recordings with transcripts (an audio file with a .txt of the same name beside it)")
    return out


def _load_16k(path: Path, rate: int) -> np.ndarray:
    from live2d_sync.engine.audio import load_audio

    return np.asarray(load_audio(path, rate), np.float32)


def label_recordings(pairs, model_path, rate: int, hop: int, log=print):
    """One long (audio, per-hop labels) of every recording that aligns, with pauses between;
    returns them with the list of files skipped and the seconds of the recordings used."""
    from live2d_sync.engine.model import VisemeModel
    from live2d_sync.engine.transcript import align_file

    model = VisemeModel(model_path)
    audio, labels, skipped, seconds = [], [], [], 0.0
    gap = np.zeros(hop * 30, np.float32)          # 0.3 s of silence, labelled rest
    t0 = time.time()
    for i, (path, text) in enumerate(pairs):
        y = align_file(path, text, model)
        if y is None:
            skipped.append(str(path))
            log(f"  {path.name}: the transcript does not fit the audio; skipped")
            continue
        x = _load_16k(path, rate)
        n = -(-len(x) // hop)
        y = np.concatenate([y[:n], np.full(max(0, n - len(y)), -1)])
        x = np.concatenate([x, np.zeros(n * hop - len(x), np.float32)])
        seconds += len(x) / rate
        audio += [x, gap]
        labels += [y, np.zeros(len(gap) // hop, np.int64)]
        if (i + 1) % 10 == 0 or i + 1 == len(pairs):
            log(f"  aligned {i + 1}/{len(pairs)} recordings ({time.time() - t0:.0f} s)")
    if not audio:
        raise ValueError("no recording's transcript fits its audio: nothing to adapt on")
    return np.concatenate(audio), np.concatenate(labels).astype(np.int64), skipped, seconds


class _Mixed:
    """Training sequences: the performer's (a random window, through a random microphone) or,
    with probability 1 - own_share, synthetic ones made as train.py makes them."""

    def __init__(self, audio, labels, synth: _Examples | None, tcfg: TrainConfig, acfg: AdaptConfig):
        self.audio, self.labels, self.synth, self.tcfg, self.acfg = audio, labels, synth, tcfg, acfg

    def own(self, rng):
        fc, n = self.tcfg.features, self.tcfg.seq_hops
        hop = fc.hop
        total = len(self.labels)
        start = int(rng.integers(0, max(1, total - n)))
        x = self.audio[start * hop:(start + n) * hop]
        y = self.labels[start:start + n]
        if rng.random() < self.acfg.augment_prob:
            x = aug.augment(x, rng)
        else:
            x = aug.gain_db(x, rng.uniform(-15, 3))
        alpha = float(rng.uniform(0.94, 1.06)) if rng.random() < self.acfg.vtlp_prob else 1.0
        f = compute_features(x, fc, alpha)[:len(y)]
        if len(f) < n:
            y = np.concatenate([y, np.full(n - len(y), -1)])
            f = np.concatenate([f, np.repeat(f[-1:], n - len(f), 0)])
        return f, y[:n], np.full(n, -1)

    def make(self, rng):
        if self.synth is None or rng.random() < self.acfg.own_share:
            return self.own(rng)
        return self.synth.make(rng)


def synthetic_corpus(cache: Path | None = None, log=print) -> Path:
    """A small flite corpus of the shipped prompts (five voices, 500 renderings, about 22 min
    of speech), rendered once into the cache."""
    from .corpus import build_corpus

    base = cache or Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "live2d-sync" / "adapt-flite"
    if (base / "manifest.tsv").is_file() and len(read_manifest(base)) >= 400:
        return base
    log(f"rendering a small synthetic corpus with flite into {base} (once; about a minute)")
    build_corpus(PROMPTS, base, variants_per_voice=1, engines=("flite",), progress=False, jobs=1)
    return base


def adapt(folder: str | Path, out: str | Path, base: str | Path | None = None, cfg: AdaptConfig = AdaptConfig(),
          synthetic: list[str | Path] | None = None, name: str | None = None, log=print,
          minutes: float | None = None) -> dict:
    """Fine-tune ``base`` (default: the shipped model's float form) on the recordings of ``folder`` and
    write the adapted model to ``out``; returns a report. ``synthetic``: corpus folders to
    rehearse on (None: the cached flite corpus; [] : none, only the L2 pull). ``minutes``:
    use only the first that many minutes of the recordings (for measuring what more speech
    brings)."""
    from live2d_sync.engine.model import shipped_float_model_path

    t0 = time.time()
    base = Path(base) if base and str(base) != "shipped" else shipped_float_model_path()
    proto = _load_onnx(base)
    meta = _meta_of(proto)
    sizes = json.loads(meta.get("members", "[]")) or [int(meta["hidden_size"])]
    members, tcfg = [], None
    for k in range(len(sizes)):
        c, m = _torch_from_onnx(proto, k if len(sizes) > 1 else None)
        tcfg = tcfg or c
        members.append(m)
    weights = json.loads(meta.get("training", "{}")).get("weights") or [1.0 / len(sizes)] * len(sizes)
    closed_gain = float(meta.get("closed_gain", "1.0"))
    tcfg = replace(tcfg, seq_hops=cfg.seq_hops, threads=cfg.threads, seed=cfg.seed)
    fc = tcfg.features
    torch.manual_seed(cfg.seed)
    torch.set_num_threads(cfg.threads)

    pairs = find_recordings(folder)
    if minutes is not None:
        keep, total = [], 0.0
        for p, t in pairs:
            if total >= minutes * 60:
                break
            import soundfile as sf
            total += sf.info(str(p)).duration
            keep.append((p, t))
        pairs = keep
    log(f"aligning {len(pairs)} recordings to their transcripts with {base.name}")
    audio, labels, skipped, seconds = label_recordings(pairs, base, fc.sample_rate, fc.hop, log)
    speech_min = seconds / 60
    steps = cfg.steps or steps_for(speech_min)

    synth = None
    if synthetic is None:
        synthetic = [synthetic_corpus(log=log)]
    if synthetic:
        rows = [(Path(d), r["id"]) for d in synthetic for r in read_manifest(d)]
        if not rows:
            raise ValueError(f"the synthetic corpus folders {', '.join(map(str, synthetic))} hold no utterances")
        synth = _Examples(rows, replace(tcfg, stream_start_prob=0.25))
    ex = _Mixed(audio, labels, synth, tcfg, cfg)

    class_w = torch.ones(N_JOINT)
    class_w[CLOSED_CLASS] = cfg.closed_weight
    loss_fn = torch.nn.CrossEntropyLoss(weight=class_w, ignore_index=-1)
    params = [p for m in members for p in m.parameters() if p.requires_grad]
    start = [p.detach().clone() for p in params]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=0.0)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: min(1.0, (s + 1) / 20) * 0.5 * (1 + math.cos(math.pi * min(1.0, s / steps))))
    d = tcfg.delay_hops
    before = _agreement(members, weights, audio, labels, fc, d)
    log(f"{speech_min:.1f} min of speech, {len(skipped)} recording(s) skipped; {steps} steps of "
        f"{cfg.batch_size} sequences ({'with' if synth else 'without'} synthetic rehearsal)")
    rng = np.random.default_rng(cfg.seed)
    t_train, losses = time.time(), []
    for m in members:
        m.train()
    for step in range(steps):
        batch = [ex.make(rng) for _ in range(cfg.batch_size)]
        x = torch.from_numpy(np.stack([b[0] for b in batch]))
        y = torch.from_numpy(np.stack([b[1] for b in batch]).astype(np.int64))[:, : cfg.seq_hops - d]
        loss = 0.0
        for m in members:
            h0 = torch.zeros(1, len(batch), m.lstm.hidden_size)
            logits, _, _ = m(x, h0, h0)
            loss = loss + loss_fn(logits[:, d:].reshape(-1, N_JOINT), y.reshape(-1))
        pull = sum(((p - p0) ** 2).sum() for p, p0 in zip(params, start))
        total = loss + cfg.l2_init * pull
        opt.zero_grad()
        total.backward()
        torch.nn.utils.clip_grad_norm_(params, 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if (step + 1) % 10 == 0 or step + 1 == steps:
            el = time.time() - t_train
            eta = el / (step + 1) * (steps - step - 1)
            log(f"  step {step + 1}/{steps}  loss {np.mean(losses[-10:]):.3f}  pull {float(pull.detach()):.3f}  "
                f"{el / 60:.1f} min, about {eta / 60:.1f} min to go")
    after = _agreement(members, weights, audio, labels, fc, d)
    report = dict(adapted_from=meta.get("name"), base=str(base), recordings=len(pairs), skipped=skipped,
                  speech_min=round(speech_min, 2), steps=steps, settings=cfg.__dict__,
                  synthetic=[str(s) for s in synthetic or []], agreement_before=round(before, 4),
                  agreement_after=round(after, 4), wall_s=round(time.time() - t0),
                  created=time.strftime("%Y-%m-%d"))
    out = Path(out)
    name = name or out.stem
    import warnings
    warnings.filterwarnings("ignore", message="Exporting a model to ONNX with a batch_size")
    if len(members) == 1:
        export_onnx(members[0], tcfg, out, name, report, closed_gain)
    else:
        with tempfile.TemporaryDirectory(prefix="live2d-adapt-") as tmp:
            paths = []
            for k, m in enumerate(members):
                c = replace(tcfg, hidden_size=m.lstm.hidden_size)
                paths.append(Path(tmp) / f"member{k}.onnx")
                export_onnx(m, c, paths[-1], f"{name}.member{k}", report, closed_gain)
            ensemble_onnx(paths, out, name, closed_gain, weights)
    from .train import _set_meta
    import onnx
    if synth is not None and cfg.calibrate:
        # Fine-tuning on one voice moves the closed mouth's probabilities, so the starting
        # model's closure factor no longer gives the same share of closures: the factor is
        # set so that on synthetic speech (other voices) the adapted model closes the lips as
        # often as the starting model did.
        wavs = [d / f"{u}.wav" for d, u in synth.corpora[:: max(1, len(synth.corpora) // 30)][:30]]
        closed_gain = calibrate_closed_gain(base, out, wavs, closed_gain)
        report["closed_gain"] = round(closed_gain, 3)
        log(f"closure factor {closed_gain:.2f} (the starting model's closure rate on synthetic speech)")
    m = onnx.load(str(out))
    rec = json.loads(_meta_of(m)["training"])
    _set_meta(m, {"closed_gain": repr(float(closed_gain)),
                  "training": json.dumps(rec if len(members) == 1 else {**rec, "adapt": report})})
    onnx.save(m, str(out))
    log(f"agreement with the aligned labels {100 * before:.1f} % -> {100 * after:.1f} %; "
        f"wrote {out} in {(time.time() - t0) / 60:.1f} min")
    return report


def _closure_rates(model_path, wavs, gains) -> np.ndarray:
    """Share of 24 fps frames the model shows closed (Rhubarb A) at each closure factor."""
    from live2d_sync.engine.lipsync import track_file
    from live2d_sync.engine.model import VisemeModel
    from live2d_sync.engine.timeline import TimelineConfig
    from live2d_sync.engine.visemes import CLOSED, MOUTH_SETS

    m = VisemeModel(model_path)
    closed = MOUTH_SETS["rhubarb"].index(CLOSED["rhubarb"])
    out = []
    for g in gains:
        n = c = 0
        for w in wavs:
            v = track_file(w, 24, "rhubarb", m, TimelineConfig(closed_gain=g), check_silent=False).viseme
            n, c = n + len(v), c + int((v == closed).sum())
        out.append(c / max(1, n))
    return np.array(out)


def calibrate_closed_gain(base, adapted, wavs, base_gain: float) -> float:
    """The closure factor at which ``adapted`` shows as many closed frames on ``wavs`` as
    ``base`` does at ``base_gain`` (interpolated on a log grid; the rate rises with the factor)."""
    target = float(_closure_rates(base, wavs, [base_gain])[0])
    gains = base_gain * np.exp(np.linspace(np.log(0.4), np.log(2.0), 9))
    rates = _closure_rates(adapted, wavs, gains)
    if target <= rates[0]:
        return float(gains[0])
    if target >= rates[-1]:
        return float(gains[-1])
    j = int(np.searchsorted(rates, target))      # rates[j-1] < target <= rates[j]
    w = (target - rates[j - 1]) / max(1e-12, rates[j] - rates[j - 1])
    return float(np.exp(np.log(gains[j - 1]) + w * (np.log(gains[j]) - np.log(gains[j - 1]))))


def _agreement(members, weights, audio, labels, fc, d) -> float:
    """Share of the performer's labelled hops where the ensemble's best class is the label
    (clean audio, one stream; the training data itself, so only a sanity check)."""
    f = compute_features(audio, fc)
    x = torch.from_numpy(np.concatenate([f, np.repeat(f[-1:], d, 0)]))[None]
    probs = 0.0
    with torch.no_grad():
        for m, w in zip(members, weights):
            m.eval()
            h = torch.zeros(1, 1, m.lstm.hidden_size)
            logits, _, _ = m(x, h, h)
            probs = probs + w * torch.softmax(logits[0, d:], -1)
            m.train()
    pred = probs.argmax(-1).numpy()[:len(labels)]
    y = labels[:len(pred)]
    ok = y >= 0
    return float((pred[ok] == y[ok]).mean()) if ok.any() else float("nan")


def main_progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)
