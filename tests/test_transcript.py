"""Transcript-aware export (engine/transcript): pronunciation, the Viterbi alignment, closures,
mismatch fallback and the CLI's --text / folder .txt / --no-text."""
import json
import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest

from live2d_sync.engine.transcript import (TranscriptMismatch, build_script_for, text_for,
                                           track_file_with_text)
from live2d_sync.engine.transcript.align import (COL_AH, GARBAGE, PHONE, SIL, AlignParams, build_script,
                                                 emissions, viterbi)
from live2d_sync.engine.transcript.pronounce import letter_to_sound, pronounce, pronounce_word, words_of
from live2d_sync.engine.visemes import CLOSED, JOINT, MOUTH_SETS, N_JOINT


# --- pronunciation ----------------------------------------------------------------------------

def test_dictionary_words():
    assert pronounce_word("bobby") == (("B", "AA1", "B", "IY0"), True)
    assert pronounce_word("Printing")[0][0] == "P"
    # Possessives and contractions of dictionary words are dictionary words.
    phones, known = pronounce_word("zebra's")
    assert known and phones[-1] == "Z"


def test_unknown_words_never_fail():
    for w in ("mobblewump", "xqzt", "zzz", "ptarmiganesque", "a1b2"):
        phones, known = pronounce_word(w)
        assert phones and all(p.rstrip("012").isalpha() for p in phones)
    # Spelling shows the lips: m, b, p close them.
    assert [p for p in letter_to_sound("mobblewump") if p in ("M", "B", "P")] == ["M", "B", "M", "P"]
    assert pronounce("!!! ... ??? 😀") == []


def test_numbers_punctuation_and_markup():
    assert words_of("Dr. Smith paid $5, on May 3rd, 1840 [laugh] <noise> - 12.5%!") == [
        "doctor", "smith", "paid", "five", "dollars", "on", "may", "third", "eighteen", "forty",
        "twelve", "point", "five", "percent"]
    assert words_of("no, No. 7") == ["no", "number", "seven"]
    assert words_of("2024 students") == ["two", "thousand", "twenty", "four", "students"]
    assert words_of("don't stop") == ["don't", "stop"]


# --- the alignment ------------------------------------------------------------------------------

def _synthetic(script, durations, lead=15, tail=15, p_hit=0.6, seed=0):
    """Probabilities that follow a known path: the script's phone states for the given hops."""
    rng = np.random.default_rng(seed)
    truth = [0] * lead
    for s in np.flatnonzero(script.kind == PHONE):
        truth += [s] * int(durations[len(truth) % len(durations)])
    truth += [0] * tail
    T = len(truth)
    P = rng.dirichlet(np.ones(N_JOINT), size=T) * (1 - p_hit)
    for t, s in enumerate(truth):
        c = script.col[s]
        c = 0 if script.kind[s] != PHONE else (JOINT.index(("Ah", "C")) if c == COL_AH else c)
        P[t, c] += p_hit
    return P, np.array(truth)


def test_viterbi_recovers_a_known_alignment():
    script = build_script(pronounce("my bed popped the blue ball"))
    P, truth = _synthetic(script, [4, 7, 5, 9, 3, 6])
    al = viterbi(emissions(P, np.zeros(len(P), bool), AlignParams()), script)
    # Neighbours of one class ("popped the": T, DH) may trade hops; the classes may not.
    assert (script.col[al.states] == script.col[truth]).mean() > 0.97
    phone = script.kind[truth] == PHONE
    assert (al.states[phone] == truth[phone]).mean() > 0.9
    assert al.skipped_words == 0 and al.garbage_share < 0.05
    # The path is monotone: shapes come in the script's order.
    assert (np.diff(al.states) >= 0).all()


def test_viterbi_skips_a_word_the_speaker_left_out():
    said = build_script(pronounce("my bed popped the ball"))
    P, _ = _synthetic(said, [6, 8, 5])
    script = build_script(pronounce("my bed popped purple umbrella the ball"))
    al = viterbi(emissions(P, np.zeros(len(P), bool), AlignParams()), script)
    assert al.skipped_words >= 1
    assert (np.diff(al.states) >= 0).all()


def test_banded_viterbi_equals_the_full_search():
    """The band follows the best state: with it wide enough, the result is the full search's."""
    script = build_script(pronounce("the quick brown fox jumps over the lazy dog " * 6))
    P, _ = _synthetic(script, [5, 8, 4, 6], seed=1)
    E = emissions(P, np.zeros(len(P), bool), AlignParams())
    full = viterbi(E, script, AlignParams(band=10 ** 6))
    banded = viterbi(E, script, AlignParams(band=64))
    assert full.states.tolist() == banded.states.tolist()


# --- files ----------------------------------------------------------------------------------------

def _closure_runs(labels, closed):
    x = np.concatenate([[0], (np.asarray(labels) == closed).astype(int), [0]])
    return int((np.diff(x) == 1).sum())


@pytest.mark.parametrize("fps", [12, 24, 30, 60])
def test_every_closure_of_the_script_shows(real_dir, fps):
    """BOBBY RIPPED THE LEDGER: B, B and P each close the lips in the output, at every rate."""
    wav = real_dir / "bobby.wav"
    r = track_file_with_text(wav, (real_dir / "bobby.txt").read_text(), fps, "rhubarb")
    assert r.used_text
    script = build_script_for(r)
    states = r.alignment.states
    closed_state = np.isin(script.col[states], [JOINT.index(("M", "A"))])
    # Each closure segment of the path holds a closed frame.
    idx = np.flatnonzero(np.diff(np.concatenate([[0], closed_state.astype(int), [0]])))
    segs = list(zip(idx[::2], idx[1::2]))
    assert len(segs) == 3
    closed = MOUTH_SETS["rhubarb"].index(CLOSED["rhubarb"])
    frame_hop = ((np.arange(len(r.track.viseme)) + 0.5) * 1000 / fps // 10).astype(int)
    for a, b in segs:
        near = np.flatnonzero((frame_hop >= a - 1000 / fps / 10) & (frame_hop < b + 1000 / fps / 10))
        assert (r.track.viseme[near] == closed).any(), (fps, a, b)
    assert _closure_runs(r.track.viseme, closed) >= 3


def test_mismatched_transcript_falls_back_with_a_warning(real_dir):
    from live2d_sync.engine.lipsync import track_file

    wav = real_dir / "LJ001-0002.wav"
    wrong = "Whales migrate thousands of miles through freezing oceans every single year without stopping."
    with pytest.warns(TranscriptMismatch, match="LJ001-0002.wav"):
        r = track_file_with_text(wav, wrong, 24, "rhubarb")
    assert not r.used_text
    assert r.track.viseme.tolist() == track_file(wav, 24, "rhubarb").viseme.tolist()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ok = track_file_with_text(wav, (real_dir / "LJ001-0002.txt").read_text(), 24, "rhubarb")
    assert ok.used_text


def test_text_for(tmp_path):
    (tmp_path / "a.wav").write_bytes(b"")
    assert text_for(tmp_path / "a.wav") is None
    (tmp_path / "a.txt").write_text("hi")
    assert text_for(tmp_path / "a.wav") == tmp_path / "a.txt"


# --- CLI ------------------------------------------------------------------------------------------

def run(*args):
    return subprocess.run([sys.executable, "-m", "live2d_sync.cli", *map(str, args)], capture_output=True,
                          text=True, timeout=300)


def _values(path):
    return [c["value"] for c in json.loads(path.read_text())["mouthCues"]]


def test_cli_text_folder_and_no_text(tmp_path, real_dir):
    wav, txt = real_dir / "bobby.wav", real_dir / "bobby.txt"
    r = run("export", wav, "--text", txt, "-o", tmp_path / "t.json", "--mouth-set", "rhubarb")
    assert r.returncode == 0, r.stderr
    r = run("export", wav, "-o", tmp_path / "p.json", "--mouth-set", "rhubarb")
    assert r.returncode == 0, r.stderr
    with_text, plain = _values(tmp_path / "t.json"), _values(tmp_path / "p.json")
    assert with_text != plain
    assert _closure_runs(with_text, "A") >= 3
    # A folder: the .txt beside each file is used; --no-text ignores it.
    src = tmp_path / "in"
    src.mkdir()
    shutil.copy(wav, src / "bobby.wav")
    shutil.copy(txt, src / "bobby.txt")
    shutil.copy(real_dir / "LJ001-0002.wav", src / "lj.wav")
    (src / "lj.txt").write_text("Whales migrate thousands of miles through freezing oceans every single year.")
    r = run("export", src, "-o", tmp_path / "out", "--mouth-set", "rhubarb", "--jobs", "1", "-q")
    assert r.returncode == 0, r.stderr
    assert _values(tmp_path / "out" / "bobby.json") == with_text
    assert "lj.wav" in r.stdout + r.stderr and "transcript does not match" in r.stdout + r.stderr
    r = run("export", src, "-o", tmp_path / "out2", "--mouth-set", "rhubarb", "--jobs", "1", "-q", "--no-text")
    assert r.returncode == 0, r.stderr
    assert _values(tmp_path / "out2" / "bobby.json") == plain
    # Mistakes are one-line errors.
    r = run("export", src, "--text", txt, "-o", tmp_path / "out3")
    assert r.returncode == 2 and "--text is for one audio file" in r.stderr
    r = run("export", wav, "--text", tmp_path / "missing.txt", "-o", tmp_path / "x.json")
    assert r.returncode == 2 and "missing.txt" in r.stderr
