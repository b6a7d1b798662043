"""Pictures for people: a track plotted over its waveform, and a character's contact sheet.

``plot_track`` is what an animator looks at to judge a track at a glance: the waveform, the
viseme track as coloured runs under it, and a strip of the character's mouths at those times.
``contact_sheet`` shows every mouth sprite of a character on its face, labelled with the names
of every mouth set that draws it.

Matplotlib is imported inside the functions, with the Agg backend, so importing this module is
cheap and works without a display.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from live2d_sync.characters.character import (SET_LABELS, Character, guess_mouth_set, key_label, parse_viseme,
                                   to_canonical)
from live2d_sync.engine.visemes import CANONICAL, MOUTH_SETS

# One colour per canonical viseme, so a Rhubarb or Preston Blair track is coloured by the shape
# it shows; rest is grey and the closed M dark so pauses and closures stand out.
VISEME_COLORS = {
    "Neutral": "#c9c9c9", "M": "#4a4a68", "F": "#e6a23c", "W-Oo": "#5b8ff9", "Oh": "#3bb4c1",
    "Ah": "#e8684a", "Uh": "#f6bd16", "Ee": "#9ad46a", "S": "#6dc8ec", "D": "#9270ca",
    "L": "#ff9d4d", "R": "#d0729b",
}


class PlotError(ValueError):
    """A track or audio file that cannot be plotted; the message names the file and problem."""


@dataclass
class JsonTrack:
    """A Rhubarb-format JSON track. ``cues`` are (start_s, end_s, value) in file order."""
    path: Path
    sound_file: Path | None
    duration_s: float
    cues: list[tuple[float, float, str]]
    mouth_set: str | None      # None: values read canonical first, then Rhubarb, Preston Blair

    def viseme_at(self, t_s: np.ndarray) -> list[str]:
        """The cue value at each time; times outside every cue are the rest mouth."""
        starts = np.array([c[0] for c in self.cues])
        out = []
        rest = {"rhubarb": "X", "preston-blair": "rest"}.get(self.mouth_set or "", "Neutral")
        for t in np.atleast_1d(t_s):
            i = int(np.searchsorted(starts, t, side="right")) - 1
            out.append(self.cues[i][2] if i >= 0 and t < self.cues[i][1] else rest)
        return out

    def frames(self, fps: float) -> list[str]:
        """One viseme per frame, sampled at frame centres (k + 0.5) / fps, over the duration."""
        n = max(0, int(math.ceil(self.duration_s * fps - 0.5 - 1e-9)))
        return self.viseme_at((np.arange(n) + 0.5) / fps)


def read_json_track(path: str | Path, audio: str | Path | None = None) -> JsonTrack:
    """Read ``{"metadata": {"soundFile", "duration"}, "mouthCues": [{"start", "end", "value"}]}``,
    or an ``export --format frames`` track as the same cues.

    The sound file is resolved relative to the JSON's folder; ``audio`` overrides it.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise PlotError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise PlotError(f"{path}: cannot read ({e})") from None
    except json.JSONDecodeError as e:
        raise PlotError(f"{path}: not valid JSON ({e})") from None
    if isinstance(data, dict) and isinstance(data.get("frames"), list) and "mouthCues" not in data:
        data = _cues_of_frames(path, data)
    if not isinstance(data, dict) or not isinstance(data.get("mouthCues"), list):
        raise PlotError(f"{path}: not a Rhubarb JSON track (no \"mouthCues\" list) "
                        f"nor an `export --format frames` track (no \"frames\" list)")
    cues = []
    for i, c in enumerate(data["mouthCues"]):
        try:
            s, e, v = float(c["start"]), float(c["end"]), str(c["value"])
        except (KeyError, TypeError, ValueError):
            raise PlotError(f"{path}: mouthCues[{i}] needs numeric \"start\", \"end\" and a \"value\"") from None
        cues.append((s, e, v))
    cues.sort(key=lambda c: c[0])
    meta = data.get("metadata") if isinstance(data.get("metadata"), dict) else {}
    values = {v for _, _, v in cues}
    mouth_set = guess_mouth_set(values) if values else None
    explicit = meta.get("mouthSet")
    if isinstance(explicit, str) and explicit in MOUTH_SETS:
        mouth_set = explicit
    for v in sorted(values):
        try:
            parse_viseme(v, mouth_set)
        except KeyError as e:
            raise PlotError(f"{path}: {e.args[0]}") from None
    try:
        duration = float(meta.get("duration", 0) or 0)
    except (TypeError, ValueError):
        duration = 0.0
    duration = max(duration, max((e for _, e, _ in cues), default=0.0))
    if audio is not None:
        sound = Path(audio)
    elif meta.get("soundFile"):
        sound = Path(str(meta["soundFile"]))
        if not sound.is_absolute():
            sound = path.parent / sound
    else:
        sound = None
    return JsonTrack(path, sound, duration, cues, mouth_set)


def _cues_of_frames(path: Path, data: dict) -> dict:
    """An ``export --format frames`` track as Rhubarb cues: each run of one viseme from its
    first frame's start to the next run's, frames lasting 1 / fps. It names no sound file."""
    try:
        fps = float(data["fps"])
        frames = sorted((int(f["frame"]), str(f["viseme"])) for f in data["frames"])
    except (KeyError, TypeError, ValueError):
        raise PlotError(f"{path}: a frames track needs \"fps\" and frames with \"frame\" and \"viseme\"") from None
    if fps <= 0:
        raise PlotError(f"{path}: fps {fps:g} must be above 0")
    cues = []
    for k, v in frames:
        if cues and cues[-1]["value"] == v:
            cues[-1]["end"] = (k + 1) / fps
        else:
            cues.append({"start": k / fps, "end": (k + 1) / fps, "value": v})
    meta = {"duration": (frames[-1][0] + 1) / fps if frames else 0.0}
    if data.get("mouth_set") in MOUTH_SETS:
        meta["mouthSet"] = data["mouth_set"]
    return {"metadata": meta, "mouthCues": cues}


def _color(value: str, mouth_set: str | None) -> str:
    try:
        return VISEME_COLORS[to_canonical(parse_viseme(value, mouth_set))]
    except KeyError:
        return "#888888"


def _load_wave(path: Path, sample_rate: int = 8000) -> np.ndarray:
    try:
        from live2d_sync.engine.audio import load_audio
    except ImportError:
        load_audio = None
    if load_audio is not None:
        return load_audio(path, sample_rate)
    import soundfile as sf
    x, sr = sf.read(str(path), dtype="float32", always_2d=True)
    x = x.mean(axis=1)
    n = int(len(x) * sample_rate / sr)
    return np.interp(np.linspace(0, len(x) - 1, n), np.arange(len(x)), x).astype(np.float32)


def _envelope(x: np.ndarray, sample_rate: int, n_cols: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(times_s, min, max) per column: a waveform plotted at any length in constant time."""
    n_cols = max(1, min(n_cols, len(x)))
    edges = np.linspace(0, len(x), n_cols + 1).astype(int)
    lo = np.minimum.reduceat(x, edges[:-1]) if len(x) else np.zeros(1)
    hi = np.maximum.reduceat(x, edges[:-1]) if len(x) else np.zeros(1)
    t = (edges[:-1] + edges[1:]) / 2 / sample_rate
    return t, lo, hi


def _rgba(bgra: np.ndarray) -> np.ndarray:
    return bgra[..., [2, 1, 0, 3]]


def plot_track(track: JsonTrack, out: str | Path, character: Character | None = None,
               width_px: int = 1600, title: str | None = None) -> Path:
    """Waveform, viseme runs and a strip of mouth thumbnails, written as a PNG to ``out``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.offsetbox import AnnotationBbox, OffsetImage

    out = Path(out)
    dur = max(track.duration_s, 1e-3)
    dpi = 100
    fig = plt.figure(figsize=(width_px / dpi, 5.2), dpi=dpi)
    gs = fig.add_gridspec(3, 1, height_ratios=[2.2, 0.9, 1.6], hspace=0.08)
    ax_w, ax_t, ax_m = (fig.add_subplot(gs[i]) for i in range(3))
    for ax in (ax_w, ax_t, ax_m):
        ax.set_xlim(0, dur)
    fig.suptitle(title or track.path.name, x=0.01, ha="left", fontsize=12)

    # Waveform.
    wave_note = None
    if track.sound_file is not None and track.sound_file.is_file():
        sr = 8000
        try:
            x = _load_wave(track.sound_file, sr)
        except Exception as e:  # a broken file should still give the animator the track
            x, wave_note = None, f"audio not readable: {track.sound_file.name} ({e})"
        if x is not None and len(x):
            t, lo, hi = _envelope(x, sr, width_px // 2)
            ax_w.fill_between(t, lo, hi, color="#3a6ea5", linewidth=0)
            peak = float(max(np.abs(lo).max(), np.abs(hi).max(), 1e-3))
            ax_w.set_ylim(-peak * 1.05, peak * 1.05)
    else:
        wave_note = (f"audio not found: {track.sound_file}" if track.sound_file is not None
                     else "no sound file named in the track")
    if wave_note:
        ax_w.text(0.5, 0.5, wave_note, transform=ax_w.transAxes, ha="center", va="center", color="#a33")
    ax_w.set_yticks([])
    ax_w.tick_params(labelbottom=False)
    ax_w.set_ylabel("audio")
    for s in ("top", "right"):
        ax_w.spines[s].set_visible(False)

    # Viseme runs: one bar per cue, labelled when it is wide enough to read.
    label_min_s = dur * 0.012
    for s, e, v in track.cues:
        ax_t.axvspan(s, e, color=_color(v, track.mouth_set), linewidth=0)
        if e - s >= label_min_s:
            ax_t.text((s + e) / 2, 0.5, v, ha="center", va="center", fontsize=8, clip_on=True)
        ax_t.axvline(s, color="white", linewidth=0.6)
    ax_t.set_yticks([])
    ax_t.set_ylabel(SET_LABELS.get(track.mouth_set or "canonical", "visemes"), rotation=0,
                    ha="right", va="center")
    ax_t.tick_params(labelbottom=False)

    # Mouth strip: each cue's mouth at its centre when they fit, else evenly spaced samples.
    ax_m.set_ylim(0, 1)
    ax_m.set_yticks([])
    ax_m.set_xlabel("time (s)")
    if character is not None and track.cues:
        from live2d_sync.characters.compositor import Compositor
        comp = Compositor(character, mouth_set=track.mouth_set)
        thumb_px = 80
        fig.canvas.draw()
        axes_px = max(1.0, ax_m.get_window_extent().width)
        thumb_s = thumb_px * 1.06 * dur / axes_px
        centres = [(s + e) / 2 for s, e, _ in track.cues]
        if len(centres) * thumb_s <= dur and all(b - a >= thumb_s for a, b in zip(centres, centres[1:])):
            # Every cue gets its own mouth, under its own run.
            times, values = centres, [v for _, _, v in track.cues]
        else:
            # Too many cues to show each: sample the track at evenly spaced times instead.
            n = max(1, int(dur / thumb_s))
            times = list((np.arange(n) + 0.5) * dur / n)
            values = track.viseme_at(np.array(times))
        half = thumb_s / 2
        cache: dict[str, np.ndarray] = {}
        for t, v in zip(times, values):
            if v not in cache:
                cache[v] = _rgba(comp.mouth_thumbnail(v, thumb_px, margin=1.45))
            x = min(max(t, half), dur - half)
            ax_m.add_artist(AnnotationBbox(OffsetImage(cache[v], zoom=1.0), (x, 0.5), frameon=False, pad=0))
            ax_m.plot([t, t], [0.0, 0.06], color="#666", linewidth=0.8)
        ax_m.set_ylabel(character.display_name or character.name, rotation=0, ha="right", va="center",
                        labelpad=12)
    for ax in (ax_t, ax_m):
        for s in ("top", "right", "left"):
            ax.spines[s].set_visible(False)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=dpi, bbox_inches="tight", facecolor="white")
    plt.close(fig)
    return out


def sprite_names(character: Character) -> dict:
    """{sprite key: [names of every set that draw it, as 'Rhubarb D' / 'Preston Blair AI']}."""
    users: dict = {k: [] for k in character.mouths}
    for s in MOUTH_SETS:
        for n, sp in character.coverage(s).items():
            if (s, n) != sp.key:
                users[sp.key].append(f"{SET_LABELS[s]} {n}")
    return users


def contact_sheet(character: Character, out: str | Path, cols: int = 6, thumb_px: int = 150) -> Path:
    """Every mouth sprite on the character's face, with the names that use it; PNG to ``out``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from live2d_sync.characters.compositor import Compositor
    comp = Compositor(character)
    order = {("canonical", n): i for i, n in enumerate(CANONICAL)}
    keys = sorted(character.mouths, key=lambda k: (order.get(k, 99), k))
    users = sprite_names(character)
    rows = max(1, math.ceil(len(keys) / cols))
    cell_in = 1.95
    both_rows = 2 if character.has_blink else 1
    aspect = character.canvas_size[0] / (character.canvas_size[1] * both_rows)
    # The character panel spans every row; its width follows from its height and aspect.
    panel = max(0.8, min(3.0, 1.22 * rows * aspect))
    fig = plt.figure(figsize=(cell_in * (cols * 1.03 + panel), cell_in * 1.22 * rows + 0.7), dpi=100)
    gs = fig.add_gridspec(rows, cols + 1, width_ratios=[panel] + [1] * cols, wspace=0.06, hspace=0.32)
    ax = fig.add_subplot(gs[:, 0])
    rest = key_label(character.resolve("Neutral").key)
    full = comp.compose(rest, False)
    shut = comp.compose(rest, True)
    both = np.concatenate([full, shut], axis=0) if character.has_blink else full
    ax.imshow(_checker(both.shape[:2], _rgba(both)))
    ax.set_axis_off()
    ax.set_anchor("E")
    ax.set_title("eyes open / closed" if character.has_blink else "character", fontsize=9)
    label = character.display_name or character.name
    for i, k in enumerate(keys):
        r, c = divmod(i, cols)
        a = fig.add_subplot(gs[r, c + 1])
        a.imshow(_checker((thumb_px, thumb_px), _rgba(comp.mouth_thumbnail(key_label(k), thumb_px, margin=1.45))))
        a.set_xticks([])
        a.set_yticks([])
        name = k[1] if k[0] == "canonical" else f"{SET_LABELS[k[0]]} {k[1]}"
        a.set_title(name, fontsize=11, fontweight="bold", pad=3)
        others = users.get(k, [])
        short = [o.replace("Preston Blair", "PB") for o in others]
        a.set_xlabel("\n".join(_wrap(short, 22)) if short else " ", fontsize=7.5, color="#555")
    # Title flush with the drawn character, so the tight crop leaves no empty margin.
    fig.canvas.draw()
    x0 = ax.get_window_extent().x0 / fig.bbox.width
    fig.suptitle(f"{label}: {len(keys)} mouth sprites", x=x0, ha="left", fontsize=14, fontweight="bold")
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=100, bbox_inches="tight", facecolor="white")
    plt.close(fig)
    return out


def _wrap(items: Sequence[str], width: int) -> list[str]:
    lines, cur = [], ""
    for it in items:
        nxt = f"{cur}, {it}" if cur else it
        if len(nxt) > width and cur:
            lines.append(cur + ",")
            cur = it
        else:
            cur = nxt
    if cur:
        lines.append(cur)
    return lines[:3]


def _checker(shape_hw: tuple[int, int], rgba: np.ndarray, cell: int = 12) -> np.ndarray:
    """RGBA composited over a light checkerboard, so transparency is visible (RGB uint8)."""
    h, w = rgba.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w]
    board = np.where(((yy // cell) + (xx // cell)) % 2 == 0, 236, 250).astype(np.float32)[..., None]
    a = rgba[..., 3:4].astype(np.float32) / 255.0
    return (rgba[..., :3] * a + board * (1 - a) + 0.5).astype(np.uint8)
