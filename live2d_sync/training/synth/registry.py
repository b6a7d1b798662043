"""Which synthesizers are installed, and one call that renders a batch with any of them.

Flite and festival run as command lines; espeak-ng through its C API; Piper's neural voices
through its Python package; Kokoro-82M's through onnxruntime. The engines import only
:mod:`.base`; this module is the one that knows them all."""
from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

from .base import Phones, SynthesisError, Voice
from .festival import festival_batch, installed_foreign_voices
from .flite import flite


def available_engines() -> dict[str, bool]:
    espeak_ok = False
    try:
        from . import espeak as tts_espeak  # noqa: F401  (ctypes load of libespeak-ng)
        espeak_ok = bool(tts_espeak.list_voices())
    except Exception:
        espeak_ok = False
    from . import piper as tts_piper

    piper_ok = tts_piper.available()
    from . import kokoro as tts_kokoro

    return {"flite": shutil.which("flite") is not None,
            "festival": shutil.which("festival") is not None,
            "festival-foreign": shutil.which("festival") is not None and bool(installed_foreign_voices()),
            "espeak": espeak_ok,
            "piper": piper_ok,
            "piper-accents": piper_ok,
            "kokoro": tts_kokoro.available()}


def synthesize_batch(items: list[tuple[str, Path]], voice: Voice) -> list[Phones | None]:
    """Render ``[(text, out_wav)]`` with one voice; returns each file's phones (``None``: the
    voice could not say that sentence faithfully, and wrote no file)."""
    if voice.engine == "flite":
        return [flite(text, wav, voice) for text, wav in items]
    if voice.engine in ("festival", "festival-foreign"):
        return festival_batch(items, voice)
    if voice.engine == "espeak":
        from . import espeak as tts_espeak
        rate_wpm = round(175 * voice.rate_pct / 100)
        pitch = max(0, min(99, round(50 * voice.pitch_pct / 100)))
        return [tts_espeak.synthesize(text, wav, voice=voice.name, rate_wpm=rate_wpm, pitch=pitch)
                for text, wav in items]
    if voice.engine in ("piper", "piper-accents"):
        from . import piper as tts_piper
        # The seed picks the prosody noise scales, fixed per voice setting and sentence; the
        # network samples the noise itself unseeded, so no two renderings are identical.
        return [tts_piper.synthesize(text, wav, voice.name, voice.rate_pct,
                                     seed=int(hashlib.sha1(f"{voice.id}|{text}".encode()).hexdigest()[:8], 16))
                for text, wav in items]
    if voice.engine == "kokoro":
        from . import kokoro as tts_kokoro
        return [tts_kokoro.synthesize(text, wav, voice.name, voice.rate_pct) for text, wav in items]
    raise SynthesisError(f"unknown engine {voice.engine!r}")
