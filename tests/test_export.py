import json
import xml.etree.ElementTree as ET

import pytest
import soundfile as sf

from live2d_sync.engine.formats import format_track, write_track
from live2d_sync.engine.batch import export_tree
from live2d_sync.engine.lipsync import track_file
from live2d_sync.engine.visemes import CANONICAL


@pytest.fixture(scope="module")
def track(speech_wav):
    return track_file(speech_wav)


@pytest.fixture(scope="module")
def rhubarb_track(speech_wav):
    return track_file(speech_wav, mouth_set="rhubarb")


def test_json_is_rhubarbs_layout(track):
    """Rhubarb JSON: metadata with soundFile and duration; cues contiguous from 0 to the end."""
    d = json.loads(format_track(track, "json"))
    assert d["metadata"]["duration"] == pytest.approx(track.duration_ms / 1000, abs=0.01)
    assert d["metadata"]["soundFile"].endswith("LJ001-0002.wav")
    cues = d["mouthCues"]
    assert cues[0]["start"] == 0
    assert cues[-1]["end"] == pytest.approx(d["metadata"]["duration"], abs=0.01)
    for a, b in zip(cues, cues[1:]):
        assert a["end"] == b["start"] and a["value"] != b["value"]
    assert {c["value"] for c in cues} <= set(CANONICAL)


def test_rhubarb_letters(rhubarb_track):
    cues = json.loads(format_track(rhubarb_track, "json"))["mouthCues"]
    assert {c["value"] for c in cues} <= set("ABCDEFGHX")


def test_tsv_and_xml_match_json(rhubarb_track):
    """TSV lists cue starts and closes with the end time and X; XML holds the same cues."""
    cues = json.loads(format_track(rhubarb_track, "json"))["mouthCues"]
    lines = [l.split("\t") for l in format_track(rhubarb_track, "tsv").splitlines()]
    assert [(float(t), v) for t, v in lines[:-1]] == [(c["start"], c["value"]) for c in cues]
    assert lines[-1][1] == "X" and float(lines[-1][0]) == pytest.approx(rhubarb_track.duration_ms / 1000, abs=0.01)
    root = ET.fromstring(format_track(rhubarb_track, "xml"))
    got = [(float(c.get("start")), float(c.get("end")), c.text) for c in root.find("mouthCues")]
    assert got == [(c["start"], c["end"], c["value"]) for c in cues]
    assert root.find("metadata/duration").text == f"{rhubarb_track.duration_ms / 1000:.2f}"


def test_dat_is_moho_switch_data(track):
    """MohoSwitch1 header, 1-based frames, one line per change, a final rest line."""
    lines = format_track(track, "dat").splitlines()
    assert lines[0] == "MohoSwitch1"
    frames = [int(l.split()[0]) for l in lines[1:]]
    assert frames[0] == 1 and frames == sorted(frames) and len(set(frames)) == len(frames)
    shapes = [l.split()[1] for l in lines[1:-1]]
    assert all(a != b for a, b in zip(shapes, shapes[1:]))
    assert lines[-1].split()[1] == "Neutral"
    # Replaying the switches gives the per-frame track.
    per_frame = []
    for (f, s), (f2, _) in zip([l.split() for l in lines[1:-1]], [l.split() for l in lines[2:]]):
        per_frame += [s] * (int(f2) - int(f))
    assert per_frame == [track.names[v] for v in track.viseme]


def test_frames_format(track):
    """One entry per output frame with probabilities over the 12 visemes and an intensity."""
    d = json.loads(format_track(track, "frames"))
    assert d["fps"] == 24 and d["mouth_set"] == "canonical"
    assert 0 < d["model"]["lookahead_ms"] <= 80
    assert [f["frame"] for f in d["frames"]] == list(range(len(track.viseme)))
    for f in d["frames"]:
        assert set(f["probabilities"]) == set(CANONICAL)
        assert f["t"] == pytest.approx((f["frame"] + 0.5) / 24, abs=1e-6)
        assert 0 <= f["intensity"] <= 1


def test_write_is_atomic(tmp_path, track):
    out = tmp_path / "x" / "t.json"
    write_track(track, out, "json")
    assert json.loads(out.read_text())
    assert [p.name for p in out.parent.iterdir()] == ["t.json"]


def test_folder_export(tmp_path, speech_wav):
    """A folder tree is mirrored, a bad file is reported and skipped, a rerun skips done files."""
    src = tmp_path / "voices"
    (src / "act1" / "scene2").mkdir(parents=True)
    a, sr = sf.read(speech_wav)
    sf.write(src / "act1" / "line1.wav", a, sr)
    sf.write(src / "act1" / "scene2" / "line2.flac", a, sr)
    (src / "act1" / "broken.wav").write_bytes(b"RIFF....garbage")
    out = tmp_path / "tracks"
    s = export_tree(src, out, "tsv", jobs=2, progress=False)
    assert s.files == 3 and s.done == 2 and len(s.failed) == 1 and "broken.wav" in s.failed[0][0]
    assert (out / "act1" / "line1.tsv").exists() and (out / "act1" / "scene2" / "line2.tsv").exists()
    assert not list(out.rglob("*.tmp"))
    assert s.audio_s == pytest.approx(2 * len(a) / sr, rel=0.01)
    again = export_tree(src, out, "tsv", jobs=1, progress=False)
    assert again.skipped == 2 and again.done == 0
    assert "2 already done" in again.text() and "1 failed" in again.text()
    assert again.text().count("broken.wav") == 1       # the file, then what is wrong with it


def test_frames_file_entries_equal_stream_frames(track):
    """Each entry of the frames file is exactly the stream's Frame.to_dict for that frame."""
    d = json.loads(format_track(track, "frames"))
    assert d["frames"] == [f.to_dict() for f in track.frames]


def test_numbers_looked_up_are_the_numbers_formatted():
    """The frames format's table of spelled numbers gives exactly what formatting each gives,
    ties (0.03125, 0.0625) included; values outside [0, 1] are formatted one by one."""
    import numpy as np

    from live2d_sync.engine.formats.frames import _spelled

    rng = np.random.default_rng(0)
    v = np.concatenate([rng.random(200000), np.arange(10001) / 10000, (np.arange(20000) + 0.5) / 20000,
                        [0.0, 1.0, 0.03125, 0.0625, 0.0005, 0.9995]]).astype(np.float32)
    assert _spelled(v, 4, False, True) == [f"{x:.4f}" for x in v.tolist()]
    assert _spelled(v, 3, True, True) == [repr(round(x, 3)) for x in v.tolist()]
    odd = np.array([-0.0, -1e-6, 1.00007, 0.5], np.float32)
    assert _spelled(odd, 4, False, True) == [f"{x:.4f}" for x in odd.tolist()]


def test_long_frames_file_entries_equal_stream_frames():
    """A track long enough for the table look-ups still writes each frame's Frame.to_dict."""
    import numpy as np

    from live2d_sync.engine.lipsync import Track

    rng = np.random.default_rng(1)
    n = 12000
    p = rng.dirichlet(np.ones(len(CANONICAL)) * 0.3, size=n).astype(np.float32)
    t = Track(60, "rhubarb", n * 1000 / 60, rng.integers(0, 9, n), p, rng.random(n).astype(np.float32), 72.5, "m")
    d = json.loads(format_track(t, "frames"))
    assert d["frames"] == [f.to_dict() for f in t.frames]


def test_xml_escaping_is_saxutils():
    from xml.sax.saxutils import escape

    from live2d_sync.engine.formats.common import escape_xml as _escape

    for s in ("a&b<c>d", "&amp;<<>>", "plain", "\"quotes' & <tags>", ""):
        assert _escape(s) == escape(s)


@pytest.mark.parametrize("jobs", [1, 2])
def test_folder_export_reports_a_truncated_file_and_exports_what_is_there(tmp_path, speech_wav, jobs):
    """A truncated WAV in a folder is exported (the track of what it holds) and its warning is
    in the summary, naming it; a file too short for one frame is a failure naming it."""
    src = tmp_path / "voices"
    src.mkdir()
    data = speech_wav.read_bytes()
    (src / "cut.wav").write_bytes(data[:len(data) * 2 // 3])
    (src / "stub.wav").write_bytes(data[:100])
    sf.write(src / "part.wav", sf.read(src / "cut.wav", dtype="int16")[0], 16000, subtype="PCM_16")
    s = export_tree(src, tmp_path / "out", "json", jobs=jobs, progress=False)
    assert s.files == 3 and s.done == 2 and [p for p, _ in s.failed] == [str(src / "stub.wav")]
    assert "stub.wav: too short" in s.failed[0][1]
    assert s.warned == [(str(src / "cut.wav"),
                         f"{src / 'cut.wav'}: truncated: header says 1.90 s, file holds 1.27 s; using what is there")]
    text = s.text()
    assert f"  warning: {src / 'cut.wav'}: truncated: header says 1.90 s, file holds 1.27 s" in text
    assert f"  failed: {src / 'stub.wav'}: too short" in text
    cut, part = (json.loads((tmp_path / "out" / n).read_text())["mouthCues"] for n in ("cut.json", "part.json"))
    assert cut == part


def test_folder_export_of_a_folder_with_no_audio_is_an_error(tmp_path):
    """Not "0 audio files: 0 exported": an error naming the folder."""
    import re

    from live2d_sync.engine.audio import AudioError

    (tmp_path / "in" / "sub").mkdir(parents=True)
    (tmp_path / "in" / "notes.txt").write_text("no audio here")
    (tmp_path / "in" / ".hidden.wav").write_bytes(b"")
    with pytest.raises(AudioError, match=re.escape(f"{tmp_path / 'in'}: no audio files in this folder or under it "
                                                   "(looked for .wav, .flac")):
        export_tree(tmp_path / "in", tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()
