import numpy as np
import pytest

from dataclasses import replace

from live2d_sync.training.evaluate import Counts, closure_sweep, evaluate_dir, markdown_table, sweep_markdown, truth_frames
from live2d_sync.engine.timeline import TimelineConfig
from live2d_sync.engine.visemes import MOUTH_SETS


def counts(truth, pred, closed=1):
    t, p = np.array(truth), np.array(pred)
    return Counts(9).add(t, p, closed, len(t) / 24).metrics()


def test_one_frame_late_is_perfect_within_tolerance():
    """A prediction one frame late loses strict accuracy but none within one frame."""
    truth = [0, 0, 2, 2, 2, 1, 1, 3, 3, 3, 0, 0]
    late = [0] + truth[:-1]
    m = counts(truth, late)
    assert m["strict"] < 1 and m["tol1"] == 1
    assert m["closed_R"] == 0.5 and m["closed_R1"] == 1 and m["closed_P"] == 0.5
    assert m["trans_ratio"] == 1


def test_frozen_mouth_has_no_transitions():
    m = counts([0, 2, 2, 1, 3, 0], [2] * 6)
    assert m["trans_ratio"] == 0 and np.isnan(m["closed_P"])


def test_truth_frames_sample_frame_centres():
    """A phone counts for the frames whose centre it covers."""
    phones = [(0.0, 0.05, "sil"), (0.05, 0.1, "M"), (0.1, 0.2, "AA1")]
    t = truth_frames(phones, 200, 24, "rhubarb")
    assert [MOUTH_SETS["rhubarb"][i] for i in t] == ["X", "A", "D", "D", "D"]


def test_evaluate_dir_scores_each_clip(real_dir, tmp_path):
    """Evaluation runs the streaming engine over a folder and writes tracks score.py can read."""
    res = evaluate_dir(real_dir, ("rhubarb", "canonical"), pred_dir=tmp_path)
    for ms in ("rhubarb", "canonical"):
        assert set(res[ms]["clips"]) == {"LJ001-0002", "bobby", "mfa_michael"}
        o = res[ms]["overall"]
        assert 0 <= o["strict"] <= o["tol1"] <= 1
        assert res[ms]["counts"].frames == sum(np.ceil(d * 24 - 0.5) for d in (1.9, 1.359, 1.195))
        assert len(list((tmp_path / ms).glob("*.json"))) == 3


def test_closure_sweep_trades_closures_found_against_false_ones(real_dir):
    """A sweep scores each closure factor as eval would, finds more closures at higher factors,
    and reads the trade-off's crossing of a floor between the two factors that straddle it."""
    sweep = closure_sweep(real_dir, [4.0, 0.25, 1.0])
    gains = [g for g, _ in sweep["rows"]]
    assert gains == [0.25, 1.0, 4.0]
    at_one = evaluate_dir(real_dir, ("rhubarb",), timeline=replace(TimelineConfig(), closed_gain=1.0))
    assert sweep["rows"][1][1] == at_one["rhubarb"]["overall"]
    assert sweep["rows"][2][1]["closed_R"] > sweep["rows"][0][1]["closed_R"]
    point = sweep["at_recall"]  # factor 0.25 finds under 65 % of these closures, 4 all of them
    assert point["closed_R1"] == pytest.approx(0.65)
    assert 0.25 <= point["gain"] <= 4.0
    assert "closure factor sweep" in sweep_markdown(sweep)


def test_evaluate_dir_pools_clips_by_a_manifest_column(real_dir, tmp_path):
    """`group_by` pools the clips sharing a manifest value: frame-weighted, as the overall row is."""
    import shutil

    for f in real_dir.iterdir():
        shutil.copy(f, tmp_path / f.name)
    lines = (real_dir / "manifest.tsv").read_text().splitlines()
    col = lines[0].split("\t").index("label_source")
    rows = [line.split("\t") for line in lines[1:]]
    for r in rows:
        r[col] = "read" if r[0] in ("LJ001-0002", "bobby") else "spontaneous"
    (tmp_path / "manifest.tsv").write_text("\n".join([lines[0]] + ["\t".join(r) for r in rows]) + "\n")
    res = evaluate_dir(tmp_path, ("rhubarb",), group_by="label_source")["rhubarb"]
    assert {v: g["clips"] for v, g in res["groups"].items()} == {"read": 2, "spontaneous": 1}
    frames = {"LJ001-0002": np.ceil(1.9 * 24 - 0.5), "bobby": np.ceil(1.195 * 24 - 0.5)}
    pooled = sum(res["clips"][c]["strict"] * n for c, n in frames.items()) / sum(frames.values())
    assert res["groups"]["read"]["overall"]["strict"] == pytest.approx(pooled)
    assert res["groups"]["spontaneous"]["overall"] == res["clips"]["mfa_michael"]
    assert "label_source=read (2 clips)" in markdown_table({"rhubarb": res})
    with pytest.raises(ValueError, match="no column 'speakers'"):
        evaluate_dir(tmp_path, ("rhubarb",), group_by="speakers")
