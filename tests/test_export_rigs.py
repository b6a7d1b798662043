"""The rig formats of `live2d-sync export`: Cubism motion3, params JSON, Live Link Face CSV."""
import json
import shutil

import numpy as np
import pytest

from live2d_sync.cli import main
from live2d_sync.engine.batch import export_tree
from live2d_sync.engine.formats import EXTENSIONS, FORMATS, format_for, format_track, write_track
from live2d_sync.engine.formats.arkit_csv import timecode
from live2d_sync.engine.lipsync import Track
from live2d_sync.engine.rigs import RigConfig, rig_names, rig_track
from live2d_sync.engine.visemes import CANONICAL


def make_track(fps=24, n=80, seed=0, duration_ms=None) -> Track:
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.full(12, 0.4), size=n).astype(np.float32)
    p[10:40] = 0
    p[10:40, CANONICAL.index("Neutral")] = 1  # a pause: a run of equal values once the release is over
    return Track(fps=fps, mouth_set="canonical", duration_ms=duration_ms or n * 1000 / fps + 10, viseme=p.argmax(1),
                 probabilities=p, intensity=rng.random(n).astype(np.float32), lookahead_ms=72.5, model_name="test",
                 sound_file="clip.wav")


def recount(segments):
    """Segments and points of a curve, counted as the Cubism SDK's CubismMotionJson counts them."""
    pos, n_seg, n_pts = 2, 0, 1
    times = [segments[0]]
    while pos < len(segments):
        kind = segments[pos]
        if kind in (0, 2, 3):
            times.append(segments[pos + 1])
            pos, n_pts = pos + 3, n_pts + 1
        elif kind == 1:
            times.append(segments[pos + 5])
            pos, n_pts = pos + 7, n_pts + 3
        else:
            raise AssertionError(f"segment type {kind}")
        n_seg += 1
    assert pos == len(segments)
    return n_seg, n_pts, times


def test_registry():
    for fmt, ext in (("motion3", ".motion3.json"), ("params", ".params.json"), ("csv", ".csv")):
        assert fmt in FORMATS and EXTENSIONS[fmt] == ext
        assert format_for(f"take{ext}") == fmt
        assert format_for(f"TAKE{ext.upper()}") == fmt
    assert format_for("take.json") == "json" and format_for("take.frames.json") == "frames"


@pytest.mark.parametrize("rig", ["live2d", "vowels"])
def test_motion3_layout_and_exact_counts(rig):
    track = make_track()
    d = json.loads(format_track(track, "motion3", rig))
    assert list(d) == ["Version", "Meta", "Curves"] and d["Version"] == 3
    meta = d["Meta"]
    assert list(meta) == ["Duration", "Fps", "Loop", "AreBeziersRestricted", "CurveCount", "TotalSegmentCount",
                          "TotalPointCount", "UserDataCount", "TotalUserDataSize"]
    assert meta["Duration"] == pytest.approx(track.duration_ms / 1000, abs=1e-4)
    assert meta["Fps"] == 24 and meta["Loop"] is False and meta["AreBeziersRestricted"] is True
    assert meta["UserDataCount"] == 0 and meta["TotalUserDataSize"] == 0
    curves = d["Curves"]
    assert [c["Id"] for c in curves] == rig_names(rig)
    assert meta["CurveCount"] == len(curves)
    segs = pts = 0
    names, values = rig_track(track, rig)
    for j, c in enumerate(curves):
        assert set(c) == {"Target", "Id", "Segments"} and c["Target"] == "Parameter"
        s, p, times = recount(c["Segments"])
        segs, pts = segs + s, pts + p
        assert times[0] == 0 and times[-1] == pytest.approx(meta["Duration"])
        assert times == sorted(times) and len(set(times)) == len(times)
        # the curve passes through every frame's value at the frame's start
        point_t = [c["Segments"][0]] + c["Segments"][3::3]
        point_v = [c["Segments"][1]] + c["Segments"][4::3]
        at = np.interp(np.round(np.arange(len(values)) / track.fps, 4), point_t, point_v)
        assert np.abs(at - values[:, j]).max() <= 5e-4  # values to 3 decimals
    assert meta["TotalSegmentCount"] == segs and meta["TotalPointCount"] == pts
    # the run of equal frames keeps only its ends
    assert pts < len(curves) * (len(values) + 1)


def test_motion3_refuses_other_rigs():
    with pytest.raises(ValueError, match="motion3"):
        format_track(make_track(), "motion3", "arkit")


def test_motion3_names_from_config():
    cfg = RigConfig(rig="live2d", names={"ParamMouthOpenY": "PARAM_MOUTH_OPEN_Y"}, ranges={"ParamMouthOpenY": (0, 2)})
    d = json.loads(format_track(make_track(), "motion3", rig_config=cfg))
    plain = json.loads(format_track(make_track(), "motion3"))
    assert [c["Id"] for c in d["Curves"]] == ["PARAM_MOUTH_OPEN_Y", "ParamMouthForm"]
    # in the avatar's range: 0..1 mapped onto 0..2
    got, base = d["Curves"][0]["Segments"][1::3], plain["Curves"][0]["Segments"][1::3]
    assert max(got) == pytest.approx(2 * max(base), abs=1.5e-3) and min(got) == pytest.approx(2 * min(base), abs=1.5e-3)


@pytest.mark.parametrize("rig", ["live2d", "vowels", "ovr", "arkit"])
def test_params_layout(rig):
    track = make_track(fps=30)
    d = json.loads(format_track(track, "params", rig))
    assert d["fps"] == 30 and d["rig"] == rig and d["names"] == rig_names(rig)
    assert len(d["frames"]) == len(track.viseme)
    assert all(len(r) == len(d["names"]) for r in d["frames"])
    np.testing.assert_allclose(d["frames"], rig_track(track, rig)[1], atol=5e-5)


def test_params_default_rig_is_live2d():
    assert json.loads(format_track(make_track(), "params"))["rig"] == "live2d"


LLF_BLENDSHAPES = (
    "EyeBlinkLeft EyeLookDownLeft EyeLookInLeft EyeLookOutLeft EyeLookUpLeft EyeSquintLeft EyeWideLeft EyeBlinkRight "
    "EyeLookDownRight EyeLookInRight EyeLookOutRight EyeLookUpRight EyeSquintRight EyeWideRight JawForward JawRight "
    "JawLeft JawOpen MouthClose MouthFunnel MouthPucker MouthRight MouthLeft MouthSmileLeft MouthSmileRight "
    "MouthFrownLeft MouthFrownRight MouthDimpleLeft MouthDimpleRight MouthStretchLeft MouthStretchRight MouthRollLower "
    "MouthRollUpper MouthShrugLower MouthShrugUpper MouthPressLeft MouthPressRight MouthLowerDownLeft "
    "MouthLowerDownRight MouthUpperUpLeft MouthUpperUpRight BrowDownLeft BrowDownRight BrowInnerUp BrowOuterUpLeft "
    "BrowOuterUpRight CheekPuff CheekSquintLeft CheekSquintRight NoseSneerLeft NoseSneerRight TongueOut").split()
LLF_ROTATIONS = "HeadYaw HeadPitch HeadRoll LeftEyeYaw LeftEyePitch LeftEyeRoll RightEyeYaw RightEyePitch RightEyeRoll"


def test_csv_header_field_by_field():
    track = make_track(fps=30, n=70)
    lines = format_track(track, "csv").splitlines()
    header = lines[0].split(",")
    assert len(LLF_BLENDSHAPES) == 52
    expected = ["Timecode", "BlendShapeCount"] + LLF_BLENDSHAPES + LLF_ROTATIONS.split()
    assert len(header) == len(expected) == 63
    for k, (got, want) in enumerate(zip(header, expected)):
        assert got == want, f"column {k}"
    rows = [r.split(",") for r in lines[1:]]
    assert len(rows) == len(track.viseme)
    assert all(len(r) == 63 for r in rows)
    assert all(r[1] == "61" for r in rows)
    assert [r[0] for r in rows[:2]] == ["00:00:00:00.000", "00:00:00:01.000"]
    assert rows[30][0] == "00:00:01:00.000" and rows[69][0] == "00:00:02:09.000"
    values = rig_track(track, "arkit")[1]
    col = {h: k for k, h in enumerate(header)}
    for name in rig_names("arkit"):
        got = np.array([float(r[col[name[0].upper() + name[1:]]]) for r in rows])
        np.testing.assert_allclose(got, values[:, rig_names("arkit").index(name)], atol=1e-6)
    mouth = {n[0].upper() + n[1:] for n in rig_names("arkit")}
    for h in header[2:]:
        if h not in mouth:
            assert {r[col[h]] for r in rows} == {"0"}, h


def test_timecode():
    assert timecode(0, 24) == "00:00:00:00.000"
    assert timecode(24 * 3661 + 23, 24) == "01:01:01:23.000"
    assert timecode(59, 60) == "00:00:00:59.000"


def test_csv_is_arkit_only():
    with pytest.raises(ValueError, match="arkit"):
        format_track(make_track(), "csv", "ovr")


def test_cli_exports_each_rig_format(speech_wav, tmp_path, capsys):
    cfg = tmp_path / "avatar.toml"
    cfg.write_text('rig = "vowels"\nnames_style = "vrm1"\n')
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "a.motion3.json"), "-q"]) == 0
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "a.csv"), "-q"]) == 0
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "b.motion3.json"), "--rig-config", str(cfg),
                 "-q"]) == 0
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "a.params.json"), "--rig", "arkit", "-q"]) == 0
    m = json.loads((tmp_path / "a.motion3.json").read_text())
    assert [c["Id"] for c in m["Curves"]] == ["ParamMouthOpenY", "ParamMouthForm"]
    opened = m["Curves"][0]["Segments"][1::3]
    assert max(opened) >= 0.5 and min(opened) <= 0.05  # speech opens the mouth, and closes it somewhere
    assert [c["Id"] for c in json.loads((tmp_path / "b.motion3.json").read_text())["Curves"]] == \
        ["aa", "ih", "ou", "ee", "oh"]
    assert (tmp_path / "a.csv").read_text().startswith("Timecode,BlendShapeCount,EyeBlinkLeft,")
    assert json.loads((tmp_path / "a.params.json").read_text())["rig"] == "arkit"
    capsys.readouterr()


def test_cli_errors(speech_wav, tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('rig = "live2d"\n[gains]\nMouthOpen = 2\n')
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "x.motion3.json"), "--rig-config", str(bad)]) != 0
    err = capsys.readouterr().err
    assert str(bad) in err and "MouthOpen" in err
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "x.json"), "--rig", "ovr"]) != 0
    assert "--rig" in capsys.readouterr().err
    assert main(["export", str(speech_wav), "-o", str(tmp_path / "x.motion3.json"), "--rig", "ovr"]) != 0
    assert "ovr" in capsys.readouterr().err
    assert not list(tmp_path.glob("x.*"))


def test_folder_export_with_rig(speech_wav, tmp_path):
    src = tmp_path / "in" / "sub"
    src.mkdir(parents=True)
    shutil.copy(speech_wav, src / "line.wav")
    summary = export_tree(tmp_path / "in", tmp_path / "out", "params", jobs=1, progress=False, rig="ovr")
    assert summary.done == 1 and not summary.failed
    d = json.loads((tmp_path / "out" / "sub" / "line.params.json").read_text())
    assert d["rig"] == "ovr" and d["names"] == rig_names("ovr")


def test_write_track_rig_format(tmp_path):
    out = tmp_path / "t.params.json"
    write_track(make_track(), out, "params", "vowels")
    assert json.loads(out.read_text())["names"] == ["A", "I", "U", "E", "O"]
