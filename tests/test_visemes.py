import numpy as np
import pytest

from live2d_sync.engine import visemes as V


def names(label, dur=0.1, mouth_set="canonical"):
    return V.joint_to_names(np.array(V.phone_joint(label, dur)), mouth_set)


@pytest.mark.parametrize("phone,canon,rhub", [
    ("M", ["M"], ["A"]), ("b", ["M"], ["A"]), ("F", ["F"], ["G"]), ("L", ["L"], ["H"]),
    ("T", ["D"], ["B"]), ("SH", ["S"], ["B"]), ("R", ["R"], ["B"]), ("ER1", ["R"], ["E"]),
    ("HH", ["Uh"], ["B"]), ("UH", ["Uh"], ["F"]), ("AX", ["Uh"], ["C"]), ("EH", ["Ee"], ["C"]),
    ("IY", ["Ee"], ["B"]), ("AA", ["Ah"], ["D"]), ("AE", ["Ah"], ["C"]), ("AO", ["Oh"], ["E"]),
    ("W", ["W-Oo"], ["F"]), ("sil", ["Neutral"], ["X"]), ("pau", ["Neutral"], ["X"]),
    ("AY", ["Ah", "Ee"], ["D", "B"]), ("AW", ["Ah", "W-Oo"], ["D", "F"]), ("OY", ["Oh", "Ee"], ["E", "B"]),
    ("OW", ["Oh", "W-Oo"], ["E", "F"]), ("EY", ["Ee", "Ee"], ["C", "B"]),
])
def test_phone_tables_follow_visemes_md(phone, canon, rhub):
    """Each phone gets the canonical and Rhubarb mouths the shared tables give it."""
    assert names(phone) == canon
    assert names(phone, mouth_set="rhubarb") == rhub


def test_ah_rule():
    """Stressed AH of 70 ms or more is Ah, else Uh; unstressed is always Uh; Rhubarb says C."""
    assert names("AH1", 0.08) == ["Ah"]
    assert names("AH1", 0.05) == ["Uh"]
    assert names("AH0", 0.2) == ["Uh"]
    assert names("ah", 0.08) == ["Ah"]
    assert names("AH1", 0.08, "rhubarb") == names("AH0", 0.08, "rhubarb") == ["C"]


def test_diphthong_split_and_gaps():
    """Diphthongs split 60/40; gaps between phones are rest."""
    segs = V.joint_segments([(0.0, 1.0, "AY1"), (1.5, 2.0, "M")])
    t = np.array([0.3, 0.7, 1.2, 1.7, 2.5])
    got = V.joint_to_names(V.sample_segments(segs, t), "canonical")
    assert got == ["Ah", "Ee", "Neutral", "M", "Neutral"]


def test_unknown_phone_is_named():
    with pytest.raises(ValueError, match="XYZ"):
        V.phone_joint("XYZ", 0.1)


def test_set_matrices_partition_the_joint_classes():
    """Every joint class maps to exactly one mouth of each set, and Preston Blair follows canonical."""
    for ms in V.MOUTH_SETS:
        m = V.joint_to_set_matrix(ms)
        assert np.all(m.sum(axis=1) == 1)
    assert V.canonical_to("preston-blair", "M") == "MBP"
    assert V.canonical_to("rhubarb", "Neutral") == "X"


def test_frame_count_uses_frame_centres():
    """Frames whose centre lies inside the audio: 1.0 s at 24 fps is 24 frames."""
    assert V.n_output_frames(1000, 24) == 24
    assert V.n_output_frames(1010, 24) == 24
    assert V.n_output_frames(1030, 24) == 25
