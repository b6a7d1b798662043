"""docs/img/speed_by_hour.png: issue 25's two figures against the machine's speed, from the JSON
lines `python benchmarks/speed_by_hour.py --out F` writes.

    python docs/img/make_speed_plot.py docs/img/speed_by_hour/2026-12-25f.jsonl \
        --before docs/img/speed_by_hour/2026-12-25d.jsonl docs/img/speed_by_hour/2026-12-25e.jsonl

``--before``: another release's samples, drawn in grey behind this one's (``--before-label``
names them when they are another machine's, as for ``speed_by_hour_zen3.png``:

    python docs/img/make_speed_plot.py docs/img/speed_by_hour/2026-12-25g.jsonl \
        --before docs/img/speed_by_hour/2026-12-25f.jsonl --before-label "Zen 5 EPYC, fifth session" \
        --title "2.4 GHz Zen 3 EPYC" --out docs/img/speed_by_hour_zen3.png
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from make_load_plot import TARGET_CPU_MS  # noqa: E402  (issue 25's target, one place for both plots)

HERE = Path(__file__).resolve().parent
TARGET_EXPORT_X = 800.0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("samples", nargs="+", help="JSON lines files")
    ap.add_argument("--before", nargs="*", default=[], help="the release before's JSON lines files")
    ap.add_argument("--before-label", default="the release before", help="what the grey samples are")
    ap.add_argument("--title", default="", help="the machine, for the plot's title")
    ap.add_argument("--out", default=str(HERE / "speed_by_hour.png"))
    args = ap.parse_args(argv)

    def read(paths):
        return [json.loads(line) for p in paths for line in Path(p).read_text().splitlines() if line.strip()]

    recs, before = read(args.samples), read(args.before)
    fig, (ax_load, ax_exp) = plt.subplots(1, 2, figsize=(11, 4.2))

    def rate_of(rs):
        # A sample's rate: the mean of its three readings (before the exports, before the load,
        # after it); the bars span the three, since the rate moves within seconds.
        return [(r["gflops_before"] + r["load_gflops"] + r["gflops_after"]) / 3 for r in rs]

    if before:
        old = rate_of(before)
        ax_load.plot(old, [r["load_ms_per_stream_s"] for r in before], "o", color="0.75", ms=4,
                     label=args.before_label)
        ax_exp.plot(old, [r["export_x_with_pauses"] for r in before], "o", color="0.75", ms=4,
                    label=f"{args.before_label}: medians, both kinds")
        ax_exp.plot(old, [r["export_x_without_pauses"] for r in before], "o", color="0.75", ms=4)
    reads = [(r["gflops_before"], r["load_gflops"], r["gflops_after"]) for r in recs]
    rate = rate_of(recs)
    span = [[x - min(g) for x, g in zip(rate, reads)], [max(g) - x for x, g in zip(rate, reads)]]
    ax_load.errorbar(rate, [r["load_ms_per_stream_s"] for r in recs], xerr=span, fmt="o", capsize=2,
                     label="40 streams, each with a watcher")
    ax_load.axhline(TARGET_CPU_MS, color="grey", lw=0.8, ls=":")
    ax_load.text(ax_load.get_xlim()[0], TARGET_CPU_MS, " target 6 ms", va="bottom", fontsize=8, color="grey")
    ax_load.set(ylabel="server CPU ms per stream-second", title="Live: bench_load.py --n 40 --seconds 20")
    ax_load.set_ylim(bottom=0)
    for key, label in (("export_x_with_pauses", "with its pauses"), ("export_x_without_pauses", "pauses taken out")):
        line, = ax_exp.plot(rate, [r[key] for r in recs], "o", label=f"{label}: median of 3 runs")
        ax_exp.plot(rate, [r[key + "_best"] for r in recs], "o", color=line.get_color(), markerfacecolor="white",
                    label=f"{label}: fastest of 3 (bench_export.py's figure)")
    ax_exp.axhline(TARGET_EXPORT_X, color="grey", lw=0.8, ls=":")
    ax_exp.text(ax_exp.get_xlim()[0], TARGET_EXPORT_X, " target 800x", va="bottom", fontsize=8, color="grey")
    ax_exp.set(ylabel="x real time (whole process, CPU)", title="Export: 10 minutes of speech, json")
    ax_exp.set_ylim(bottom=0)
    for ax in (ax_load, ax_exp):
        ax.set_xlabel("the machine's float32 matrix product, GFLOP per CPU s (mean of 3 readings)", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="lower right")
    first, last = recs[0]["time"], recs[-1]["time"]
    also = f"; grey: {len(before)} samples, {args.before_label}" if before else ""
    where = f"{args.title}, " if args.title else ""
    fig.suptitle(f"python benchmarks/speed_by_hour.py: {len(recs)} samples, {first} to {last[-8:]} "
                 f"({where}2 cores, one code{also})", fontsize=9)
    fig.tight_layout()
    fig.savefig(args.out, dpi=110)
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
