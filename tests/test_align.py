
import numpy as np
import pytest
import soundfile as sf

from live2d_sync.align import dtw_path, transfer_phones
from live2d_sync.evaluate import Counts, truth_frames
from live2d_sync.tts import Voice, flite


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
    from live2d_sync.align import label_own_recordings
    from live2d_sync.corpus import build_corpus, read_manifest
    from live2d_sync.visemes import read_phones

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
