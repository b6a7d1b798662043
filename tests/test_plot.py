"""Plots of JSON tracks and contact sheets."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest
import soundfile as sf

from live2d_sync.characters import cli as cli_art
from live2d_sync.characters.character import load_character
from live2d_sync.characters.plot import PlotError, contact_sheet, plot_track, read_json_track


def _track(path: Path, values, sound="speech.wav", step_s=0.2) -> Path:
    cues = [{"start": round(i * step_s, 2), "end": round((i + 1) * step_s, 2), "value": v}
            for i, v in enumerate(values)]
    path.write_text(json.dumps({"metadata": {"soundFile": sound, "duration": round(len(values) * step_s, 2)},
                                "mouthCues": cues}))
    return path


def _wav(path: Path, seconds: float) -> Path:
    t = np.arange(int(seconds * 16000)) / 16000
    sf.write(str(path), (0.2 * np.sin(2 * np.pi * 200 * t)).astype(np.float32), 16000)
    return path


def _cli(*argv) -> int:
    p = argparse.ArgumentParser()
    cli_art.add_commands(p.add_subparsers())
    args = p.parse_args([str(a) for a in argv])
    return args.func(args)


def test_reads_rhubarb_letters_and_canonical_names(tmp_path):
    t = read_json_track(_track(tmp_path / "r.json", ["X", "A", "D", "G", "X"]))
    assert t.mouth_set == "rhubarb"
    assert t.sound_file == tmp_path / "speech.wav"      # relative to the JSON, not the cwd
    assert t.frames(10) == ["X", "X", "A", "A", "D", "D", "G", "G", "X", "X"]
    c = read_json_track(_track(tmp_path / "c.json", ["Neutral", "D", "F", "Ah"]), audio=tmp_path / "x.wav")
    assert c.mouth_set is None                          # canonical names: canonical first
    assert c.sound_file == tmp_path / "x.wav"


@pytest.mark.parametrize("text, msg", [
    ("{not json", "not valid JSON"),
    ('{"metadata": {}}', "no \"mouthCues\""),
    ('{"mouthCues": [{"start": 0, "value": "A"}]}', "mouthCues[0]"),
    ('{"mouthCues": [{"start": 0, "end": 1, "value": "Qq"}]}', "unknown viseme 'Qq'"),
])
def test_bad_tracks_are_named_errors(tmp_path, text, msg):
    (tmp_path / "bad.json").write_text(text)
    with pytest.raises(PlotError, match=None) as e:
        read_json_track(tmp_path / "bad.json")
    assert msg in str(e.value) and "bad.json" in str(e.value)


def test_plot_draws_waveform_track_and_mouths(tmp_path):
    _wav(tmp_path / "speech.wav", 2.4)
    track = read_json_track(_track(tmp_path / "s.json", ["X", "A", "B", "C", "D", "E", "F", "G", "H", "X", "C", "X"]))
    out = plot_track(track, tmp_path / "s.png", load_character("mochi"), width_px=1200)
    img = cv2.imread(str(out))
    assert img is not None and img.shape[1] >= 1000 and img.shape[0] >= 300
    # The waveform (blue) and the mouth strip (Mochi's skin) are both drawn.
    b, g, r = (img[..., i].astype(int) for i in range(3))
    wave = np.count_nonzero((b > r + 60) & (b > 120))
    skin = np.all(np.abs(img.astype(int) - (223, 234, 255)) < 10, axis=2).sum()
    assert wave > 2000 and skin > 5000


def test_cli_plot_warns_but_plots_when_audio_is_missing(tmp_path, capsys):
    j = _track(tmp_path / "t.json", ["Neutral", "Ah", "M", "Oh"], sound="gone.wav")
    assert _cli("plot", j, "-o", tmp_path / "t.png", "--character", "nova") == 0
    assert (tmp_path / "t.png").is_file()
    assert "gone.wav" in capsys.readouterr().err
    _wav(tmp_path / "other.wav", 0.8)
    assert _cli("plot", j, "--audio", tmp_path / "other.wav", "-q") == 0
    assert (tmp_path / "t.png").is_file()        # default output: the track's name with .png
    assert _cli("plot", tmp_path / "none.json") == 2
    assert "none.json: no such file" in capsys.readouterr().err


def test_contact_sheet_shows_every_mouth(tmp_path):
    out = contact_sheet(load_character("nova"), tmp_path / "sheet.png")
    img = cv2.imread(str(out))
    assert img.shape[1] > 1000 and img.shape[0] > 300
    assert _cli("character", "sheet", "mochi", "-o", tmp_path / "m.png") == 0
    assert (tmp_path / "m.png").is_file()


def test_a_frames_track_reads_as_the_same_cues_as_its_json_track(tmp_path, speech_wav):
    """`export --format frames` output plots and renders too: its frames read as the cues the
    json export of the same audio writes."""
    from live2d_sync.engine.formats import write_track
    from live2d_sync.engine.lipsync import track_file

    track = track_file(speech_wav, 24, "rhubarb")
    write_track(track, tmp_path / "t.json", "json")
    write_track(track, tmp_path / "t.frames.json", "frames")
    from_json, from_frames = read_json_track(tmp_path / "t.json"), read_json_track(tmp_path / "t.frames.json")
    assert from_frames.mouth_set == "rhubarb" and from_frames.sound_file is None
    assert [v for _, _, v in from_frames.cues] == [v for _, _, v in from_json.cues]
    # Times to the json's 2 decimals; the last cue ends with the audio in json, with its frame here.
    edges = lambda cues: [t for c in cues for t in c[:2]][:-1]  # noqa: E731
    assert np.allclose(edges(from_frames.cues), edges(from_json.cues), atol=0.006)
    assert from_frames.frames(24) == from_json.frames(24)
