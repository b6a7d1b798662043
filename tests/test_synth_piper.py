"""live2d_sync.tts_piper: Piper's neural voices with exact ARPAbet phone timings."""
from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from live2d_sync.training.synth import piper as tp
from live2d_sync.engine.visemes import KNOWN_PHONES, split_phone

from synth_checks import CLOSURE_SENTENCE, assert_covers_the_file, build_engine_corpus, closure_margins


def _base(p):
    return split_phone(p)[0]


def test_tokens_to_phones_conventions():
    # "^ ˈb ɑː b ␣ m ˈæ p . $": the stress mark and the space go to the phone after them,
    # the length mark to the vowel before it, "ɑː" is one phone, punctuation and the end marks
    # are one pause.
    toks = [("^", 100), ("ˈ", 10), ("b", 50), ("ɑ", 60), ("ː", 40), ("b", 50), (" ", 20),
            ("m", 70), ("ˈ", 10), ("æ", 90), ("p", 80), (".", 200), ("$", 50)]
    phones = tp.tokens_to_phones(toks, 1000)
    assert [p for _, _, p in phones] == ["sil", "b", "aa", "b", "m", "ae", "p", "sil"]
    durations = [round(e - s, 6) for s, e, _ in phones]
    assert durations == [0.1, 0.06, 0.1, 0.05, 0.09, 0.1, 0.08, 0.25]
    assert phones[0][0] == 0.0 and phones[-1][1] == pytest.approx(0.83)


def test_token_durations_give_each_pad_to_the_next_token():
    id_map = {"^": [1], "$": [2], "_": [0], "b": [15], "a": [14]}
    ids = [1, 0, 15, 0, 14, 0, 2]
    samples = np.array([5, 3, 20, 4, 30, 6, 7])
    out = tp.token_durations(ids, samples, ["^", "b", "a", "$"], id_map)
    assert out == [("^", 5), ("b", 23), ("a", 34), ("$", 13)]
    with pytest.raises(tp.PiperError, match="line up"):
        tp.token_durations([1, 0, 14, 0, 2], np.ones(5), ["^", "b", "$"], id_map)


def test_unknown_symbol_is_named():
    with pytest.raises(tp.PiperError, match="U\\+0281"):
        tp.tokens_to_phones([("^", 10), ("ʁ", 10), ("$", 10)], 1000)


needs_piper = pytest.mark.skipif(not tp.available(), reason="piper-tts and a voice package (train extra)")


@needs_piper
def test_render_covers_the_file_and_every_phone_has_a_mouth(tmp_path):
    texts = ["Author of the danger trail, Philip Steels, etc.",
             "Yes, the thirty-three earthworms squirmed under the burned birch.",
             "Joshua's choice: a beige pleasure boat, or the usual bus?"]
    for i, text in enumerate(texts):
        wav = tmp_path / f"{i}.wav"
        assert_covers_the_file(tp.synthesize(text, wav, "joe", seed=i), wav)


@needs_piper
def test_closed_lips_are_quieter_than_the_vowels_around_them(tmp_path):
    # Piper samples its prosody inside the network, so each rendering differs: the bounds
    # leave room. Over 70 renderings the closures were at least 14 dB (median 15) under their
    # vowels on average, and a closure was at least 1.8 dB under both its vowels, but one test
    # run met a B 0.3 dB louder than the vowel after it: so one closure of the nine may fall
    # short. Labels a phone off break both bounds.
    wav = tmp_path / "m.wav"
    pairs = closure_margins(tp.synthesize(CLOSURE_SENTENCE, wav, "joe"), wav)
    assert sum(min(before, after) > 0 for before, after in pairs) >= len(pairs) - 1, pairs
    margins = [(before + after) / 2 for before, after in pairs]
    assert len(margins) >= 5
    assert np.mean(margins) > 8


@needs_piper
def test_rate_and_seed(tmp_path):
    # Half the rate, twice the speech; Piper's sampled durations blur that (over 25 pairs the
    # ratio of speech time was 1.44 at the least, 1.63 in the median), so the bound is well under 2.
    slow = tp.synthesize("The rate changes the length.", tmp_path / "a.wav", "joe", rate_pct=70, seed=1)
    fast = tp.synthesize("The rate changes the length.", tmp_path / "b.wav", "joe", rate_pct=140, seed=1)

    def speech(phones):
        return sum(e - s for s, e, p in phones if p != "sil")

    assert speech(slow) > speech(fast) * 1.25
    assert [p for *_, p in slow] == [p for *_, p in fast]


@needs_piper
def test_corpus_build_with_piper(tmp_path):
    rows = build_engine_corpus(tmp_path, "piper", "s1\tBob bought a map.\ns2\tThe dog ate my homework.\n", 2)
    assert len(rows) == 4


@needs_piper
def test_unknown_voice_is_named():
    with pytest.raises(tp.PiperError, match="unknown Piper voice 'nobody'"):
        tp.synthesize("Hello.", "/tmp/never.wav", "nobody")


@needs_piper
def test_accents_change_the_phones_not_the_voice(tmp_path):
    us = tp.synthesize("Not a lot of cars.", tmp_path / "us.wav", "joe")
    rp = tp.synthesize("Not a lot of cars.", tmp_path / "rp.wav", "joe+en-gb-x-rp")
    assert sf.info(str(tmp_path / "rp.wav")).samplerate == sf.info(str(tmp_path / "us.wav")).samplerate
    us_p, rp_p = [p for *_, p in us], [p for *_, p in rp]
    assert "r" in us_p and "r" not in rp_p        # RP drops the r of "cars"
    assert "ao" in rp_p                           # and rounds the LOT vowel
    for s, e, p in rp:
        assert _base(p) in KNOWN_PHONES or p == "sil", p
    with pytest.raises(tp.PiperError, match="unknown accent 'en-xx'"):
        tp.synthesize("Hello.", tmp_path / "x.wav", "joe+en-xx")
