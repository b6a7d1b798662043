
import tempfile
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from live2d_sync.training.align import dtw_path, snap_closures, transfer_phones
from live2d_sync.training.evaluate import Counts, truth_frames
from live2d_sync.training.synth import Voice, flite


def test_dtw_recovers_a_time_stretch():
    """A sequence and its slowed copy align along the stretch."""
    rng = np.random.default_rng(0)
    a = rng.normal(size=(60, 4)).cumsum(0)
    b = np.repeat(a, 2, axis=0)  # twice as slow
    path = dtw_path(a, b)
    assert tuple(path[0]) == (0, 0) and tuple(path[-1]) == (59, 119)
    assert np.all(np.diff(path, axis=0) >= 0)
    assert np.max(np.abs(path[:, 1] // 2 - path[:, 0])) <= 1


def test_transfer_between_voices_matches_their_exact_labels(tmp_path):
    """Warping one voice's labels onto another voice's rendition mostly matches its exact labels."""
    text = "Will we ever forget it, Philip? My mother made a blue map."
    ref = flite(text, tmp_path / "ref.wav", Voice("flite", "slt"))
    tgt = flite(text, tmp_path / "tgt.wav", Voice("flite", "awb", rate_pct=85))
    ra, _ = sf.read(tmp_path / "ref.wav", dtype="float32")
    ta, _ = sf.read(tmp_path / "tgt.wav", dtype="float32")
    warped = transfer_phones(ra, ref, ta)
    assert warped[0][0] == 0 and warped[-1][1] == pytest.approx(len(ta) / 16000)
    dur_ms = len(ta) / 16
    truth = truth_frames(tgt, dur_ms, 24, "rhubarb")
    got = truth_frames(warped, dur_ms, 24, "rhubarb")
    m = Counts(9).add(truth, got, 1, dur_ms / 1000).metrics()
    assert m["tol1"] > 0.75


def test_label_own_recordings(tmp_path):
    """Readings named by sentence id become a labelled corpus folder that training reads."""
    from live2d_sync.training.align import label_own_recordings
    from live2d_sync.training.corpus import build_corpus, read_manifest
    from live2d_sync.engine.visemes import read_phones

    text = tmp_path / "s.txt"
    text.write_text("s1\tThe boy was there when the sun rose.\n")
    ref = tmp_path / "ref"
    build_corpus(text, ref, variants_per_voice=1, engines=("flite",), progress=False, jobs=1)
    rec = tmp_path / "me"
    rec.mkdir()
    exact = flite("The boy was there when the sun rose.", rec / "s1.wav", Voice("flite", "rms", 90))
    rows = label_own_recordings(rec, ref, tmp_path / "own", progress=False)
    assert [r["id"] for r in rows] == ["own__s1"] and read_manifest(tmp_path / "own")[0]["sentence"] == "s1"
    warped = read_phones(tmp_path / "own" / "own__s1.phones.tsv")
    dur_ms = sf.info(str(rec / "s1.wav")).duration * 1000
    m = Counts(9).add(truth_frames(exact, dur_ms, 24, "rhubarb"), truth_frames(warped, dur_ms, 24, "rhubarb"),
                      1, dur_ms / 1000).metrics()
    assert m["tol1"] > 0.75
    (rec / "zzz.wav").write_bytes((rec / "s1.wav").read_bytes())
    with pytest.raises(ValueError, match="zzz"):
        label_own_recordings(rec, ref, tmp_path / "own2", progress=False)


def _vowel_closure_vowel(closure_s=(0.300, 0.380), total_s=0.7, sr=16000):
    """A voiced vowel (a harmonic buzz) with a silent lip closure in it, as (audio, sample rate)."""
    t = np.arange(int(total_s * sr)) / sr
    x = sum(np.sin(2 * np.pi * 120 * k * t) / k for k in range(1, 30)).astype(np.float32) * 0.1
    a, b = (int(v * sr) for v in closure_s)
    x[a:b] *= 0.003    # what leaks through closed lips: 50 dB down
    return x, sr


def test_snap_closures_moves_closure_edges_to_the_sound():
    """A P labelled 30 ms early and 25 ms late is moved to where the sound stops and restarts."""
    audio, sr = _vowel_closure_vowel()
    phones = [(0.0, 0.27, "AA1"), (0.27, 0.405, "P"), (0.405, 0.7, "AA1")]
    snapped = snap_closures(audio, phones, sr)
    assert [p for _, _, p in snapped] == ["AA1", "P", "AA1"]
    assert snapped[1][0] == pytest.approx(0.300, abs=0.004)
    assert snapped[1][1] == pytest.approx(0.380, abs=0.004)
    # The neighbours take up the difference: still contiguous from 0 to the end.
    assert snapped[0] == (0.0, snapped[1][0], "AA1") and snapped[2] == (snapped[1][1], 0.7, "AA1")


def test_snap_closures_leaves_what_the_sound_does_not_show():
    """Edges with no clear change within the radius, edges against silence and other phones stay put."""
    audio, sr = _vowel_closure_vowel()
    # No closure within 40 ms of this B's edges: the sound is the steady vowel there.
    far = [(0.0, 0.10, "AA1"), (0.10, 0.18, "B"), (0.18, 0.7, "AA1")]
    assert snap_closures(audio, far, sr) == far
    # A closure after a pause keeps its start (the mouth is shut in the pause either way); a T
    # (tongue, not lips) is not moved at all.
    after_pause = [(0.0, 0.27, "sil"), (0.27, 0.405, "M"), (0.405, 0.7, "AA1")]
    snapped = snap_closures(audio, after_pause, sr)
    assert snapped[1][0] == 0.27 and snapped[1][1] == pytest.approx(0.380, abs=0.004)
    tongue = [(0.0, 0.27, "AA1"), (0.27, 0.405, "T"), (0.405, 0.7, "AA1")]
    assert snap_closures(audio, tongue, sr) == tongue
    assert snap_closures(audio, far, sr, radius_ms=0) == far


def test_snap_closures_keeps_every_phone_a_minimum_length():
    """A neighbour shorter than the move is not swallowed: each phone keeps at least 10 ms."""
    audio, sr = _vowel_closure_vowel()
    # The sound stops at 300 ms, inside the 20 ms L before this late-labelled P.
    phones = [(0.0, 0.31, "AA1"), (0.31, 0.33, "L"), (0.33, 0.405, "P"), (0.405, 0.7, "AA1")]
    snapped = snap_closures(audio, phones, sr, radius_ms=60)
    assert snapped[1][2] == "L" and snapped[1][1] - snapped[1][0] >= 0.010 - 1e-9
    assert snapped[2][1] == pytest.approx(0.380, abs=0.004)
    assert all(e - s >= 0.010 - 1e-9 for s, e, _ in snapped)
    assert all(a[1] == b[0] for a, b in zip(snapped, snapped[1:]))


def test_snapped_lip_closures_of_real_voices_are_quieter():
    """On flite's and festival's renditions, the snapped P and B intervals hold less sound than the voices' own."""
    from live2d_sync.training.align import _emphasised_level_db
    from live2d_sync.training.synth import festival_batch

    def festival(text, wav, voice):
        return festival_batch([(text, wav)], voice)[0]

    text = "My mom bought five blue pumpkins, and a pink pepper pot."
    tmp = Path(tempfile.mkdtemp())
    for k, (render, voice) in enumerate([(flite, Voice("flite", "kal")), (flite, Voice("flite", "rms")),
                                         (festival, Voice("festival", "ked"))]):
        phones = render(text, tmp / f"{k}.wav", voice)
        audio, sr = sf.read(tmp / f"{k}.wav", dtype="float32")
        level, hop_s = _emphasised_level_db(audio, sr)
        power = 10 ** (level / 10)

        def energy(ps):
            return sum(power[int(s / hop_s):int(e / hop_s)].sum() for s, e, p in ps if p.upper() in ("P", "B"))

        snapped = snap_closures(audio, phones, sr)
        assert snapped != phones
        assert energy(snapped) < 0.8 * energy(phones), voice
