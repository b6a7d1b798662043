"""docs/img/load_cpu.png: server CPU per stream-second and p95 latency against N, from the JSON
files `python benchmarks/bench_load.py --json F` writes.

    python docs/img/make_load_plot.py LABEL=before.json LABEL=after.json ... [--out docs/img/load_cpu.png]
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = Path(__file__).resolve().parent
TARGET_P95_MS = 150.0
TARGET_CPU_MS = 6.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("runs", nargs="+", metavar="LABEL=FILE.json")
    ap.add_argument("--out", default=str(HERE / "load_cpu.png"))
    args = ap.parse_args(argv)
    fig, (ax_cpu, ax_p95) = plt.subplots(1, 2, figsize=(11, 4.2))
    for spec in args.runs:
        label, _, path = spec.partition("=")
        rows = sorted(json.loads(Path(path).read_text())["rows"], key=lambda r: r["n"])
        n = [r["n"] for r in rows]
        style = "--" if "before" in label else "-"
        line, = ax_cpu.plot(n, [r["server_ms_per_stream_s"] for r in rows], style, label=label)
        ax_p95.plot(n, [r["p95"] for r in rows], style, color=line.get_color(), label=label)
        # Filled: the run passed (p95 <= 150 ms, nothing lost); hollow: it did not, and the
        # server was behind, its pushes longer (which makes a stream-second cheaper).
        for ax, key in ((ax_cpu, "server_ms_per_stream_s"), (ax_p95, "p95")):
            for ok in (True, False):
                pts = [(r["n"], r[key]) for r in rows if bool(r.get("ok")) == ok]
                if pts:
                    ax.plot(*zip(*pts), "o", color=line.get_color(), markerfacecolor=line.get_color() if ok else "white")
        for r in rows:
            if r["lost"] or r["errors"]:
                ax_p95.annotate("lost", (r["n"], r["p95"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    ax_cpu.axhline(TARGET_CPU_MS, color="grey", lw=0.8, ls=":")
    lo, hi = ax_cpu.get_xlim()
    ax_cpu.text(lo + 0.45 * (hi - lo), TARGET_CPU_MS, "target 6 ms", va="top", fontsize=8, color="grey")
    ax_cpu.set(xlabel="live streams N (each with one watcher)", ylabel="server CPU ms per stream-second",
               title="Server CPU per live stream")
    ax_cpu.set_ylim(bottom=0)
    ax_p95.axhline(TARGET_P95_MS, color="grey", lw=0.8, ls=":")
    ax_p95.text(ax_p95.get_xlim()[1], TARGET_P95_MS, "p95 limit 150 ms ", ha="right", va="top", fontsize=8, color="grey")
    ax_p95.set(xlabel="live streams N (each with one watcher)", ylabel="p95 latency, ms (log scale)",
               title="Latency, audio sent to viseme received")
    ax_p95.set_yscale("log")
    for ax in (ax_cpu, ax_p95):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle("python benchmarks/bench_load.py --seconds 20 --all (2 cores); "
                 "filled: passed (p95 <= 150 ms, nothing lost), hollow: failed", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
