"""Checks shared by the synthesizer tests: do the labels cover the audio, and are the lips
closed where they say?"""
from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

from live2d_sync.training import corpus
from live2d_sync.training import synth as tts
from live2d_sync.engine.visemes import KNOWN_PHONES, split_phone

VOWELS = {"AA", "AE", "AH", "AO", "AW", "AY", "EH", "ER", "EY", "IH", "IY", "OW", "OY", "UH",
          "UW", "AX"}
# Every lip closure between two vowels in it: a label a phone off puts a vowel where the
# closure is, and a closure is the quietest stretch of a vowel-closure-vowel.
CLOSURE_SENTENCE = "Mama papa baby. My mom bought a big map of the bump."


def closure_margins(phones, wav) -> list[tuple[float, float]]:
    """[(dB of the vowel before over the closure, dB of the vowel after over it)] for every
    M, B or P labelled between two vowels in ``wav``."""
    audio, rate = sf.read(str(wav))

    def db(s, e):
        seg = audio[int(round(s * rate)):int(round(e * rate))]
        return 10 * np.log10(np.mean(seg * seg) + 1e-12)

    out = []
    for k in range(1, len(phones) - 1):
        s, e, p = phones[k]
        if (split_phone(p)[0] in ("M", "B", "P") and split_phone(phones[k - 1][2])[0] in VOWELS
                and split_phone(phones[k + 1][2])[0] in VOWELS):
            out.append((db(*phones[k - 1][:2]) - db(s, e), db(*phones[k + 1][:2]) - db(s, e)))
    return out


def assert_covers_the_file(phones, wav) -> None:
    """Contiguous phones from 0 to the end of ``wav``, each with a mouth, ending in a pause."""
    info = sf.info(str(wav))
    assert phones[0][0] == 0.0
    assert phones[-1][1] == pytest.approx(info.frames / info.samplerate, abs=1e-6)
    for (_, e0, _), (s1, _, _) in zip(phones, phones[1:]):
        assert e0 == pytest.approx(s1, abs=1e-9)
    for s, e, p in phones:
        assert e > s
        assert split_phone(p)[0] in KNOWN_PHONES or p == "sil", p
    assert phones[-1][2] == "sil"


def build_engine_corpus(tmp_path, engine: str, sentences: str, variants: int) -> list[dict]:
    """The rows of a corpus of ``sentences`` (``id<TAB>text`` lines) rendered by ``engine``
    alone, checked to be that engine's, at the corpus's rate, with the engine listed."""
    text = tmp_path / "t.txt"
    text.write_text(sentences)
    rows = corpus.build_corpus(text, tmp_path / "c", engines=(engine,), variants_per_voice=variants,
                               jobs=1, progress=False)
    assert {r["engine"] for r in rows} == {engine}
    for r in rows:
        assert sf.info(str(tmp_path / "c" / f"{r['id']}.wav")).samplerate == corpus.CORPUS_SAMPLE_RATE
    assert tts.available_engines()[engine]
    return rows
