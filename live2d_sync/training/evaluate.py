"""Scoring tracks against phone-level truth, the way the project's quality targets are read.

Both tracks are sampled at output frame centres ``(k + 0.5) / fps``; the truth's phones become
mouths by the tables of :mod:`live2d_sync.engine.visemes`. Measures per clip and pooled over
frames:

* strict: share of frames where prediction == truth;
* tol1: frame k counts if the prediction equals the truth at k-1, k or k+1;
* closed_R / closed_R1: truth closed-mouth frames predicted closed (exactly / a closed
  prediction within one frame); closed_P: predicted closed frames that are truly closed;
* trans_ratio: the prediction's shape changes per second over the truth's.
"""
from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .corpus import read_manifest
from live2d_sync.engine.visemes import (CLOSED, MOUTH_SETS, frame_centres_s, joint_segments, joint_to_names,
                      n_output_frames, read_phones, sample_segments)

METRICS = ("strict", "tol1", "closed_R", "closed_R1", "closed_P", "trans_ratio")


def truth_frames(phones, duration_ms: float, fps: int, mouth_set: str) -> np.ndarray:
    """(n,) mouth-set indices of the truth at each output frame centre."""
    n = n_output_frames(duration_ms, fps)
    joint = sample_segments(joint_segments(phones), frame_centres_s(n, fps))
    names = MOUTH_SETS[mouth_set]
    return np.array([names.index(v) for v in joint_to_names(joint, mouth_set)], dtype=np.int64)


@dataclass
class Counts:
    """Sufficient statistics of one or more clips in one mouth set."""

    n_labels: int
    frames: int = 0
    strict: int = 0
    tol1: int = 0
    closed_truth: int = 0
    closed_pred: int = 0
    closed_hit: int = 0
    closed_hit1: int = 0
    changes_pred: int = 0
    changes_truth: int = 0
    seconds: float = 0.0
    confusion: np.ndarray = field(default=None)

    def __post_init__(self):
        if self.confusion is None:
            self.confusion = np.zeros((self.n_labels, self.n_labels), np.int64)

    def add(self, truth: np.ndarray, pred: np.ndarray, closed: int, seconds: float) -> "Counts":
        n = len(truth)
        ok = pred == truth
        tol = ok.copy()
        tol[1:] |= pred[1:] == truth[:-1]
        tol[:-1] |= pred[:-1] == truth[1:]
        tc, pc = truth == closed, pred == closed
        pc1 = pc.copy()
        pc1[1:] |= pc[:-1]
        pc1[:-1] |= pc[1:]
        self.frames += n
        self.strict += int(ok.sum())
        self.tol1 += int(tol.sum())
        self.closed_truth += int(tc.sum())
        self.closed_pred += int(pc.sum())
        self.closed_hit += int((tc & pc).sum())
        self.closed_hit1 += int((tc & pc1).sum())
        self.changes_pred += int((pred[1:] != pred[:-1]).sum())
        self.changes_truth += int((truth[1:] != truth[:-1]).sum())
        self.seconds += seconds
        np.add.at(self.confusion, (truth, pred), 1)
        return self

    def merge(self, other: "Counts") -> "Counts":
        for k in ("frames", "strict", "tol1", "closed_truth", "closed_pred", "closed_hit", "closed_hit1",
                  "changes_pred", "changes_truth", "seconds"):
            setattr(self, k, getattr(self, k) + getattr(other, k))
        self.confusion = self.confusion + other.confusion
        return self

    def metrics(self) -> dict[str, float]:
        def div(a, b):
            return a / b if b else float("nan")

        return dict(strict=div(self.strict, self.frames), tol1=div(self.tol1, self.frames),
                    closed_R=div(self.closed_hit, self.closed_truth),
                    closed_R1=div(self.closed_hit1, self.closed_truth),
                    closed_P=div(self.closed_hit, self.closed_pred),
                    trans_ratio=div(self.changes_pred, self.changes_truth))


def eval_rows(truth_dir: Path) -> list[dict]:
    """The manifest's clips, once every one has what scoring needs: checked before any work, so
    a folder with one clip short fails at once and names the file, not minutes in."""
    rows = read_manifest(truth_dir)
    if not rows:
        raise ValueError(f"{truth_dir}/manifest.tsv lists no clips")
    for r in rows:
        if "id" not in r or "duration_s" not in r:
            raise ValueError(f"{truth_dir}/manifest.tsv needs the columns id and duration_s")
        try:
            float(r["duration_s"])
        except ValueError:
            raise ValueError(f"{truth_dir}/manifest.tsv: {r['id']}: duration_s {r['duration_s']!r} is not a number") from None
        for ext in (".wav", ".phones.tsv"):
            if not (truth_dir / f"{r['id']}{ext}").is_file():
                raise ValueError(f"{truth_dir / (r['id'] + ext)}: no such file (manifest.tsv lists {r['id']})")
    return rows


def evaluate_dir(truth_dir: str | Path, mouth_sets=("rhubarb", "canonical"), fps: int = 24, model=None,
                 pred_dir: str | Path | None = None, timeline=None, progress: bool = False,
                 group_by: str | None = None, text: bool = False) -> dict:
    """Run the streaming pipeline over every clip of a corpus-layout folder and score it.

    With ``text``, a clip with its transcript beside it (``<id>.txt``) is exported the
    transcript-aware way (:func:`live2d_sync.engine.transcript.track_file_with_text`, offline);
    each clip's metrics then also say whether the transcript was used (``text_used``: 1 or 0).

    Returns ``{set: {"clips": {id: metrics}, "overall": metrics, "counts": Counts}}``. With
    ``pred_dir``, also writes each clip's Rhubarb-format JSON to ``pred_dir/<set>/`` (what
    ``shared/tools/score.py`` reads). With ``group_by``, a manifest column, each set also has
    ``"groups": {value: {"clips": n, "overall": metrics}}``: its clips pooled by their value
    of that column (speakers, say, or who labelled them, since one source's labels can favour
    one method).
    """
    from live2d_sync.engine.formats import format_track
    from live2d_sync.engine.lipsync import track_file
    from live2d_sync.engine.timeline import TimelineConfig

    truth_dir = Path(truth_dir)
    rows = eval_rows(truth_dir)
    if group_by and group_by not in rows[0]:
        raise ValueError(f"{truth_dir}/manifest.tsv has no column {group_by!r} to group by "
                         f"(it has {', '.join(rows[0])})")
    results = {}
    for ms in mouth_sets:
        names = MOUTH_SETS[ms]
        closed = names.index(CLOSED[ms])
        overall = Counts(len(names))
        clips = {}
        groups: dict[str, list[Counts]] = {}   # each clip's counts, by its group_by value
        it = rows
        if progress:
            from tqdm import tqdm
            it = tqdm(rows, desc=f"eval {ms}", unit="clip")
        for r in it:
            uid = r["id"]
            duration_ms = float(r["duration_s"]) * 1000.0
            truth = truth_frames(read_phones(truth_dir / f"{uid}.phones.tsv"), duration_ms, fps, ms)
            used = None
            if text and (truth_dir / f"{uid}.txt").is_file():
                from live2d_sync.engine.transcript import track_file_with_text

                res = track_file_with_text(truth_dir / f"{uid}.wav", (truth_dir / f"{uid}.txt").read_text(
                    encoding="utf-8"), fps, ms, model, timeline or TimelineConfig(), check_silent=False)
                track, used = res.track, res.used_text
            else:
                track = track_file(truth_dir / f"{uid}.wav", fps, ms, model, timeline or TimelineConfig(),
                                   check_silent=False)
            pred = np.zeros(len(truth), np.int64)      # frames past the track's end are rest
            n = min(len(truth), len(track.viseme))
            pred[:n] = track.viseme[:n]
            c = Counts(len(names)).add(truth, pred, closed, duration_ms / 1000.0)
            overall.merge(c)
            clips[uid] = c.metrics()
            if used is not None:
                clips[uid]["text_used"] = float(used)
            if group_by:
                groups.setdefault(r[group_by], []).append(c)
            if pred_dir:
                (Path(pred_dir) / ms).mkdir(parents=True, exist_ok=True)
                (Path(pred_dir) / ms / f"{uid}.json").write_text(format_track(track, "json"))
        results[ms] = dict(clips=clips, overall=overall.metrics(), counts=overall, labels=list(names))
        if group_by:
            pooled = {v: functools.reduce(Counts.merge, cs, Counts(len(names))) for v, cs in groups.items()}
            results[ms]["groups"] = {v: dict(clips=len(groups[v]), overall=pooled[v].metrics()) for v in sorted(groups)}
            results[ms]["group_by"] = group_by
    return results


# The floors of the closure trade-off (issue 2, Rhubarb set): where a sweep reads its points.
SWEEP_RECALL_R1 = 0.65
SWEEP_PRECISION = 0.45


def closure_sweep(truth_dir: str | Path, gains: list[float], model=None, timeline=None, fps: int = 24,
                  mouth_set: str = "rhubarb") -> dict:
    """Score the folder at each closure factor: the trade-off between closures found and false
    closures, and where it crosses the floors.

    Returns ``{"rows": [(gain, overall metrics)], "at_recall": metrics interpolated where
    closed R±1 = 65 %, "at_precision": where closed P = 45 %}``. Each point is read between
    the first two neighbouring factors, from the lowest up, that straddle it (precision need
    not fall steadily), and is ``None`` when no two do.

    Each factor reruns the whole pipeline, decoding and LSTM included, although only the
    decision depends on it: on a pack of a few minutes that is cheap, and not worth a second
    path through the engine.
    """
    from dataclasses import replace

    from live2d_sync.engine.timeline import TimelineConfig

    base = timeline or TimelineConfig()
    rows = []
    for g in sorted(gains):
        r = evaluate_dir(truth_dir, (mouth_set,), fps, model, timeline=replace(base, closed_gain=g))
        rows.append((g, r[mouth_set]["overall"]))

    def crossing(key: str, level: float) -> dict | None:
        pts = [(m[key], g, m) for g, m in rows if not math.isnan(m[key])]
        for (x0, g0, m0), (x1, g1, m1) in zip(pts, pts[1:]):
            if (x0 - level) * (x1 - level) <= 0 and x0 != x1:
                w = (level - x0) / (x1 - x0)
                point = {k: m0[k] + w * (m1[k] - m0[k]) for k in METRICS}
                point["gain"] = g0 + w * (g1 - g0)
                return point
        return None

    return dict(rows=rows, at_recall=crossing("closed_R1", SWEEP_RECALL_R1),
                at_precision=crossing("closed_P", SWEEP_PRECISION), mouth_set=mouth_set)


def sweep_markdown(sweep: dict) -> str:
    head = "| closure factor | strict % | ±1 % | closed R % | closed R±1 % | closed P % | trans. ratio |"
    out = [f"### closure factor sweep, {sweep['mouth_set']} set", "", head, "|---|---|---|---|---|---|---|"]
    for g, m in sweep["rows"]:
        out.append(f"| {g:g} | " + " | ".join(_fmt(m[k], k != "trans_ratio") for k in METRICS) + " |")
    for key, label in (("at_recall", f"where closed R±1 = {100 * SWEEP_RECALL_R1:g} %"),
                       ("at_precision", f"where closed P = {100 * SWEEP_PRECISION:g} %")):
        m = sweep[key]
        out.append(f"| {label} (factor {m['gain']:.2f}, interpolated) | " +
                   " | ".join(_fmt(m[k], k != "trans_ratio") for k in METRICS) + " |" if m else
                   f"| {label}: not reached by these factors | | | | | | |")
    return "\n".join(out) + "\n"


def _fmt(x: float, pct: bool = True) -> str:
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return "–"
    return f"{100 * x:.1f}" if pct else f"{x:.2f}"


def markdown_table(results: dict, per_clip: bool = True) -> str:
    out = []
    head = "| {} | strict % | ±1 % | closed R % | closed R±1 % | closed P % | trans. ratio |"
    for ms, r in results.items():
        out += [f"### {ms} set", "", head.format("clip"), "|---|---|---|---|---|---|---|"]
        groups = [(f"{r['group_by']}={v} ({g['clips']} clip{'s' if g['clips'] != 1 else ''})", g["overall"])
                  for v, g in r.get("groups", {}).items()]
        clips = [(f"{k} (transcript rejected: plain)" if m.get("text_used") == 0 else k, m)
                 for k, m in r["clips"].items()]
        rows = [("**overall**", r["overall"])] + groups + (clips if per_clip else [])
        for name, m in rows:
            out.append(f"| {name} | " + " | ".join(_fmt(m[k], k != "trans_ratio") for k in METRICS) + " |")
        out.append("")
    return "\n".join(out)


def confusion_markdown(counts: Counts, labels: list[str]) -> str:
    mat = counts.confusion
    out = ["| truth \\ pred | " + " | ".join(labels) + " | recall % |", "|---|" + "---|" * (len(labels) + 1)]
    for i, l in enumerate(labels):
        tot = mat[i].sum()
        out.append(f"| **{l}** | " + " | ".join(str(v) for v in mat[i]) +
                   f" | {_fmt(mat[i, i] / tot) if tot else '–'} |")
    return "\n".join(out)


def confusion_png(counts: Counts, labels: list[str], path: str | Path, title: str = "") -> None:
    """Row-normalised confusion matrix (truth rows, prediction columns) as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    mat = counts.confusion.astype(float)
    norm = mat / np.maximum(1, mat.sum(axis=1, keepdims=True))
    fig, ax = plt.subplots(figsize=(1.0 + 0.55 * len(labels), 0.8 + 0.5 * len(labels)), dpi=110)
    ax.imshow(norm, cmap="Blues", vmin=0, vmax=1)
    ax.set_xticks(range(len(labels)), labels, rotation=45, ha="right")
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("prediction")
    ax.set_ylabel("truth")
    for i in range(len(labels)):
        for j in range(len(labels)):
            if mat[i, j]:
                ax.text(j, i, f"{100 * norm[i, j]:.0f}", ha="center", va="center", fontsize=7,
                        color="white" if norm[i, j] > 0.5 else "black")
    ax.set_title(title or "confusion (row %, truth x prediction)", fontsize=9)
    fig.tight_layout()
    fig.savefig(str(path))
    plt.close(fig)


def results_json(results: dict) -> str:
    def clean(o):
        if isinstance(o, float) and math.isnan(o):
            return None
        if isinstance(o, dict):
            return {k: clean(v) for k, v in o.items() if k != "counts"}
        if isinstance(o, list):
            return [clean(v) for v in o]
        return o

    out = {ms: dict(clean(r), confusion=r["counts"].confusion.tolist()) for ms, r in results.items()}
    return json.dumps(out, indent=1)
