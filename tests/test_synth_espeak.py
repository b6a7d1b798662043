"""live2d_sync.tts_espeak: espeak-ng speech with exact ARPAbet phone timings."""
from __future__ import annotations

import ctypes
import threading

import numpy as np
import pytest
import soundfile as sf

from live2d_sync.training.synth import espeak as tts

try:
    VOICES = tts.list_voices()
except RuntimeError as e:  # libespeak-ng1 not installed
    pytest.skip(f"espeak-ng unavailable: {e}", allow_module_level=True)

VOWELS = {"AA", "AE", "AH", "AH0", "AH1", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY",
          "OW", "OY", "UH", "UW", "AX"}


def _check_track(phones, n_samples, rate=22050):
    assert phones, "no phones"
    assert phones[0][0] == 0.0
    assert phones[-1][1] == pytest.approx(n_samples / rate, abs=1e-9)
    for (s0, e0, _), (s1, _, _) in zip(phones, phones[1:]):
        assert e0 == s1, "gap or overlap"
    for s, e, p in phones:
        assert e > s, (s, e, p)
        assert p in tts.PHONES, p


def _db(x, rate, s, e):
    seg = x[int(round(s * rate)):int(round(e * rate))].astype(np.float64)
    return 10 * np.log10(np.mean(seg * seg) + 1.0)


def test_list_voices():
    for v in ("en-us", "en-gb", "en-gb-scotland", "en-029", "en-us+f3", "en-gb+m3"):
        assert v in VOICES
    assert not [v for v in VOICES if "mb" in v.lower()]


def test_wav_and_track_cover_the_file(tmp_path):
    out = tmp_path / "a.wav"
    phones = tts.synthesize("Author of the danger trail, Philip Steels, etc.", out)
    info = sf.info(str(out))
    assert (info.samplerate, info.channels, info.subtype) == (tts.SAMPLE_RATE, 1, "PCM_16")
    _check_track(phones, info.frames)
    labels = [p for _, _, p in phones]
    assert labels[-1] == "sil" and "sil" in labels[1:-1]  # clause pause at the comma
    assert labels[:5] == ["AO", "TH", "ER", "R", "AH0"]  # "Author of": rhotic en-us, linking r


def test_closed_lips_are_quiet_and_hold_the_closure():
    # Every M/B/P between vowels is quieter than both vowels, and a P's silent closure is in
    # the P's span, not the vowel before it (espeak's raw events put it there).
    for voice in ("en-us", "en-gb+f3"):
        audio, phones, rate = tts._synthesize_array(
            "Mama papa baby. My mom bought a big map of the bump.", voice)
        _check_track(phones, audio.size, rate)
        n = 0
        for k in range(1, len(phones) - 1):
            s, e, p = phones[k]
            if p in ("M", "B", "P") and phones[k - 1][2] in VOWELS and phones[k + 1][2] in VOWELS:
                d = _db(audio, rate, s, e)
                assert d < _db(audio, rate, *phones[k - 1][:2]) - 3, (voice, k, phones[k - 1:k + 2])
                assert d < _db(audio, rate, *phones[k + 1][:2]) - 3, (voice, k, phones[k - 1:k + 2])
                n += 1
        assert n >= 5
        for s, e, p in phones:
            if p in VOWELS:  # no closure silence (near-digital silence) left inside vowels
                seg = audio[int(round(s * rate)):int(round(e * rate))].astype(np.float64)
                frames = seg[: seg.size // 110 * 110].reshape(-1, 110)  # 5 ms frames
                quiet = np.sqrt((frames ** 2).mean(axis=1)) < 0.02 * np.abs(audio).max()
                assert quiet.sum() <= 1, (voice, s, e, p)


def test_nasal_release_starts_the_vowel():
    # espeak reports a vowel after M/N only after its transition; the track starts the vowel
    # at the release, so the 20 ms after the M->vowel boundary are much louder than before it.
    audio, phones, rate = tts._synthesize_array("Mama made me a nice meal.", "en-us")
    checked = 0
    for (s0, e0, p0), (s1, e1, p1) in zip(phones, phones[1:]):
        if p0 in ("M", "N") and p1 in VOWELS:
            before = _db(audio, rate, e0 - 0.02, e0)
            after = _db(audio, rate, s1, s1 + 0.02)
            assert after > before + 3, (p0, p1, s1)
            checked += 1
    assert checked >= 4


def test_rate_changes_duration():
    text = "The quick brown fox jumps over the lazy dog."
    slow, _, rate = tts._synthesize_array(text, "en-us", rate_wpm=120)
    fast, _, _ = tts._synthesize_array(text, "en-us", rate_wpm=220)
    assert slow.size > 1.4 * fast.size


def test_several_voices_and_accents():
    text = "Four dark cars stood near the door, Mother."
    tracks = {}
    for voice in ("en-us", "en-gb", "en-gb-scotland", "en-029", "en-gb-x-rp", "en-us+f3",
                  "en-us+m3"):
        audio, phones, rate = tts._synthesize_array(text, voice)
        _check_track(phones, audio.size, rate)
        tracks[voice] = [p for _, _, p in phones]
    # en-us is rhotic: four, dark, cars, near, door, Mother carry an R; British English has none.
    assert tracks["en-us"].count("R") >= 5
    assert tracks["en-gb"].count("R") == 0 and tracks["en-gb-x-rp"].count("R") == 0
    assert tracks["en-gb-scotland"].count("R") >= 2
    assert tracks["en-us"] == tracks["en-us+f3"]  # a variant changes the voice, not the phones
    assert "AH1" in tracks["en-us"]  # "Mother": stressed STRUT vowel


def test_stress_on_strut_vowel():
    _, phones, _ = tts._synthesize_array("A cup of butter.", "en-us")
    labels = [p for _, _, p in phones]
    # cup: K AH1 P; of: AH0 V; butter: B AH1 T ER
    assert labels[labels.index("K") + 1] == "AH1"
    assert labels[labels.index("V") - 1] == "AH0"


# Sentences that between them use every English vowel and consonant, numbers and punctuation.
VARIED = [
    "The quick brown fox jumps over the lazy dog, doesn't it?",
    "Judge Wyatt measured the azure vision through thick glass in 1984.",
    "Oh boy, the choir sang 'Auld Lang Syne' at noon on the fourth of July!",
    "Hmm, pleasure and leisure: she usually chose the beige rouge.",
    "Poor Ruth's flour tower fell; their weird hour was near.",
    "Yes, the thirty-three earthworms squirmed under the burned birch.",
]


def test_varied_sentences_map():
    for voice in ("en-us", "en-gb-x-gbcwmd", "en-gb-scotland"):
        for text in VARIED:
            audio, phones, rate = tts._synthesize_array(text, voice)
            _check_track(phones, audio.size, rate)


def test_mbrola_refused():
    for voice in ("mb-en1", "mb-us1", "en-us+mb-us1", "us-mbrola-2", "en-uk"):
        with pytest.raises(ValueError, match="MBROLA"):
            tts.synthesize("Hello.", "/nonexistent/never-written.wav", voice=voice)


def test_bad_arguments():
    with pytest.raises(ValueError, match="unknown espeak-ng English voice"):
        tts.synthesize("Hello.", "x.wav", voice="xx-yy")
    with pytest.raises(ValueError, match="variant"):
        tts.synthesize("Hello.", "x.wav", voice="en-us+nosuchvariant")
    with pytest.raises(ValueError, match="rate_wpm"):
        tts.synthesize("Hello.", "x.wav", rate_wpm=20)
    with pytest.raises(ValueError, match="rate_wpm"):
        tts.synthesize("Hello.", "x.wav", rate_wpm=450)  # libsonic speed-up: timings break
    with pytest.raises(ValueError, match="text"):
        tts.synthesize("   ", "x.wav")


def test_missing_library_is_a_runtime_error(monkeypatch):
    def no_lib(*a, **k):
        raise OSError("libespeak-ng.so.1: cannot open shared object file")

    monkeypatch.setattr(ctypes, "CDLL", no_lib)
    monkeypatch.setattr(ctypes.util, "find_library", lambda name: None)
    with pytest.raises(RuntimeError, match="libespeak-ng"):
        tts._Engine()


def test_threads_are_serialised():
    # espeak is process-global; concurrent calls must queue, each getting a whole, valid track.
    # (espeak carries a little state from call to call, so timings may differ by a few samples.)
    text = "Peter picked a peck of pickled peppers."
    ref = [p for _, _, p in tts._synthesize_array(text, "en-gb")[1]]
    results = []

    def work():
        audio, phones, rate = tts._synthesize_array(text, "en-gb")
        _check_track(phones, audio.size, rate)
        results.append([p for _, _, p in phones])

    threads = [threading.Thread(target=work) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert results == [ref] * 3
