"""Draws the plots of README.md and docs/ from the figures those pages give.

Every number below is copied from the tables of docs/model.md and docs/performance.md (nothing
is measured here), so a plot and its table always say the same thing. Run it again after
changing a table:

    python docs/img/make_plots.py

It writes PNGs beside this file.
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

OUT = Path(__file__).resolve().parent
BLUE, ORANGE, GREEN, GREY, RED, PURPLE = "#1f77b4", "#ff7f0e", "#2ca02c", "#7f7f7f", "#d62728", "#9467bd"

plt.rcParams.update({"font.size": 10, "axes.spines.top": False, "axes.spines.right": False,
                     "axes.grid": True, "grid.alpha": 0.3, "savefig.dpi": 130})


def closure_tradeoff() -> None:
    """docs/model.md, closure factor sweep of v6 on real_dev (Rhubarb set), and README."""
    # factor: (strict, ±1, closed R±1, closed P)
    grid = {0.6: (69.2, 79.6, 45.5, 55.7), 0.8: (69.3, 79.5, 53.5, 53.2), 1.0: (68.9, 79.1, 62.3, 47.7),
            1.1: (68.8, 78.9, 65.1, 45.8), 1.2: (68.6, 78.7, 66.3, 43.7), 1.3: (68.5, 78.5, 67.6, 42.4),
            1.5: (68.3, 78.1, 70.9, 40.1), 2.0: (67.5, 77.1, 75.2, 35.1), 2.5: (66.6, 76.1, 77.3, 32.1)}
    fine = {1.09: (64.6, 45.8), 1.10: (65.1, 45.8), 1.11: (65.1, 45.5), 1.12: (65.3, 45.2), 1.13: (65.7, 44.9),
            1.15: (65.9, 44.2)}  # 1.15: the model's factor since 2026-12-21 (eval/v6_115)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4.4), gridspec_kw={"width_ratios": [1.25, 1]})

    a.fill_between([65, 80], 45, 60, color=GREEN, alpha=0.10, lw=0)
    a.text(78.6, 58.8, "both closure floors met", ha="right", va="top", color=GREEN, fontsize=9)
    a.axvline(65, color=GREEN, lw=1, ls="--")
    a.axhline(45, color=GREEN, lw=1, ls="--")
    f = sorted(grid)
    a.plot([grid[k][2] for k in f], [grid[k][3] for k in f], "-o", color=BLUE, ms=4,
           label="v6 at closure factors 0.6 to 2.5")
    for k in f:
        if k in (1.1, 1.2):
            continue
        a.annotate(f"{k:g}", (grid[k][2], grid[k][3]), textcoords="offset points", xytext=(5, 3),
                   fontsize=8, color=BLUE)
    a.plot(fine[1.15][0], fine[1.15][1], "*", color=BLUE, ms=14, mec="k", mew=0.6,
           label="v6 as shipped (1.15, chosen on held-out synthetic voices)", zorder=5)
    a.plot(fine[1.11][0], fine[1.11][1], "o", color=BLUE, ms=7, mfc="none", mew=1.5,
           label="v6 at 1.11 (its factor until 2026-12-21)", zorder=5)
    a.plot(64.0, 45.0, "D", color=ORANGE, ms=8, mec="k", mew=0.6,
           label="Rhubarb Lip Sync 1.14, offline, with transcript")
    a.plot(56.2, 49.0, "s", color=ORANGE, ms=7, mfc="none", mew=1.5,
           label="Rhubarb (WebAssembly port), with transcript")
    a.plot(65.7, 43.7, "^", color=GREY, ms=7, label="v5 at its factor (1.2)")
    a.plot(67.4, 40.8, "v", color=GREY, ms=7, label="v4 at its factor (1.5)")
    a.set_xlim(44, 80)
    a.set_ylim(16, 60)
    a.set_xlabel("closures found within a frame (closed R±1, %)")
    a.set_ylabel("closed mouths shown that are right (closed P, %)")
    a.set_title("Closures: found against right")
    a.legend(fontsize=8, loc="lower left", framealpha=0.9)

    b.plot(f, [grid[k][1] for k in f], "-o", color=BLUE, ms=4, label="v6, ±1")
    b.plot(f, [grid[k][0] for k in f], "-s", color=PURPLE, ms=4, label="v6, strict")
    b.axhline(78.2, color=ORANGE, lw=1.2, ls="--", label="Rhubarb ±1 (78.2)")
    b.axhline(62.2, color=ORANGE, lw=1.2, ls=":", label="Rhubarb strict (62.2)")
    b.axvline(1.15, color=BLUE, lw=1, ls="--")
    b.text(1.18, 73.5, "shipped\n1.15", color=BLUE, fontsize=8)
    b.set_xlabel("closure factor (--closed-gain)")
    b.set_ylabel("frames right (%)")
    b.set_ylim(60, 82)
    b.set_title("Every frame: accuracy against the factor")
    b.legend(fontsize=8, loc="lower left", framealpha=0.9)
    fig.suptitle("v6 on the developer pack (38 real clips, Rhubarb mouth set, 24 fps)", fontsize=11)
    fig.tight_layout()
    fig.savefig(OUT / "closure_tradeoff.png")
    plt.close(fig)


def lookahead_accuracy() -> None:
    """docs/performance.md, lookahead against accuracy (128 units, 600 steps, v1's timeline)."""
    la = [52.5, 72.5, 102.5]
    rows = {"Rhubarb ±1": ([74.5, 76.1, 76.9], BLUE, "-o"),
            "Rhubarb strict": ([63.2, 65.0, 65.3], PURPLE, "-s"),
            "canonical ±1": ([66.4, 68.0, 67.3], GREEN, "-o"),
            "canonical strict": ([55.9, 58.0, 56.8], ORANGE, "-s"),
            "Rhubarb closed R±1": ([39.8, 43.4, 41.7], GREY, "--^")}
    fig, ax = plt.subplots(figsize=(7, 4.2))
    for name, (ys, c, st) in rows.items():
        ax.plot(la, ys, st, color=c, label=name)
    ax.axvline(72.5, color=RED, lw=1, ls="--")
    ax.text(74, 52, "shipped: model delay 2 hops,\n72.5 ms at 16 kHz", color=RED, fontsize=8, va="top")
    ax.set_xticks(la, ["52.5 ms\n(delay 0)", "72.5 ms\n(delay 2)", "102.5 ms\n(delay 5)"])
    ax.set_xlabel("algorithmic lookahead (model delay in 10 ms hops)")
    ax.set_ylabel("% of frames (closures: % found)")
    ax.set_ylim(22, 82)
    ax.set_title("Lookahead against accuracy (same recipe at each delay; real_dev)")
    ax.legend(fontsize=8, loc="lower right", ncol=2)
    fig.tight_layout()
    fig.savefig(OUT / "lookahead_accuracy.png")
    plt.close(fig)


def export_speed() -> None:
    """docs/performance.md, export speed against the processor's matrix-product rate."""
    # (machine line GFLOP per CPU second, json lo, json hi, frames lo, frames hi, label)
    # v4, v5 and v6 share one graph (two LSTMs of 160 units), so they cost the same.
    runs = [
        (92, 679, 752, 650, 723, "v4"), (92, 574, 685, 630, 700, "v4 (2026-12-15)"),
        (34, 294, 314, 282, 309, "v4"), (25, 271, 282, 256, 273, "v4"),
        (35, 266, 266, 259, 265, "v4"), (35, 283, 283, 275, 275, "v4"),
        (34.5, 273, 275, 254, 264, "v4, voice-level passes"),
        (32.5, 265, 265, 250, 250, "v6"), (32.5, 234, 234, 250, 250, "v5"), (36, 280, 280, 270, 270, "v6"),
        (113.5, 898, 903, 851, 882, "v6"),
    ]
    fig, ax = plt.subplots(figsize=(7.5, 4.6))
    for i, (g, jl, jh, fl, fh, _label) in enumerate(runs):
        ax.errorbar(g - 0.8, (jl + jh) / 2, yerr=[[(jh - jl) / 2]], fmt="o", color=BLUE, ms=6, capsize=3,
                    label="json" if i == 0 else None)
        ax.errorbar(g + 0.8, (fl + fh) / 2, yerr=[[(fh - fl) / 2]], fmt="s", color=PURPLE, ms=5, capsize=3,
                    label="frames" if i == 0 else None)
    ax.plot(25, 373, "o", color=BLUE, mfc="none", ms=7, mew=1.5, label="one member alone, json")
    ax.plot(25, 356, "s", color=PURPLE, mfc="none", ms=6, mew=1.5, label="one member alone, frames")
    ax.axhline(500, color=RED, ls="--", lw=1.2)
    ax.text(60, 515, "500x floor", color=RED, fontsize=9)
    ax.axhline(1000, color=GREY, ls=":", lw=1.2)
    ax.text(60, 1015, "1000x aim", color=GREY, fontsize=9)
    ax.annotate("2.0 GHz EPYC\n(v4, v5, v6)", (33, 300), xytext=(40, 150), fontsize=8,
                arrowprops={"arrowstyle": "->", "color": GREY})
    ax.annotate("v4's machine", (92, 700), xytext=(70, 800), fontsize=8,
                arrowprops={"arrowstyle": "->", "color": GREY})
    ax.annotate("2.6 GHz EPYC (v6)", (113.5, 880), xytext=(85, 950), fontsize=8,
                arrowprops={"arrowstyle": "->", "color": GREY})
    ax.set_xlim(15, 125)
    ax.set_ylim(0, 1100)
    ax.set_xlabel("machine line: numpy float32 matrix product, GFLOP per CPU second (one thread)")
    ax.set_ylabel("export speed, x real time (whole process)")
    ax.set_title("Offline export of 10 minutes of speech, by processor")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(OUT / "export_speed.png")
    plt.close(fig)


def load() -> None:
    """docs/performance.md, server load: p95 latency against streams."""
    fig, ax = plt.subplots(figsize=(7, 4.2))
    ax.plot([75, 90, 100], [93.3, 133.5, 152.7], "-o", color=BLUE,
            label="an earlier 2-core machine, thread engine (v2)")
    ax.plot([30, 40], [98.6, 153.7], "-s", color=ORANGE, label="2.0 GHz EPYC, 2 cores, thread engine (default)")
    ax.plot([50, 60], [131.5, 159.4], "-^", color=GREEN, label="2.0 GHz EPYC, 2 cores, --engine process")
    ax.axhline(150, color=RED, ls="--", lw=1.2)
    ax.text(22, 153, "pass: p95 ≤ 150 ms", color=RED, fontsize=9)
    ax.set_xlim(20, 105)
    ax.set_ylim(60, 180)
    ax.set_xlabel("streams at once (each a publisher paced in real time, with a watcher)")
    ax.set_ylabel("p95 latency (ms)")
    ax.set_title("Server load: benchmarks/bench_load.py (nothing lost in any run)")
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(OUT / "load.png")
    plt.close(fig)


def quiet_recordings() -> None:
    """docs/model.md, the developer pack scaled down by 10 to 40 dB."""
    db = [0, 10, 20, 30, 40]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    series = [("v4, timeline before the voice-level passes", GREY, "--o",
               [78.1, 77.1, 67.8, 48.4, 25.7], [66.1, 63.8, 29.5, 0.8, 0.0]),
              ("v4, silence read against the voice only", ORANGE, "-.s",
               [None, None, 76.7, 74.2, 70.8], [None, None, 60.8, 56.0, 55.8]),
              ("v4, default timeline", GREEN, "-^",
               [78.4, 78.4, 77.0, 75.4, 74.8], [67.4, 66.9, 63.2, 61.3, 62.1]),
              ("v6 at 1.11 (its factor until 2026-12-21), default timeline", BLUE, "-o",
               [78.9, 78.8, 77.5, 76.3, 76.0], [65.1, 64.2, 59.8, 60.0, 58.1])]
    for name, c, st, pm1, rpm1 in series:
        xs = [d for d, v in zip(db, pm1) if v is not None]
        a.plot(xs, [v for v in pm1 if v is not None], st, color=c, label=name)
        b.plot(xs, [v for v in rpm1 if v is not None], st, color=c, label=name)
    a.set_ylabel("Rhubarb ±1 (%)")
    b.set_ylabel("closures found within a frame (closed R±1, %)")
    b.axhline(65, color=RED, ls=":", lw=1)
    for ax in (a, b):
        ax.set_xlabel("recording level, dB under the pack's own")
        ax.set_xticks(db)
    a.set_ylim(0, 85)
    b.set_ylim(-2, 75)
    a.legend(fontsize=8, loc="lower left")
    fig.suptitle("Quiet recordings: the developer pack scaled down and written as 16-bit WAV", fontsize=11)
    fig.tight_layout()
    fig.savefig(OUT / "quiet_recordings.png")
    plt.close(fig)


def by_label_source() -> None:
    """docs/model.md, Rhubarb and v6 on the developer pack split by who labelled the clips."""
    groups = ["32 LJSpeech\n(pocketsphinx labels)", "4 MFA\n(MFA's alignment)", "2 praatIO\n(praatIO's tiers)"]
    measures = ["strict", "±1", "closed R±1", "closed P"]
    rh = [[66.9, 81.9, 66.6, 49.6], [56.4, 68.5, 18.0, 44.4], [71.6, 83.8, 50.0, 25.0]]
    v6 = [[70.0, 80.1, 63.6, 47.3], [65.0, 75.0, 73.0, 37.2], [73.0, 79.7, 100.0, 30.8]]  # at 1.15
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.8), sharey=True)
    w = 0.38
    for ax, g, r, v in zip(axes, groups, rh, v6):
        xs = range(len(measures))
        ax.bar([x - w / 2 for x in xs], r, w, color=ORANGE, label="Rhubarb (WebAssembly port)")
        ax.bar([x + w / 2 for x in xs], v, w, color=BLUE, label="v6 (factor 1.15)")
        ax.set_xticks(list(xs), measures, fontsize=8)
        ax.set_title(g, fontsize=9)
        ax.set_ylim(0, 105)
    axes[0].set_ylabel("%")
    axes[0].legend(fontsize=8, loc="upper left")
    fig.suptitle("Rhubarb set, by who labelled the clips", fontsize=11)
    fig.tight_layout()
    fig.savefig(OUT / "by_label_source.png")
    plt.close(fig)


if __name__ == "__main__":
    for draw in (closure_tradeoff, lookahead_accuracy, export_speed, load, quiet_recordings, by_label_source):
        draw()
    print("wrote closure_tradeoff.png, lookahead_accuracy.png, export_speed.png, load.png,",
          "quiet_recordings.png and by_label_source.png in", OUT.name + "/")
