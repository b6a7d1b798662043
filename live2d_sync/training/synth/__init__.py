"""Speech synthesizers that report exact phone timings: the source of training labels.

:mod:`.base` holds what they share; :mod:`.flite`, :mod:`.festival`, :mod:`.espeak`,
:mod:`.piper` and :mod:`.kokoro` are one engine each; :mod:`.registry` knows them all.
"""
from .base import Phones, SynthesisError, Voice
from .festival import (FESTIVAL_FOREIGN_VOICES, FESTIVAL_VOICES, festival_batch, foreign_phone,
                       installed_foreign_voices)
from .flite import FLITE_VOICES, flite
from .registry import available_engines, synthesize_batch

__all__ = ["FESTIVAL_FOREIGN_VOICES", "FESTIVAL_VOICES", "FLITE_VOICES", "Phones", "SynthesisError", "Voice",
           "available_engines", "festival_batch", "flite", "foreign_phone", "installed_foreign_voices",
           "synthesize_batch"]
