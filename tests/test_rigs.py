"""The rig mapping (engine/rigs.py): what a user sees on each kind of avatar."""
import numpy as np
import pytest

from live2d_sync.engine import rigs
from live2d_sync.engine.lipsync import Track
from live2d_sync.engine.rigs import (RIGS, RigConfig, RigConfigError, RigFollower, frame_targets, load_rig_config,
                                     rig_names, rig_track, vowel_names)
from live2d_sync.engine.visemes import CANONICAL

EYE = np.eye(len(CANONICAL))


def one(v: str) -> np.ndarray:
    return EYE[CANONICAL.index(v)]


def val(rig: str, values: np.ndarray, name: str) -> float:
    return float(values[..., rig_names(rig).index(name)])


def opening(rig: str, values: np.ndarray) -> float:
    """How open the mouth reads on a rig (0 shut)."""
    if rig == "live2d":
        return val(rig, values, "ParamMouthOpenY")
    if rig == "vowels":
        return float(values.max())
    if rig == "ovr":
        names = rig_names(rig)
        return float(sum(values[names.index(n)] for n in ("aa", "E", "I", "O", "U", "DD", "kk", "nn", "RR")))
    return val(rig, values, "jawOpen")


def test_names():
    assert rig_names("live2d") == ["ParamMouthOpenY", "ParamMouthForm"]
    assert rig_names("vowels") == ["A", "I", "U", "E", "O"]
    assert rig_names("ovr") == "sil PP FF TH DD kk CH SS nn RR aa E I O U".split()
    need = ("jawOpen mouthClose mouthFunnel mouthPucker mouthSmileLeft mouthSmileRight mouthStretchLeft "
            "mouthStretchRight mouthPressLeft mouthPressRight mouthRollLower mouthRollUpper mouthLowerDownLeft "
            "mouthLowerDownRight mouthUpperUpLeft mouthUpperUpRight").split()
    assert set(need) <= set(rig_names("arkit"))
    assert vowel_names("vrm0") == ["A", "I", "U", "E", "O"]
    assert vowel_names("vrm1") == ["aa", "ih", "ou", "ee", "oh"]
    with pytest.raises(ValueError, match="vrm2"):
        vowel_names("vrm2")
    with pytest.raises(ValueError, match="unknown rig"):
        rig_names("blender")


@pytest.mark.parametrize("rig", RIGS)
def test_m_reads_shut_and_ah_wide_open(rig):
    m = frame_targets(one("M"), 1.0, rig)
    ah = frame_targets(one("Ah"), 1.0, rig)
    assert opening(rig, m) <= 0.05
    assert opening(rig, ah) >= 0.7
    if rig == "ovr":
        assert val(rig, m, "PP") >= 0.9 and val(rig, ah, "aa") >= 0.9
    if rig == "arkit":
        assert val(rig, m, "mouthClose") >= 0.5 and val(rig, ah, "mouthClose") == 0
    if rig == "vowels":
        assert val(rig, ah, "A") == ah.max()
    # F is half shut: barely open
    assert opening(rig, frame_targets(one("F"), 1.0, rig)) <= 0.15


@pytest.mark.parametrize("rig", RIGS)
def test_loudness_scales_the_opening(rig):
    quiet, mid, loud = (opening(rig, frame_targets(one("Ah"), i, rig)) for i in (0.0, 0.5, 1.0))
    assert quiet < mid < loud
    assert quiet > 0  # a whisper still opens a little


def test_form_smiles_and_puckers():
    form = {v: val("live2d", frame_targets(one(v), 1.0, "live2d"), "ParamMouthForm") for v in CANONICAL}
    assert form["Ee"] >= 0.5 and form["S"] >= 0.5
    assert form["W-Oo"] <= -0.5 and form["Oh"] <= -0.5
    assert form["Neutral"] == form["M"] == 0


def test_weights_not_argmax():
    """Half Ah, half M: half open, where an argmax would read one or the other."""
    p = 0.5 * one("Ah") + 0.5 * one("M")
    assert val("live2d", frame_targets(p, 1.0, "live2d"), "ParamMouthOpenY") == pytest.approx(0.5)
    w = frame_targets(p, 1.0, "ovr")
    assert w.sum() == pytest.approx(1.0)


@pytest.mark.parametrize("rig", RIGS)
def test_ranges(rig):
    rng = np.random.default_rng(1)
    p = rng.dirichlet(np.full(12, 0.3), size=400)
    i = rng.random(400) * 1.2
    v = frame_targets(p, i, rig)
    assert v.shape == (400, len(rig_names(rig)))
    lo = np.array([rigs.canonical_range(rig, n)[0] for n in rig_names(rig)])
    hi = np.array([rigs.canonical_range(rig, n)[1] for n in rig_names(rig)])
    assert (v >= lo).all() and (v <= hi).all()
    cfg = RigConfig(ranges={rig_names(rig)[0]: (10.0, 20.0)}, gains={rig_names(rig)[-1]: 3.0})
    out = RigFollower(rig, 30, cfg).run(p, i)
    assert (out[:, 0] >= 10).all() and (out[:, 0] <= 20).all()
    assert (out[:, 1:] >= lo[1:]).all() and (out[:, 1:] <= hi[1:]).all()


@pytest.mark.parametrize("rig", RIGS)
def test_envelope_is_causal(rig):
    rng = np.random.default_rng(2)
    p = rng.dirichlet(np.ones(12), size=60)
    i = rng.random(60)
    a = RigFollower(rig, 24).run(p, i)
    q, j = p.copy(), i.copy()
    q[30:] = one("Ah")
    j[30:] = 1.0
    b = RigFollower(rig, 24).run(q, j)
    assert np.array_equal(a[:30], b[:30])
    assert not np.array_equal(a[30], b[30])  # and no latency: the change shows in its own frame


@pytest.mark.parametrize("fps", [24, 30, 60])
@pytest.mark.parametrize("rig", RIGS)
def test_short_closure_reaches_shut(rig, fps):
    """A 2-frame M in the middle of loud Ah reaches a shut mouth (1 frame at 24 fps does too)."""
    frames = [one("Ah")] * 10 + [one("M")] * 2 + [one("Ah")] * 5
    out = RigFollower(rig, fps).run(np.array(frames), np.ones(len(frames)))
    shut = out[11]
    assert opening(rig, out[9]) >= 0.6
    assert opening(rig, shut) <= 0.05
    if rig == "ovr":
        assert val(rig, shut, "PP") >= 0.9
    if rig == "arkit":
        assert val(rig, shut, "mouthClose") >= 0.6
    if fps == 24:
        one_frame = RigFollower(rig, fps).run(np.array([one("Ah")] * 10 + [one("M")]), np.ones(11))
        assert opening(rig, one_frame[10]) <= 0.05
    # and the lips part again at once after the closure: most of the way in one frame
    if rig == "arkit":
        assert val(rig, out[12], "mouthClose") <= 0.2 * val(rig, shut, "mouthClose")


def test_blending_not_switching():
    """Ah -> Ee moves through in-between values (attack/release), not in one step."""
    f = RigFollower("live2d", 60)
    for _ in range(20):
        f.push(one("Ah"), 1.0)
    nxt = f.push(one("Ee"), 1.0)
    ee = frame_targets(one("Ee"), 1.0, "live2d")
    assert ee[0] < nxt[0] < 1.0 and 0 < nxt[1] < ee[1]
    for _ in range(30):
        last = f.push(one("Ee"), 1.0)
    assert last == pytest.approx(ee, abs=1e-3)  # and it gets there


def test_time_constants_follow_fps():
    """The same attack in ms covers more of the way per frame at 24 fps than at 60."""
    a24 = RigFollower("live2d", 24).push(one("Ah"), 1.0)[0]
    a60 = RigFollower("live2d", 60).push(one("Ah"), 1.0)[0]
    assert a60 < a24 < 1.0
    assert a24 == pytest.approx(1 - np.exp(-1000 / 24 / rigs.ATTACK_MS))


@pytest.mark.parametrize("rig", RIGS)
def test_rig_track_equals_pushing_frames(rig):
    rng = np.random.default_rng(3)
    n = 300
    p = rng.dirichlet(np.full(12, 0.5), size=n).astype(np.float32)
    i = rng.random(n).astype(np.float32)
    track = Track(fps=30, mouth_set="canonical", duration_ms=n * 1000 / 30, viseme=p.argmax(1), probabilities=p,
                  intensity=i, lookahead_ms=0.0, model_name="test")
    names, values = rig_track(track, rig)
    f = RigFollower(rig, 30)
    closed = p.argmax(1) == CANONICAL.index("M")
    assert closed.any()
    pushed = np.array([f.push(p[k], float(i[k]), closed=bool(closed[k])) for k in range(n)])
    assert names == f.names
    assert np.array_equal(values, pushed)
    f.reset()
    assert np.array_equal(f.push(p[0], float(i[0]), closed=bool(closed[0])), pushed[0])


@pytest.mark.parametrize("rig", RIGS)
def test_a_frame_shown_closed_shuts_the_rig_however_soft_its_probabilities(rig):
    """The sprite shows M when the engine decides a closure; the rig must agree with it."""
    soft = np.full(12, 1 / 12)
    f = RigFollower(rig, 24)
    for _ in range(5):
        f.push(one("Ah"), 1.0)
    shut = [f.push(soft, 1.0, closed=True) for _ in range(2)][-1]
    g = RigFollower(rig, 24)
    want = [g.push(one("M"), 1.0) for _ in range(40)][-1]
    assert np.allclose(shut, want, atol=0.02)


def test_toml_renames_and_rescales(tmp_path):
    path = tmp_path / "avatar.toml"
    path.write_text('rig = "live2d"\nattack_ms = 0\nrelease_ms = 0\n\n[names]\nParamMouthOpenY = "MouthOpen"\n\n'
                    '[ranges]\nParamMouthOpenY = [0, 30]\nParamMouthForm = [1, -1]\n\n[gains]\nParamMouthOpenY = 2.0\n')
    cfg = load_rig_config(path)
    assert cfg.rig == "live2d" and cfg.source == str(path)
    f = RigFollower("live2d", 24, cfg)
    assert f.names == ["MouthOpen", "ParamMouthForm"]
    half = f.push(0.5 * one("Ah") + 0.5 * one("Neutral"), 1.0)
    assert half[0] == pytest.approx(30.0)  # 0.5 open, gain 2 -> 1.0 -> the top of [0, 30]
    ee = f.push(one("Ee"), 1.0)
    assert ee[1] == pytest.approx(-frame_targets(one("Ee"), 1.0, "live2d")[1])  # inverted range
    with pytest.raises(RigConfigError, match="not 'arkit'"):
        RigFollower("arkit", 24, cfg)


def test_toml_vowel_names_style(tmp_path):
    path = tmp_path / "vrm.toml"
    path.write_text('rig = "vowels"\nnames_style = "vrm1"\n[names]\nO = "Fcl_MTH_O"\n')
    f = RigFollower("vowels", 30, load_rig_config(path))
    assert f.names == ["aa", "ih", "ou", "ee", "Fcl_MTH_O"]


@pytest.mark.parametrize("text, key", [
    ('rig = "live2d"\nattack = 3\n', "attack"),
    ('rig = "blender"\n', "blender"),
    ('rig = "live2d"\n[names]\njawOpen = "x"\n', "jawOpen"),
    ('[ranges]\nParamMouthOpenY = [0]\n', "ranges.ParamMouthOpenY"),
    ('[ranges]\nParamMouthOpenY = [1, 1]\n', "ranges.ParamMouthOpenY"),
    ('[gains]\nParamMouthOpenY = "big"\n', "gains.ParamMouthOpenY"),
    ('release_ms = -5\n', "release_ms"),
    ('loudness = 2\n', "loudness"),
    ('rig = "live2d"\nnames_style = "vrm1"\n', "names_style"),
    ('rig = live2d\n', "not valid TOML"),
])
def test_bad_toml_names_file_and_key(tmp_path, text, key):
    path = tmp_path / "bad avatar.toml"
    path.write_text(text)
    with pytest.raises(RigConfigError) as e:
        load_rig_config(path)
    assert str(e.value).startswith(str(path) + ":")
    assert key in str(e.value)


def test_missing_toml(tmp_path):
    with pytest.raises(RigConfigError, match="nope.toml"):
        load_rig_config(tmp_path / "nope.toml")


def test_docs_tables_match_the_code():
    """docs/rigs.md is the documented copy of the tables: every cell equals engine/rigs.py's."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "rigs.md").read_text(encoding="utf-8")
    for rig in RIGS:
        block = text.split(f"<!-- table:{rig} -->")[1].strip().splitlines()
        head = [c.strip() for c in block[0].strip("|").split("|")][1:]
        rows = [[c.strip() for c in line.strip("|").split("|")] for line in block[2:2 + len(CANONICAL)]]
        assert [r[0] for r in rows] == list(CANONICAL)
        tab = rigs.table(rig)
        names = rig_names(rig)
        for j, h in enumerate(head):
            col = names.index(h.replace("L/R", "Left"))
            assert [float(r[1 + j]) for r in rows] == pytest.approx(tab[:, col].tolist()), (rig, h)
        assert {h.replace("L/R", "Left") for h in head} | {n.replace("Right", "Left") for n in names} == \
            {h.replace("L/R", "Left") for h in head}
