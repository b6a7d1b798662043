"""How much ``live2d-sync adapt`` brings: adapted models beside the base model, streaming.

For each model, every clip of the folder is tracked (the streaming pipeline, as ``eval``) at
each closure factor of a grid; per clip and factor the scoring counts are kept, so a clip
bootstrap can pool any resample. Read at equal precision: the base model at its own factor
(the one stored in it) gives a closed-mouth precision P0; each adapted model's strict, ±1 and
closed recall are interpolated along its own factor curve where its precision is P0. The
bootstrap resamples the clips with replacement (1000 times by default), recomputes both on
the same resample, and reports the 95 % interval of the difference.

    python benchmarks/adapt_eval.py data/lj_odd --model shipped --model data/adapt_all.onnx

Two-fold (each half scored by the model adapted on the other, pooled into one bootstrap over
all the clips; the base model is scored on every fold's folder):

    python benchmarks/adapt_eval.py --model shipped --fold data/lj_odd data/adapt_even.onnx \
        --fold data/lj_even data/adapt_odd.onnx
"""
from __future__ import annotations

import argparse
import json
import math
import sys

import numpy as np

from live2d_sync.engine.lipsync import track_file
from live2d_sync.engine.model import VisemeModel, shipped_model_path
from live2d_sync.engine.timeline import TimelineConfig
from live2d_sync.engine.visemes import CLOSED, MOUTH_SETS, read_phones
from live2d_sync.training.evaluate import Counts, eval_rows, truth_frames

FIELDS = ("frames", "strict", "tol1", "closed_truth", "closed_pred", "closed_hit", "closed_hit1")


def clip_counts(d, model, gains, mouth_set="rhubarb", fps=24) -> np.ndarray:
    """(clips, gains, len(FIELDS)) counts."""
    from pathlib import Path

    d = Path(d)
    rows = eval_rows(d)
    names = MOUTH_SETS[mouth_set]
    closed = names.index(CLOSED[mouth_set])
    out = np.zeros((len(rows), len(gains), len(FIELDS)))
    for i, r in enumerate(rows):
        dur = float(r["duration_s"]) * 1000
        truth = truth_frames(read_phones(d / f"{r['id']}.phones.tsv"), dur, fps, mouth_set)
        for j, g in enumerate(gains):
            tr = track_file(d / f"{r['id']}.wav", fps, mouth_set, model, TimelineConfig(closed_gain=g),
                            check_silent=False)
            pred = np.zeros(len(truth), np.int64)
            n = min(len(truth), len(tr.viseme))
            pred[:n] = tr.viseme[:n]
            c = Counts(len(names)).add(truth, pred, closed, dur / 1000)
            out[i, j] = [getattr(c, k) for k in FIELDS]
    return out


def metrics(c: np.ndarray) -> dict:
    """Pooled counts (..., FIELDS) -> metrics."""
    f = {k: c[..., i] for i, k in enumerate(FIELDS)}
    with np.errstate(invalid="ignore", divide="ignore"):
        return dict(strict=f["strict"] / f["frames"], tol1=f["tol1"] / f["frames"],
                    closed_R=f["closed_hit"] / f["closed_truth"], closed_R1=f["closed_hit1"] / f["closed_truth"],
                    closed_P=f["closed_hit"] / f["closed_pred"])


def at_precision(m: dict, level: float) -> dict | None:
    """Metrics interpolated along the factor grid where closed_P == level (precision falls as
    the factor rises; the first straddling pair from the lowest factor up)."""
    p = m["closed_P"]
    for j in range(len(p) - 1):
        a, b = p[j], p[j + 1]
        if math.isnan(a) or math.isnan(b) or a == b:
            continue
        if (a - level) * (b - level) <= 0:
            w = (level - a) / (b - a)
            return {k: v[j] + w * (v[j + 1] - v[j]) for k, v in m.items()}
    return None


def compare(base: np.ndarray, other: np.ndarray, j0: int, idx=None) -> dict | None:
    """Difference (other at base's precision) - (base at factor j0) on the clips idx."""
    b = base[idx].sum(0) if idx is not None else base.sum(0)
    o = other[idx].sum(0) if idx is not None else other.sum(0)
    mb, mo = metrics(b), metrics(o)
    ref = {k: v[j0] for k, v in mb.items()}
    at = at_precision(mo, ref["closed_P"])
    if at is None:
        return None
    return {k: at[k] - ref[k] for k in ("strict", "tol1", "closed_R", "closed_R1")} | {"P": ref["closed_P"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("dir", nargs="?")
    ap.add_argument("--model", action="append", required=True, help="'shipped' or a path; the first is the base")
    ap.add_argument("--fold", nargs=2, action="append", metavar=("DIR", "MODEL"), default=[],
                    help="score MODEL on DIR (repeatable): the folds pool into one adapted row")
    ap.add_argument("--gains", default="0.7,0.85,1.0,1.11,1.25,1.45,1.7,2.0,2.5,3.2")
    ap.add_argument("--boot", type=int, default=1000)
    ap.add_argument("--mouth-set", default="rhubarb")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    gains = [float(g) for g in a.gains.split(",")]
    if a.fold and (a.dir or len(a.model) != 1):
        ap.error("--fold takes the base --model only, and no DIR")
    if not a.fold and not a.dir:
        ap.error("DIR or --fold is needed")
    models = [VisemeModel(str(shipped_model_path()) if m == "shipped" else m) for m in a.model]
    folds = [(d, VisemeModel(m)) for d, m in a.fold]
    base_gain = models[0].info.closed_gain
    gains = sorted(set(gains) | {m.info.closed_gain for m in models + [m for _, m in folds]})
    j0 = gains.index(base_gain)
    if folds:
        # One pooled row: each fold's clips scored by its own model. The folds' stored factors
        # differ, so the pooled row has none of its own (its "stored factor" row is the first fold's).
        a.model.append(f"adapted, {len(folds)} folds")
        models.append(folds[0][1])
        counts = [np.concatenate([clip_counts(d, models[0], gains, a.mouth_set) for d, _ in folds]),
                  np.concatenate([clip_counts(d, m, gains, a.mouth_set) for d, m in folds])]
        a.dir = " + ".join(d for d, _ in a.fold)
    else:
        counts = [clip_counts(a.dir, m, gains, a.mouth_set) for m in models]
    stored = [m.info.closed_gain for m in models]
    rng = np.random.default_rng(0)
    n = counts[0].shape[0]
    boots = [rng.integers(0, n, n) for _ in range(a.boot)]
    out = {"dir": a.dir, "gains": gains, "base_gain": base_gain, "models": {}}
    mb = metrics(counts[0].sum(0))
    print("| model | strict % | ±1 % | closed R % | closed R±1 % | at closed P % | Δ strict (95 %) | Δ ±1 (95 %) | Δ closed R (95 %) |")
    print("|---|---|---|---|---|---|---|---|---|")
    print(f"| {a.model[0]} (factor {base_gain:g}) | " + " | ".join(f"{100 * mb[k][j0]:.1f}" for k in ("strict", "tol1", "closed_R", "closed_R1", "closed_P")) + " | | | |")
    for name, c, g_own in zip(a.model[1:], counts[1:], stored[1:]):
        d0 = compare(counts[0], c, j0)
        mo = metrics(c.sum(0))
        at = at_precision(mo, mb["closed_P"][j0])
        diffs = [compare(counts[0], c, j0, idx) for idx in boots]
        diffs = [x for x in diffs if x is not None]
        ci = {k: (np.percentile([x[k] for x in diffs], 2.5), np.percentile([x[k] for x in diffs], 97.5))
              for k in ("strict", "tol1", "closed_R")} if diffs else {}
        def fmt(k):
            if not d0 or k not in ci:
                return "–"
            return f"{100 * d0[k]:+.1f} ({100 * ci[k][0]:+.1f}..{100 * ci[k][1]:+.1f})"
        row = " | ".join(f"{100 * at[k]:.1f}" for k in ("strict", "tol1", "closed_R", "closed_R1", "closed_P")) if at else "– | – | – | – | –"
        print(f"| {name} | {row} | {fmt('strict')} | {fmt('tol1')} | {fmt('closed_R')} |")
        same = {k: float(v[j0]) for k, v in mo.items()}
        own = {k: float(v[gains.index(g_own)]) for k, v in mo.items()}
        out["models"][name] = {"at_base_precision": at and {k: float(v) for k, v in at.items()},
                               "at_base_factor": same, "at_stored_factor": own, "stored_factor": g_own,
                               "diff": d0,
                               "ci95": {k: [float(x) for x in v] for k, v in ci.items()}, "boot_valid": len(diffs)}
        print(f"|   {name} at the base's factor {base_gain:g} | " + " | ".join(f"{100 * same[k]:.1f}" for k in ("strict", "tol1", "closed_R", "closed_R1", "closed_P")) + " | | | |")
        print(f"|   {name} at its stored factor {g_own:.2f} | " + " | ".join(f"{100 * own[k]:.1f}" for k in ("strict", "tol1", "closed_R", "closed_R1", "closed_P")) + " | | | |")
    out["base"] = {k: float(v[j0]) for k, v in mb.items()}
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
