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
        # (a closure's states but its last are passed in one hop each)
        truth += [s] * (int(durations[len(truth) % len(durations)]) if script.stay[s] else 1)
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


def _reference_viterbi(E, script, params):
    """The graph of align.viterbi searched the plain way: every state, every hop, each state's
    predecessors listed (stay, unless it is a closure's state but the last; advance; a jump over
    the optional states before it; from the gap before the word before, skipping it), and the
    same end rule. -> (states, score)."""
    S, T = script.n_states, len(E)
    kind, col = script.kind, script.col
    opt = kind != PHONE
    enter = np.where(kind == GARBAGE, -params.garbage_enter, np.where(kind == SIL, -params.silence_enter, 0.0))
    sil = np.flatnonzero(kind == SIL)
    preds = []
    for s in range(S):
        p = [(s, 0.0, 0)] if script.stay[s] else []
        if s >= 1:
            p.append((s - 1, enter[s], 1))
        if s >= 2 and opt[s - 1]:
            p.append((s - 2, enter[s], 2))
        if s >= 3 and opt[s - 1] and opt[s - 2]:
            p.append((s - 3, enter[s], 3))
        if kind[s] == SIL and s != sil[0]:
            p.append((sil[np.searchsorted(sil, s) - 1] + 1, -params.word_skip, 4))
        preds.append(p)
    delta = np.full(S, -np.inf)
    delta[:3] = E[0, col[:3]] + np.where(np.arange(3) > 0, enter[:3], 0.0)
    back = np.zeros((T, S), np.int64)
    for t in range(1, T):
        new = np.full(S, -np.inf)
        for s in range(S):
            best, arg = -np.inf, s
            for q, w, _ in preds[s]:
                if delta[q] + w > best:
                    best, arg = delta[q] + w, q
            new[s] = best + E[t, col[s]]
            back[t, s] = arg
        delta = new
    remaining = len(script.words) - script.word + (kind == PHONE)
    remaining[-3:] = np.where(kind[-3:] == PHONE, 0, remaining[-3:])
    total = delta - params.word_skip * remaining
    s = int(total.argmax())
    score = float(total[s])
    states = [s]
    for t in range(T - 1, 0, -1):
        s = int(back[t, s])
        states.append(s)
    return np.array(states[::-1]), score


@pytest.mark.parametrize("chunk", [1, 5, 16, 32])
@pytest.mark.parametrize("case", ["word left out", "noise between words"])
def test_viterbi_is_the_exact_search_of_its_graph(chunk, case):
    """The chunked numpy search (band moved per chunk of hops, backpointers read per chunk)
    finds the path the plain search of the same graph finds, word skips and garbage included."""
    said = build_script(pronounce("my bed popped the ball"))
    P, truth = _synthetic(said, [6, 8, 5])
    if case == "word left out":
        script = build_script(pronounce("my bed popped purple umbrella the ball"))
    else:
        script = said
        cut = int(np.flatnonzero(said.word[truth] == 3)[-1]) + 1         # after "popped"
        noise = np.full((25, N_JOINT), 0.1 / N_JOINT)
        noise[:, JOINT.index(("Ee", "C"))] += 0.9
        P = np.concatenate([P[:cut], noise, P[cut:]])
    silent = np.zeros(len(P), bool)
    silent[:6] = True
    params = AlignParams(band=10 ** 6, recentre_hops=chunk)
    E = emissions(P, silent, params)
    al = viterbi(E, script, params)
    ref_states, ref_score = _reference_viterbi(E, script, params)
    assert (al.skipped_words >= 1) if case == "word left out" else (al.garbage_share > 0)
    assert al.states.tolist() == ref_states.tolist()
    assert abs(al.score - ref_score) < 1e-4 * abs(ref_score)


def test_a_closure_lasts_at_least_its_minimum():
    from live2d_sync.engine.transcript.align import CLOSURE_MIN_HOPS

    closed = JOINT.index(("M", "A"))
    script = build_script(pronounce("a map"))
    c = np.flatnonzero(script.col == closed)
    assert len(c) == 2 * CLOSURE_MIN_HOPS                       # M and P, each a run of states
    assert script.stay[c].tolist() == ([False] * (CLOSURE_MIN_HOPS - 1) + [True]) * 2
    assert build_script(pronounce("a map"), closure_hops=1).stay.all()
    # The model hears the P for two hops only: the path still gives it the minimum.
    said = build_script(pronounce("a map"), closure_hops=1)
    P, truth = _synthetic(said, [8])
    p_hops = np.flatnonzero(np.array(said.phone, dtype=object)[truth] == "P")
    P[p_hops[2:]] = P[p_hops[2:] - 10]                           # the rest of it sounds like the vowel
    al = viterbi(emissions(P, np.zeros(len(P), bool), AlignParams()), script)
    runs = np.diff(np.flatnonzero(np.diff(np.concatenate([[0], (script.col[al.states] == closed).astype(int), [0]]))))[::2]
    assert len(runs) == 2 and (runs >= CLOSURE_MIN_HOPS).all()


def test_a_frame_shows_a_closure_that_covers_a_third_of_it():
    from live2d_sync.engine.transcript import closure_frames

    def frames(hops, n_hops=40, n_frames=16, cover=1 / 3):
        mask = np.zeros(n_hops, bool)
        mask[hops[0]:hops[1]] = True
        return sorted(set(closure_frames(mask, 10, 24, n_frames, cover).tolist()))

    # 24 fps: frame k spans [41.7 k, 41.7 (k + 1)) ms; a third of it is 13.9 ms.
    assert frames((5, 9)) == [1]                 # 50-90 ms: 6.7 ms of frame 2 is too little
    assert frames((2, 9)) == [0, 1]              # 20-90 ms: 21.7 ms of frame 0
    assert frames((2, 9), cover=0.6) == [1]      # (frame 1 holds the middle)
    assert frames((7, 8)) == [1]                 # one hop: the frame holding its middle
    assert frames((38, 40), n_frames=9) == []    # past the track's end: nothing
    assert frames((0, 0)) == []


def test_a_stop_after_a_pause_closes_the_lips_before_its_burst():
    from live2d_sync.engine.transcript import stop_closure_phase
    from live2d_sync.engine.transcript.align import Alignment, joint_labels

    script = build_script(pronounce("my bed"), closure_hops=1)
    phones = np.flatnonzero(script.kind == PHONE)
    b = int(phones[[script.phone[i] for i in phones].index("B")])
    m = int(phones[0])
    gap_before_b = b - 2                          # the silence between the words
    states = [0] * 20 + [m] * 6 + list(range(m + 1, gap_before_b)) * 5
    states = sorted(states) + [gap_before_b] * 20 + [b] * 2 + [b + 1] * 8 + [b + 2] * 4 + [b + 3] * 10
    al = Alignment(np.array(states), 0.0, 0.0, 0.0, 0)
    P = np.full((len(states), N_JOINT), 1 / N_JOINT)
    joint = joint_labels(al, script, P, 10)
    out = stop_closure_phase(joint, al, script, 10, ms=60)
    closed = JOINT.index(("M", "A"))
    first_b = states.index(b)
    assert (out[first_b - 6:first_b] == closed).all()       # 60 ms of the pause before B
    assert (out[:first_b - 6] == joint[:first_b - 6]).all()  # and nothing else: not before M
    assert (out[first_b:] == joint[first_b:]).all()
    assert (joint[first_b - 6:first_b] != closed).all()      # (the input is not changed)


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
