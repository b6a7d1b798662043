import json
import subprocess
import sys

import pytest


def run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "live2d_sync.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300, **kw)


def test_export_file(tmp_path, speech_wav):
    """`export speech.wav -o speech.json` writes Rhubarb JSON with the chosen set and rate."""
    out = tmp_path / "speech.json"
    r = run("export", speech_wav, "-o", out, "--mouth-set", "rhubarb", "--fps", "30")
    assert r.returncode == 0, r.stderr
    cues = json.loads(out.read_text())["mouthCues"]
    assert {c["value"] for c in cues} <= set("ABCDEFGHX")
    r = run("export", speech_wav, "-o", tmp_path / "f.json", "--format", "frames", "--fps", "60")
    d = json.loads((tmp_path / "f.json").read_text())
    assert d["fps"] == 60 and len(d["frames"]) == 114


@pytest.mark.parametrize("content,msg", [(None, "no such file"), (b"", "empty"), (b"\0" * 44, "not readable")])
def test_export_errors(tmp_path, content, msg):
    """Bad input: a one-line error naming the file and the problem, exit 2, no traceback."""
    p = tmp_path / "bad.wav"
    if content is not None:
        p.write_bytes(content)
    r = run("export", p, "-o", tmp_path / "o.json")
    assert r.returncode == 2
    assert msg in r.stderr and "bad.wav" in r.stderr and "Traceback" not in r.stderr


def test_export_silent_file_is_an_error(tmp_path):
    import numpy as np
    import soundfile as sf

    sf.write(tmp_path / "quiet.wav", np.zeros(16000), 16000)
    r = run("export", tmp_path / "quiet.wav")
    assert r.returncode == 2 and "silent" in r.stderr


def test_export_truncated_file_warns_on_stderr_and_writes_what_is_there(tmp_path, speech_wav):
    """A WAV cut mid-file: exit 0, a one-line warning naming it and what is missing, and the
    track of the part it holds."""
    import soundfile as sf

    data = speech_wav.read_bytes()
    cut = tmp_path / "speech.wav"
    cut.write_bytes(data[:len(data) * 2 // 3])
    r = run("export", cut, "-o", tmp_path / "speech.json")
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines() == [
        f"live2d-sync: warning: {cut}: truncated: header says 1.90 s, file holds 1.27 s; using what is there"]
    sf.write(tmp_path / "part.wav", sf.read(cut, dtype="int16")[0], 16000, subtype="PCM_16")
    assert run("export", tmp_path / "part.wav", "-o", tmp_path / "part.json").returncode == 0
    cues = [json.loads((tmp_path / n).read_text())["mouthCues"] for n in ("speech.json", "part.json")]
    assert cues[0] == cues[1] and len(cues[0]) > 1


def test_export_errors_for_too_little_audio_or_nan_name_the_file(tmp_path, speech_wav):
    """Less audio than a frame (a WAV cut after 100 bytes, a single sample) is "too short",
    NaN samples are named, each a one-line error with the file's name, exit 2, nothing written."""
    import numpy as np
    import soundfile as sf

    (tmp_path / "cut.wav").write_bytes(speech_wav.read_bytes()[:100])
    sf.write(tmp_path / "one.wav", np.zeros(1, np.float32), 16000)
    x = np.full(16000, 0.1, np.float32)
    x[3] = np.nan
    sf.write(tmp_path / "nan.wav", x, 16000, subtype="FLOAT")
    for name, msg in [("cut.wav", "too short: 1.75 ms of audio; one frame at 24 fps needs more than 20.8 ms"),
                      ("one.wav", "too short: 0.0625 ms of audio"),
                      ("nan.wav", "contains NaN or infinite samples")]:
        r = run("export", tmp_path / name, "-o", tmp_path / "o.json")
        assert r.returncode == 2, r.stderr
        assert f"live2d-sync: error: {tmp_path / name}: {msg}" in r.stderr
        assert "silent" not in r.stderr and "Traceback" not in r.stderr
        assert not (tmp_path / "o.json").exists()


def test_export_folder_without_audio_is_an_error_and_warnings_reach_the_summary(tmp_path, speech_wav):
    """A folder with no audio files: exit 2, naming the folder. A folder with a truncated WAV:
    exported (exit 0), the summary has a warning line naming it."""
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "readme.txt").write_text("no audio")
    r = run("export", tmp_path / "empty", "-o", tmp_path / "out")
    assert r.returncode == 2
    assert f"live2d-sync: error: {tmp_path / 'empty'}: no audio files in this folder" in r.stderr
    (tmp_path / "voices").mkdir()
    data = speech_wav.read_bytes()
    (tmp_path / "voices" / "cut.wav").write_bytes(data[:len(data) * 2 // 3])
    r = run("export", tmp_path / "voices", "-o", tmp_path / "out", "-q", "--jobs", "1")
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("1 audio files: 1 exported")
    assert (f"  warning: {tmp_path / 'voices' / 'cut.wav'}: truncated: header says 1.90 s, file holds 1.27 s; "
            "using what is there") in r.stdout
    assert (tmp_path / "out" / "cut.json").exists()


def test_eval_prints_table(real_dir, tmp_path):
    """`eval DIR` prints both sets' tables and writes results and confusion PNGs."""
    r = run("eval", real_dir, "--out", tmp_path, "-q", "--group-by", "speaker")
    assert r.returncode == 0, r.stderr
    assert "### rhubarb set" in r.stdout and "### canonical set" in r.stdout and "closed R±1" in r.stdout
    assert "| speaker=mfa-m1 (1 clip) |" in r.stdout
    assert (tmp_path / "confusion_rhubarb.png").stat().st_size > 1000
    res = json.loads((tmp_path / "results.json").read_text())["rhubarb"]
    assert res["overall"]["strict"] >= 0 and set(res["groups"]) == {"LJ", "mfa-m1", "praatio-bobby"}
    r = run("eval", real_dir, "-q", "--group-by", "voice")
    assert r.returncode == 2 and "no column 'voice'" in r.stderr and "Traceback" not in r.stderr
    r = run("eval", real_dir, "-q", "--group-by", "speaker", "--sweep-closed-gain", "1,2")
    assert r.returncode == 2 and "--group-by" in r.stderr


def test_eval_names_what_a_folder_lacks_before_any_work(real_dir, tmp_path):
    """A clip whose phones are missing, a manifest with a broken duration or no clips, and
    unreadable audio each stop `eval` with the file and the problem, not a traceback."""
    import shutil

    uid = "LJ001-0002"
    shutil.copy(real_dir / f"{uid}.wav", tmp_path / f"{uid}.wav")
    manifest = tmp_path / "manifest.tsv"
    cases = [("id\tduration_s\n" + f"{uid}\t1.9\n", None, f"{uid}.phones.tsv: no such file"),
             ("id\tduration_s\n" + f"{uid}\tlong\n", "phones", "is not a number"),
             ("id\tduration_s\n", "phones", "lists no clips"),
             ("id\tduration_s\n" + f"{uid}\t1.9\n", "garbage", "not readable audio")]
    for text, extra, msg in cases:
        manifest.write_text(text)
        if extra == "phones":
            shutil.copy(real_dir / f"{uid}.phones.tsv", tmp_path / f"{uid}.phones.tsv")
        if extra == "garbage":
            (tmp_path / f"{uid}.wav").write_text("not audio")
        r = run("eval", tmp_path, "-q")
        assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (msg, r.stderr)


def test_corpus_build_refuses_what_would_render_nothing(tmp_path, monkeypatch, capsys):
    """An unknown engine, a missing text file, or an engine asked for by name that is not
    installed stop `corpus build` with the reason, where it used to write an empty corpus."""
    r = run("corpus", "build", "-o", tmp_path / "c", "--engines", "flite,flight", "-q")
    assert r.returncode == 2 and "unknown engine 'flight'" in r.stderr
    r = run("corpus", "build", "-o", tmp_path / "c", "--text", tmp_path / "nope.txt", "--engines", "flite")
    assert r.returncode == 2 and "nope.txt: no such text file" in r.stderr and "Traceback" not in r.stderr
    from live2d_sync import cli
    from live2d_sync.training import synth as tts
    from live2d_sync.training.corpus import ENGINES

    monkeypatch.setattr(tts, "available_engines", lambda: {e: e != "espeak" for e in ENGINES})
    text = tmp_path / "s.txt"
    text.write_text("s1\tThe boy was there.\n")
    assert cli.main(["corpus", "build", "-o", str(tmp_path / "c"), "--text", str(text), "--engines", "espeak", "-q"]) == 2
    assert "not installed here: espeak" in capsys.readouterr().err
    assert not (tmp_path / "c").exists()


def test_corpus_revoice_names_what_is_wrong(tmp_path):
    """`corpus revoice` on a folder that is not a corpus, or into its own source, says so and writes nothing."""
    r = run("corpus", "revoice", tmp_path / "none", "-o", tmp_path / "rv", "-q")
    assert r.returncode == 2 and "none has no manifest.tsv" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "manifest.tsv").write_text("id\tduration_s\n")
    r = run("corpus", "revoice", tmp_path / "c", "-o", tmp_path / "c", "-q")
    assert r.returncode == 2 and "output other than the source" in r.stderr
    assert not (tmp_path / "rv").exists()


def test_export_format_follows_the_output_name(tmp_path, speech_wav):
    """`-o x.tsv` writes TSV, not JSON under a .tsv name; --format, when given, decides."""
    starts = {"x.tsv": "0.00\t", "x.xml": "<?xml", "x.dat": "MohoSwitch1", "x.frames.json": '{"model"',
              "x.json": "{", "x.txt": "{"}
    for name, start in starts.items():
        assert run("export", speech_wav, "-o", tmp_path / name, "-q").returncode == 0
        assert (tmp_path / name).read_text().startswith(start), name
    assert json.loads((tmp_path / "x.txt").read_text())["mouthCues"]
    assert run("export", speech_wav, "-o", tmp_path / "y.tsv", "--format", "dat", "-q").returncode == 0
    assert (tmp_path / "y.tsv").read_text().startswith("MohoSwitch1")


def test_a_model_file_that_is_missing_or_not_onnx_is_one_clear_error(tmp_path, speech_wav):
    """`model`, `export` (a file or a folder) and `eval` name a --model that is missing or is
    not an ONNX model, where onnxruntime's traceback came through before."""
    (tmp_path / "voices").mkdir()
    (tmp_path / "voices" / "a.wav").write_bytes(speech_wav.read_bytes())
    notes = tmp_path / "notes.onnx"
    notes.write_text("not a model")
    for bad, msg in [(notes, "notes.onnx is not an ONNX model"), (tmp_path / "nope.onnx", "nope.onnx does not exist")]:
        for args in (["model", bad], ["export", speech_wav, "-o", tmp_path / "a.json", "--model", bad],
                     ["export", tmp_path / "voices", "-o", tmp_path / "tracks", "--model", bad, "-q"]):
            r = run(*args)
            assert r.returncode == 2 and msg in r.stderr and "Traceback" not in r.stderr, (args, r.stderr)
            assert r.stderr.count(msg) == 1


def test_a_folder_export_onto_a_file_is_refused(tmp_path, speech_wav):
    """`export voices/ -o a.json` with a.json a file stops at once, instead of failing every file."""
    (tmp_path / "voices" / "act1").mkdir(parents=True)
    (tmp_path / "voices" / "act1" / "a.wav").write_bytes(speech_wav.read_bytes())
    (tmp_path / "a.json").write_text("{}")
    r = run("export", tmp_path / "voices", "-o", tmp_path / "a.json", "-q")
    assert r.returncode == 2 and "a.json is a file" in r.stderr and (tmp_path / "a.json").read_text() == "{}"


def test_model_info():
    """`model` shows the shipped model's lookahead, members, closure factor and their records."""
    r = run("model")
    assert r.returncode == 0
    info = json.loads(r.stdout)
    assert info["lookahead_ms"] <= 80
    assert sum(info["members"]) == info["hidden_size"] and info["closed_gain"] > 0
    assert "history" not in r.stdout and len(info["training"]["ensemble"]) == len(info["members"])


def test_timeline_passes_are_switchable(tmp_path, speech_wav):
    """Turning the noise filter off can only add shape changes; --min-hold-ms 125 can only remove them."""
    def changes(*opts):
        out = tmp_path / "t.json"
        r = run("export", speech_wav, "-o", out, "-q", *opts)
        assert r.returncode == 0, r.stderr
        return len(json.loads(out.read_text())["mouthCues"])

    default = changes()
    assert changes("--no-noise-filter") >= default
    assert changes("--min-hold-ms", "125") <= default


def test_quiet_voice_flags(tmp_path, speech_wav):
    """A recording 30 dB under its normal level keeps its closures by default; with
    --silence-below-voice-db 0 and --no-voice-level-match (the engine before them) the mouth rests
    through much of the speech and loses them; a negative level is refused."""
    import soundfile as sf

    from live2d_sync.engine.audio import load_audio

    quiet = tmp_path / "quiet.wav"
    sf.write(quiet, load_audio(speech_wav) * 10 ** (-30 / 20), 16000, subtype="PCM_16")

    def seconds(*opts):
        out = tmp_path / "q.json"
        r = run("export", quiet, "-o", out, "-q", "--mouth-set", "rhubarb", *opts)
        assert r.returncode == 0, r.stderr
        cues = json.loads(out.read_text())["mouthCues"]
        return {v: sum(c["end"] - c["start"] for c in cues if c["value"] == v) for v in ("A", "X")}

    default = seconds()
    before = seconds("--silence-below-voice-db", "0", "--no-voice-level-match")
    assert default["A"] > 0.1 and before["A"] < default["A"] / 2
    assert before["X"] > 3 * default["X"]
    r = run("export", quiet, "-o", tmp_path / "x.json", "--silence-below-voice-db", "-5")
    assert r.returncode != 0 and "--silence-below-voice-db" in r.stderr


def test_closure_factor_flag(tmp_path, speech_wav):
    """--closed-gain above 1 closes the mouth more often; a factor of 0 or less is refused."""
    def closed(*opts):
        out = tmp_path / "c.json"
        r = run("export", speech_wav, "-o", out, "-q", "--mouth-set", "rhubarb", *opts)
        assert r.returncode == 0, r.stderr
        return sum(c["end"] - c["start"] for c in json.loads(out.read_text())["mouthCues"] if c["value"] == "A")

    assert closed("--closed-gain", "5") > closed("--closed-gain", "0.5")
    r = run("export", speech_wav, "-o", tmp_path / "x.json", "--closed-gain", "0")
    assert r.returncode != 0 and "--closed-gain" in r.stderr


def test_combining_models_needs_two(tmp_path):
    from live2d_sync.engine.model import shipped_model_path

    for cmd in ("average", "ensemble"):
        r = run(cmd, shipped_model_path(), "-o", tmp_path / "x.onnx")
        assert r.returncode != 0 and "at least two" in r.stderr


@pytest.mark.parametrize("flag", ["--delay-hops", "--false-closure-weight", "--snap-closures-ms"])
def test_train_refuses_a_negative_setting(tmp_path, flag):
    """`train --delay-hops -1` (or a negative loss weight) names the flag and stops before reading any corpus."""
    pytest.importorskip("torch", reason="training needs the 'train' extra")
    r = run("train", tmp_path / "no-corpus", "-o", tmp_path / "x.onnx", flag, "-1")
    assert r.returncode != 0 and flag in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "x.onnx").exists()


def test_train_refuses_snap_all_stops_without_a_radius(tmp_path):
    """`train --snap-all-stops` alone would change nothing, so it is refused, naming what it needs."""
    pytest.importorskip("torch", reason="training needs the 'train' extra")
    r = run("train", tmp_path / "no-corpus", "-o", tmp_path / "x.onnx", "--snap-all-stops")
    assert r.returncode != 0 and "--snap-closures-ms" in r.stderr and "Traceback" not in r.stderr


def test_train_names_a_missing_corpus_or_start(tmp_path):
    """`train` on a folder that is not a corpus, or from a start that does not exist, says which, with no traceback."""
    pytest.importorskip("torch", reason="training needs the 'train' extra")
    r = run("train", tmp_path / "no-corpus", "-o", tmp_path / "x.onnx")
    assert r.returncode == 2 and "no-corpus" in r.stderr and "Traceback" not in r.stderr
    r = run("train", tmp_path / "no-corpus", "-o", tmp_path / "x.onnx", "--init", tmp_path / "gone.pt")
    assert r.returncode == 2 and "gone.pt" in r.stderr and "Traceback" not in r.stderr
    (tmp_path / "notes.onnx").write_text("not a model")
    r = run("train", tmp_path / "no-corpus", "-o", tmp_path / "x.onnx", "--init", tmp_path / "notes.onnx")
    assert r.returncode == 2 and "notes.onnx is not an ONNX model" in r.stderr and "Traceback" not in r.stderr
