"""Re-make the pictures of docs/rigs.md from engine/rigs.py: python docs/img/make_rig_plots.py

rig_live2d.png    the 12 visemes on Live2D's open/form plane
rig_vowels.png, rig_ovr.png, rig_arkit.png    viseme x parameter heatmaps of the tables
rig_envelope.png  the follower's attack, release and closing on a made-up sequence
rig_clip.png      every rig's values over a real clip (LJ001-0001.wav)
"""
from __future__ import annotations

import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
ROOT = HERE.parents[1]
sys.path.insert(0, str(ROOT))

from live2d_sync.engine.rigs import RigFollower, frame_targets, rig_names, rig_track, table  # noqa: E402
from live2d_sync.engine.visemes import CANONICAL  # noqa: E402

CLIP = ROOT.parent / "shared" / "data" / "real_dev" / "LJ001-0001.wav"
SHOW_S = 4.0


def live2d_plane():
    t = table("live2d")
    fig, ax = plt.subplots(figsize=(6.4, 4.8), dpi=110)
    ax.axvline(0, color="0.85", lw=1)
    ax.scatter(t[:, 1], t[:, 0], s=60, c=t[:, 0], cmap="viridis", vmin=0, vmax=1, edgecolor="k", zorder=3)
    nudge = {"Neutral": (8, -12), "M": (8, 4), "F": (8, -2)}
    for v, (o, f) in zip(CANONICAL, t):
        ax.annotate(v, (f, o), xytext=nudge.get(v, (7, 3)), textcoords="offset points", fontsize=10)
    ax.set_xlim(-1.15, 1.15)
    ax.set_ylim(-0.06, 1.08)
    ax.set_xlabel("ParamMouthForm   (-1 pucker ... +1 smile)")
    ax.set_ylabel("ParamMouthOpenY   (0 shut ... 1 wide open)")
    ax.set_title("live2d rig: each viseme's target at full loudness")
    ax.text(-1.1, 1.0, "a frame's value is the\nprobability-weighted mean\nof these points;\nloudness scales OpenY",
            fontsize=8, va="top", color="0.3")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(HERE / "rig_live2d.png")
    plt.close(fig)


def heatmap(rig: str, width: float):
    t = table(rig)
    names = rig_names(rig)
    fig, ax = plt.subplots(figsize=(width, 4.6), dpi=110)
    im = ax.imshow(t, cmap="magma_r", vmin=0, vmax=1, aspect="auto")
    ax.set_xticks(range(len(names)), names, rotation=60 if len(names) > 6 else 0, ha="right" if len(names) > 6
                  else "center", fontsize=9)
    ax.set_yticks(range(len(CANONICAL)), CANONICAL, fontsize=9)
    for i in range(t.shape[0]):
        for j in range(t.shape[1]):
            if t[i, j]:
                ax.text(j, i, f"{t[i, j]:.2g}".lstrip("0") if t[i, j] < 1 else "1", ha="center", va="center",
                        fontsize=7, color="w" if t[i, j] > 0.55 else "k")
    ax.set_xlabel("parameter")
    ax.set_ylabel("viseme")
    ax.set_title(f"{rig} rig: target per viseme at full loudness")
    fig.colorbar(im, ax=ax, fraction=0.04, pad=0.02)
    fig.tight_layout()
    fig.savefig(HERE / f"rig_{rig}.png")
    plt.close(fig)


def envelope():
    fps = 24
    seq = ["Neutral"] * 3 + ["Ah"] * 6 + ["M"] * 2 + ["Ah"] * 5 + ["Ee"] * 5 + ["W-Oo"] * 5 + ["Neutral"] * 6
    p = np.array([np.eye(12)[CANONICAL.index(v)] for v in seq])
    i = np.where(np.array(seq) == "Neutral", 0.0, 1.0)
    x = frame_targets(p, i, "live2d")
    y = RigFollower("live2d", fps).run(p, i)
    k = np.arange(len(seq))
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 4.6), dpi=110, sharex=True)
    for ax, j, lab in ((axes[0], 0, "ParamMouthOpenY"), (axes[1], 1, "ParamMouthForm")):
        ax.step(k, x[:, j], where="mid", color="0.6", ls="--", label="target (static mapping)")
        ax.plot(k, y[:, j], "o-", ms=3, color="C0", label="RigFollower output")
        ax.set_ylabel(lab, fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].axhline(0.05, color="C3", lw=0.8, ls=":")
    axes[0].text(9.6, 0.1, "2-frame M: shut", fontsize=8, color="C3")
    axes[0].legend(fontsize=8, loc="upper right")
    axes[1].set_xticks(k, seq, rotation=90, fontsize=7)
    axes[1].set_xlabel(f"output frame at {fps} fps (the argmax viseme; one-hot, full loudness)")
    fig.suptitle("envelope: attack 30 ms, release 70 ms, closing 10 ms (causal, per frame)", fontsize=10)
    fig.tight_layout()
    fig.savefig(HERE / "rig_envelope.png")
    plt.close(fig)


def clip():
    from live2d_sync.engine.lipsync import track_file

    track = track_file(CLIP, 24)
    n = int(SHOW_S * track.fps)  # the first seconds: the whole clip is too dense to read
    t = (np.arange(n) + 0.5) / track.fps
    panels = [("live2d", ["ParamMouthOpenY", "ParamMouthForm"]), ("vowels", rig_names("vowels")),
              ("ovr", ["sil", "PP", "FF", "SS", "aa", "I", "O", "U"]),
              ("arkit", ["jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthSmileLeft",
                         "mouthRollLower"])]
    fig, axes = plt.subplots(len(panels) + 1, 1, figsize=(11, 10), dpi=100, sharex=True,
                             gridspec_kw={"height_ratios": [1.3, 1, 1, 1, 1]})
    ax = axes[0]
    ax.plot(t, track.intensity[:n], color="0.5", lw=1, label="intensity")
    ax.set_ylim(-0.05, 1.4)
    vis = track.viseme[:n].tolist()
    starts = [k for k in range(n) if k == 0 or vis[k] != vis[k - 1]]
    for j, k in enumerate(starts):
        ax.axvline(t[k] - 0.5 / track.fps, color="0.85", lw=0.6, zorder=0)
        ax.text(t[k] - 0.4 / track.fps, 1.06 + 0.15 * (j % 2), CANONICAL[vis[k]], fontsize=7)
    ax.set_ylabel("argmax viseme,\nintensity", fontsize=9)
    ax.set_title(f"rig values over the first {SHOW_S:g} s of {CLIP.name} (24 fps; the probabilities drive "
                 "them, not the argmax)", fontsize=10)
    for ax, (rig, show) in zip(axes[1:], panels):
        names, values = rig_track(track, rig)
        for name in show:
            ax.plot(t, values[:n, names.index(name)], lw=1.2, label=name)
        ax.set_ylabel(rig, fontsize=10)
        ax.legend(fontsize=7, ncol=len(show) if len(show) <= 5 else 5, loc="upper right", framealpha=0.8)
        ax.grid(alpha=0.25)
        lo = -1.05 if rig == "live2d" else -0.03
        ax.set_ylim(lo, 1.45)
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(HERE / "rig_clip.png")
    plt.close(fig)


if __name__ == "__main__":
    live2d_plane()
    heatmap("vowels", 5.0)
    heatmap("ovr", 8.0)
    heatmap("arkit", 8.6)
    envelope()
    clip()
    print("wrote", ", ".join(sorted(p.name for p in HERE.glob("rig_*.png"))))
