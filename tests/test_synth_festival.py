"""live2d_sync.training.synth.festival: festival's other-language voices, their phone sets folded onto the mouth tables."""
from __future__ import annotations

import subprocess

import pytest
import soundfile as sf

from live2d_sync.training import synth as tts
from live2d_sync.engine.visemes import JOINT, KNOWN_PHONES, SILENCE, joint_segments, split_phone


def _phone_set(command: str) -> list[str]:
    """Every phone a festival voice's phone set declares, asked of festival itself."""
    script = f"({command})\n(format t \"%l\\n\" (mapcar car (car (cdr (assoc 'phones (PhoneSet.description))))))\n"
    out = subprocess.run(["festival", "--pipe"], input=script, capture_output=True, text=True, timeout=60).stdout
    line = [l for l in out.splitlines() if l.startswith("(")][-1]
    return line.strip("()").split()


def test_every_foreign_voice_is_installed_here():
    """The set-up script installs all eight voices, so a corpus build here renders them all."""
    assert tts.installed_foreign_voices() == list(tts.FESTIVAL_FOREIGN_VOICES)


@pytest.mark.parametrize("name", ["it-pc", "cs-dita", "fi-lj"])
def test_every_phone_of_the_voice_has_a_mouth(name):
    """Each phone in the voice's phone set maps to a phone the viseme tables know."""
    for phone in _phone_set(tts.FESTIVAL_FOREIGN_VOICES[name][1]):
        p = tts.foreign_phone(name, phone)
        assert p.upper() in SILENCE or split_phone(p)[0] in KNOWN_PHONES, (phone, p)


def test_unknown_phone_is_a_clear_error():
    with pytest.raises(tts.SynthesisError, match="it-pc.*'qq'"):
        tts.foreign_phone("it-pc", "qq")


def test_foreign_voice_renders_with_closures_where_the_lips_close(tmp_path):
    """An Italian voice reading English: contiguous timed phones, lips closed for m and b."""
    wav = tmp_path / "it.wav"
    [phones] = tts.festival_batch([("My mom bought five blue pumpkins.", wav)],
                                  tts.Voice("festival-foreign", "it-pc"))
    duration = sf.info(str(wav)).duration
    assert phones[0][0] == 0.0 and phones[-1][1] == pytest.approx(duration)
    assert all(a[1] == b[0] for a, b in zip(phones, phones[1:]))
    assert {"m", "b", "p"} <= {p for _, _, p in phones}
    closed = [e - s for s, e, j in joint_segments(phones) if JOINT[j] == ("M", "A")]
    assert len(closed) >= 4 and all(0.02 < d < 0.3 for d in closed)


def test_sentences_a_voice_cannot_say_faithfully_are_dropped_not_fatal(tmp_path):
    """Finnish lj stops on "A B C's" and splices silence into some English words: those come
    back as None with no WAV, and the sentences around them still render."""
    texts = ["Nothing on the roof.", "That came before my A B C's.", "My mom bought five blue pumpkins."]
    items = [(t, tmp_path / f"{i}.wav") for i, t in enumerate(texts)]
    out = tts.festival_batch(items, tts.Voice("festival-foreign", "fi-lj"))
    assert out[1] is None and not items[1][1].exists()
    assert out[0] is None  # "N-o" is a diphone this voice lacks
    assert out[2] is not None and items[2][1].exists()


def test_corpus_lists_dropped_renderings_and_does_not_retry_them(tmp_path, monkeypatch):
    """A corpus build keeps what a voice said faithfully, lists the rest in dropped.txt, and a
    rerun skips the listed ones instead of rendering them again."""
    from live2d_sync.training import corpus

    text = tmp_path / "s.txt"
    text.write_text("a1\tThat came before my A B C's.\na2\tMy mom bought five blue pumpkins.\n")
    monkeypatch.setattr(tts, "installed_foreign_voices", lambda: ["fi-lj"])
    out = tmp_path / "c"
    rows = corpus.build_corpus(text, out, variants_per_voice=1, engines=("festival-foreign",), jobs=1,
                               progress=False)
    assert [r["sentence"] for r in rows] == ["a2"]
    dropped = (out / corpus.DROPPED_FILE).read_text().split()
    assert len(dropped) == 1 and dropped[0].endswith("__a1")
    assert not list(out.glob("*__a1.*"))
    calls = []
    monkeypatch.setattr(corpus, "_render_job", lambda *a: calls.append(a) or ([], []))
    corpus.build_corpus(text, out, variants_per_voice=1, engines=("festival-foreign",), jobs=1, progress=False)
    assert calls == []
