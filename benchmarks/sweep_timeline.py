"""Sweep the timeline's decision settings on corpus folders: the closure factor, the noise
filter's lengths and the minimum hold (issue 26).

Every point is scored by :func:`live2d_sync.training.evaluate.evaluate_dir` (the streaming
pipeline, the eval's numbers) with ``dataclasses.replace(TimelineConfig(), ...)``. None of
these settings touches what the LSTM sees, so the model's output is computed once per clip
and reused (a cache keyed on the exact input and state; every value is the one a fresh run
gives).

    python benchmarks/sweep_timeline.py DIR [DIR ...] --gains 0.8,0.9,1,1.11 \
        --filter-hops 3 --closed-filter-hops 2 --min-hold-ms 50 [--fps 24] [--json OUT.json]

Each list is a grid axis; every combination is scored in both mouth sets. Prints one markdown
row per point and set.
"""
from __future__ import annotations

import argparse
import hashlib
import itertools
import json
import sys
import time
from dataclasses import replace

import numpy as np

from live2d_sync.engine.model import VisemeModel, load_model
from live2d_sync.engine.timeline import TimelineConfig
from live2d_sync.training.evaluate import METRICS, evaluate_dir


class CachedModel(VisemeModel):
    """The shipped (or given) model with its outputs remembered by exact input and state."""

    def __init__(self, model: VisemeModel):  # noqa: super().__init__ not called: a view of model
        self.__dict__.update(model.__dict__)
        self._inner = model
        self._cache: dict[bytes, tuple] = {}
        self.hits = self.misses = 0

    def run(self, features, state):
        x = np.ascontiguousarray(features, np.float32)
        key = hashlib.sha1(x.tobytes() + str(x.shape).encode() + state[0].tobytes() + state[1].tobytes()).digest()
        hit = self._cache.get(key)
        if hit is None:
            self.misses += 1
            probs, (h, c) = self._inner.run(x, state)
            hit = self._cache[key] = (probs, h, c)
        else:
            self.hits += 1
        probs, h, c = hit
        return probs.copy(), (h.copy(), c.copy())


def floats(s: str) -> list[float]:
    return [float(v) for v in s.split(",") if v]


def ints(s: str) -> list[int]:
    return [int(v) for v in s.split(",") if v]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--gains", type=floats, default=[1.11])
    ap.add_argument("--filter-hops", type=ints, default=[TimelineConfig.filter_hops])
    ap.add_argument("--closed-filter-hops", type=ints, default=[TimelineConfig.closed_filter_hops])
    ap.add_argument("--min-hold-ms", type=ints, default=[TimelineConfig.min_hold_ms],
                    help="0 turns the hold off")
    ap.add_argument("--fps", type=int, default=24)
    ap.add_argument("--mouth-sets", default="rhubarb,canonical")
    ap.add_argument("--model", default=None)
    ap.add_argument("--json", default=None, help="write every row here")
    args = ap.parse_args(argv)

    model = CachedModel(load_model(args.model))
    sets = tuple(args.mouth_sets.split(","))
    rows = []
    print("| dir | set | factor | filter | closed filter | hold ms | strict % | ±1 % | closed R % | "
          "closed R±1 % | closed P % | trans. ratio |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for d in args.dirs:
        for g, fh, cfh, hold in itertools.product(args.gains, args.filter_hops, args.closed_filter_hops,
                                                  args.min_hold_ms):
            cfg = replace(TimelineConfig(), closed_gain=g, filter_hops=fh, closed_filter_hops=cfh,
                          min_hold=hold > 0, min_hold_ms=max(1, hold))
            t0 = time.time()
            res = evaluate_dir(d, sets, args.fps, model, timeline=cfg)
            for ms in sets:
                m = res[ms]["overall"]
                rows.append(dict(dir=d, set=ms, gain=g, filter_hops=fh, closed_filter_hops=cfh,
                                 min_hold_ms=hold, fps=args.fps, **{k: m[k] for k in METRICS}))
                print(f"| {d} | {ms} | {g:g} | {fh} | {cfh} | {hold} | " +
                      " | ".join(f"{100 * m[k]:.1f}" for k in METRICS if k != "trans_ratio") +
                      f" | {m['trans_ratio']:.2f} |", flush=True)
            print(f"<!-- {time.time() - t0:.1f} s, cache {model.hits} hits / {model.misses} misses -->",
                  file=sys.stderr, flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
