"""English speech from espeak-ng with exact phone timings, as ARPAbet (CMU) phones.

``synthesize`` drives espeak-ng through its C API (``libespeak-ng.so.1``, Debian package
``libespeak-ng1``) with ctypes: the command-line tool gives no timings. It writes a 16-bit mono
WAV at espeak's native rate (22050 Hz) and returns ``[(start_s, end_s, phone)]`` covering the file
from 0 to its duration with no gaps or overlaps; pauses are ``"sil"``.

Where the timings come from
---------------------------
espeak reports a phoneme event (``espeakEVENT_PHONEME``) for every phoneme it synthesises, with
``sample``: the index of the output sample where the phoneme's synthesis starts (``audio_position``
is the same in truncated ms; we use the exact sample). A phone ends where the next one starts, the
last at the end of the audio. Two places where espeak's event is not where the phone's sound
starts were found by looking at the waveform, and are corrected:

1. *Stop closures* (and the short word-initial gaps before fricatives and nasals). espeak emits a
   consonant's "pre-pause" -- the silent closure of P/B/T/D/K/G/CH/JH, 12-90 ms at 175 wpm --
   *before* the consonant's event, so by the raw events the closure belongs to the previous
   phone (in "mama papa" the lips-closed silence before each P is labelled as the vowel before
   it). espeak-ng's output hooks (``espeak_ng_SetOutputHooks``) tell, sample by sample, whether
   a sample came from its silence generator, the voiced (formant) generator or the unvoiced (wave)
   one, so the silence is known exactly even for variants with echo (f2-f5, m2), whose "silence"
   is not digital zero. A silence run that ends exactly at a phone's event is given to that
   phone, and silence running on into a pause to the pause. (Klatt variants bypass the hooks;
   there digital zeros are used instead.)
2. *Vowels after a nasal or liquid.* espeak emits such a vowel's event only after the vowel's
   first (transition) part. After a nasal (M N NG) that is 10-35 ms late at 175 wpm (more when
   slower), so M/N would take the start of the open vowel, although the release is an abrupt
   energy step in the waveform. The vowel onset is put at the largest rise of pre-emphasised
   energy (10 ms either side) in the last part of the nasal's span before the event; it moves
   only when the rise is clear (>= 3 dB), else the event stands. After L R W Y the transition is
   a gradual glide with no such step (the same detector then lands inside the consonant), so
   there espeak's event, the end of the transition, is kept: L/R/W/Y include the glide into
   the vowel.

Both corrections were checked over the CMU ARCTIC prompts
(``shared/data/text/arctic_prompts.txt``) in every accent (see docs/experiments.md, espeak-ng
phone timings); ``tests/test_synth_espeak.py`` checks the closed-lips energy, the closure and the
nasal-release properties on every run.

Stress
------
Phoneme events carry no stress, but espeak hands the clause's phoneme string, with stress marks,
to the phoneme callback just before it synthesises the clause. The strings are lined up with the
events (same phonemes, the strings lack the trailing pauses) and give stress to the one phone
that needs it: espeak's STRUT vowel ``V`` is AH1 when stressed (primary or secondary) and AH0
when not. Schwa and the other reduced vowels (``@ @2 @5 a# 3``...) are AX; if the alignment
ever fails, ``V`` falls back to plain AH.

Phone mapping
-------------
``_BASE`` below maps espeak's English phoneme mnemonics (phoneme table ``en`` and the shared
``base1`` consonants it includes) to CMU phones; ``_TABLE_OVERRIDES`` adjusts it for the other
accents' tables where espeak realises a phoneme differently (espeak's own IPA names for the
table): en-us is rhotic, so its r-coloured vowels (``A@`` "car", ``O@`` "for", ``e@``
"chair", ``3`` "butter"...) carry an R that the British tables lack, and the northern and
West Midlands tables pronounce STRUT as [ʊ]. One espeak phoneme that stands for two CMU phones
(``A@`` -> AA R in en-us, ``aI@`` -> AY AX) is split 60/40, the split
:mod:`live2d_sync.engine.visemes` uses for diphthongs. Adjacent equal phones (a split's R and a following linking r) are merged. An
espeak phoneme not in the table raises ``RuntimeError`` naming it: every phoneme that the 843
ARCTIC prompts produce in the eight English accents is covered.

The library is process-global: one lock serialises all calls, and it is initialised once.
MBROLA voices (``mb-*``) are refused: their licence forbids commercial use.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import difflib
import threading
from pathlib import Path

import numpy as np

__all__ = ["list_voices", "synthesize", "PHONES"]

SAMPLE_RATE = 22050  # espeak-ng's native rate (espeak_Initialize returns it)

# The phones synthesize() may return.
PHONES = frozenset(
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW "
    "V W Y Z ZH AX sil AH0 AH1".split())

# ---- the mapping table ----------------------------------------------------------------------
# espeak mnemonic -> CMU phone(s). "AH" gets its stress digit from espeak's stress marks.
# Notes give the sound (espeak's IPA for table "en") and an example word.
_BASE: dict[str, tuple[str, ...]] = {
    # pauses (_: clause pause, _ short pause, _! and _| very short breaks)
    **{p: ("sil",) for p in ("_", "_:", "_::", "_:::", "_!", "_|", "_^_", "_;_", "_X1", "||")},
    # reduced vowels
    "@": ("AX",),       # ə   schwa: "the(m)", "foreman"
    "@2": ("AX",),      # ə   schwa before a consonant: "the ship"
    "@5": ("AX",),      # ʊ/ə reduced "to"
    "@#": ("AX",),      # ə
    "@-": ("AX",),      # ə   optional schwa: "foreman"
    "@:": ("ER",),      # əː
    "a#": ("AX",),      # ɐ   reduced a: "a", "mama"
    "3": ("AX",),       # ə   unstressed -er in non-rhotic accents ("butter"); ER in en-us
    "3:": ("ER",),      # ɜː  "bird", "her"
    "IR": ("ER",),      # əɹ  Scottish "girl"
    "VR": ("AH", "R"),  # ʌɹ  Scottish "turned"
    # full vowels
    "a": ("AE",), "a2": ("AE",), "aa": ("AE",), "a/": ("AE",), "a#2": ("AE",),  # æ/a "cat", "bath"
    "A:": ("AA",),      # ɑː  "father"
    "A@": ("AA",),      # ɑː  "car" (non-rhotic)
    "A#": ("AE",),      # a   "bath" in en (ɑː in en-us)
    "A~": ("AA",),      # ɑ̃   French loans
    "E": ("EH",), "E#": ("EH",), "E2": ("EH",), "e#": ("EH",),  # ɛ "bed"
    "e": ("EH",),
    "e:": ("EY",),      # eː
    "e@": ("EH",),      # eə  "chair" (non-rhotic)
    "I": ("IH",), "I#": ("IH",), "I2": ("IH",), "I2#": ("IH",),  # ɪ/ᵻ "kit", "-ed"
    "i": ("IY",),       # i   "happy" final
    "i:": ("IY",),      # iː  "fleece"
    "i@": ("IY", "AX"),  # iə  "twentieth", "idea"
    "i@3": ("IH", "AX"),  # ɪə "near" (non-rhotic)
    "0": ("AA",), "0#": ("AA",), "02": ("AA",), "O2": ("AA",),  # ɒ "lot"
    "O:": ("AO",), "O": ("AO",), "O@": ("AO",), "o@": ("AO",),  # ɔː "thought", "for", "door"
    "o": ("OW",),
    "o:": ("OW",),      # oː
    "O~": ("AO",),      # ɔ̃
    "V": ("AH",),       # ʌ   "strut"
    "U": ("UH",),       # ʊ   "foot"
    "U@": ("UH", "AX"),  # ʊə "tour"
    "u": ("UW",),
    "u:": ("UW",),      # uː  "goose"
    "aU": ("AW",),      # aʊ  "mouth"
    "aU@": ("AW", "AX"),  # aʊə "power"
    "oU": ("OW",), "oU#": ("OW",),  # əʊ/oʊ "goat"
    "aI": ("AY",), "aI2": ("AY",),  # aɪ "price"
    "aI@": ("AY", "AX"),  # aɪə "fire", "quietly"
    "aI3": ("AY", "AX"),  # aɪə
    "eI": ("EY",),      # eɪ  "face"
    "OI": ("OY",),      # ɔɪ  "choice"
    # syllabic consonants
    "@L": ("L",),       # əl  "bottle"
    "l-": ("L",), "m-": ("M",), "n-": ("N",), "N-": ("NG",),  # "button" (en-us n-)
    "r-": ("R",),       # ɹ   post-vocalic / linking r
    # stops and affricates
    "p": ("P",), "b": ("B",), "t": ("T",), "d": ("D",), "k": ("K",), "g": ("G",),
    "t#": ("T",),       # en-us flap: "better"
    "d#": ("D",),       # flap
    "t2": ("T",), "t[": ("T",), "d[": ("D",),  # t[ is en-029's dental "th"
    "?": ("T",),        # glottal stop for t: en-us "button"
    "*": ("D",),        # tap
    "q": ("K",), "c": ("K",), "J": ("G",),
    "tS": ("CH",), "tS;": ("CH",), "dZ": ("JH",), "dZ;": ("JH",),
    # fricatives
    "f": ("F",), "v": ("V",), "v#": ("V",), "B": ("V",),
    "T": ("TH",), "D": ("DH",),
    "s": ("S",), "z": ("Z",), "z#": ("Z",), "z/2": ("Z",), "s.": ("S",), "z.": ("Z",),
    "s;": ("S",), "z;": ("Z",),
    "S": ("SH",), "Z": ("ZH",), "S;": ("SH",), "Z;": ("ZH",),
    "h": ("HH",), "C": ("HH",), "X": ("HH",), "#X1": ("HH",),
    "x": ("K",),        # Scottish "loch" (CMU: L AA K)
    "Q": ("G",), "Q^": ("G",), 'Q"': ("G",),
    "w#": ("W",),       # Scottish "wh" ʍ
    # nasals and approximants
    "m": ("M",), "n": ("N",), "n.": ("N",), "n^": ("N",), "N": ("NG",),
    "l": ("L",), "l/": ("L",), "l/2": ("L",), "l/3": ("L",), "L": ("L",), "L/": ("L",),
    "l^": ("L",), "l.": ("L",), "l#": ("L",),
    "r": ("R",), "r/": ("R",), "R": ("R",), "R2": ("R",), "R3": ("R",), "r.": ("R",),
    "**": ("R",), 'r"': ("R",),
    "j": ("Y",), "J^": ("Y",),
    ";": ("Y",),        # linking j: "we ever"
    "w": ("W",), "w2": ("W",),
}

# Accent tables (espeak phoneme table name -> overrides), from espeak's IPA for each table.
_RHOTIC_US = {
    "3": ("ER",),          # ɚ   "butter"
    "A@": ("AA", "R"),     # ɑːɹ "car"
    "A#": ("AA",),         # ɑː  "bath"
    "O@": ("AO", "R"),     # ɔːɹ "for"
    "o@": ("AO", "R"),     # oːɹ "door"
    "e@": ("EH", "R"),     # ɛɹ  "chair"
    "i@3": ("IH", "R"),    # ɪɹ  "near"
    "U@": ("UH", "R"),     # ʊɹ  "tour"
    "aI3": ("AY", "ER"),   # aɪɚ "fire"
    "aU@": ("AW", "ER"),   # "power"
    "0": ("AA",), "0#": ("AA",),  # ɑː "lot"
    "02": ("AH",),         # ʌ
    "O2": ("AO",),         # ɔ   "want"
}
_NONRHOTIC_US = {"A#": ("AA",), "0": ("AA",), "02": ("AH",), "O2": ("AO",)}
_TABLE_OVERRIDES: dict[str, dict[str, tuple[str, ...]]] = {
    "en": {},
    "en-us": _RHOTIC_US,
    "en-us-nyc": _NONRHOTIC_US,             # espeak's NYC is non-rhotic
    # Scottish: rhotic, but r is a separate phoneme after the vowel ("near" i@3 r)
    "en-sc": {"3": ("AX",), "i@3": ("IH",), "U@": ("UH",)},
    "en-rp": {"aa": ("AA",), "U@": ("AO",), "e#": ("IH",)},  # ɑː "bath", ɔː "poor"
    "en-n": {"V": ("UH",)},                 # Lancaster: strut = ʊ
    "en-wm": {"V": ("UH",), "02": ("UH",), "aI": ("OY",), "aI2": ("OY",)},  # West Midlands
    "en-wi": {"I2#": ("EH",)},              # Caribbean
}

_PAUSES = frozenset(p for p, v in _BASE.items() if v == ("sil",))
# espeak nasals (phNASAL): a following vowel's event is late and its onset is re-found.
_NASALS = frozenset("m n n. n^ N".split())
# phLIQUID and phNASAL phonemes (these delay a following vowel's event).
_NASAL_LIQUID = frozenset(
    "m n n. n^ N l l/ l/2 l/3 L L/ l^ l. r r/ r- R R2 R3 r. ** j w w2 ;".split())
# Vowel-type phonemes (incl. syllabic consonants): everything that is not consonant or pause.
_CONSONANTS = frozenset(
    "p b t d k g t# d# t2 t[ d[ ? * q c J tS tS; dZ dZ; f v v# B T D s z z# z/2 s. z. s; z; "
    "S Z S; Z; h C X #X1 x Q Q^ Q\" w# J^".split()) | _NASAL_LIQUID
_SPLIT = 0.6      # first phone's share when one espeak phoneme is two CMU phones
_STRESS_MARKS = "',%="

# ---- the C API ------------------------------------------------------------------------------
_AUDIO_OUTPUT_SYNCHRONOUS = 2
_INITIALIZE_PHONEME_EVENTS = 0x0001
_INITIALIZE_DONT_EXIT = 0x8000  # report missing espeak-ng-data instead of calling exit()
_BUFFER_MS = 50  # audio per synth callback; espeak's event list holds 20 + 0.2/ms of them
_EVENT_LIST_TERMINATED = 0
_EVENT_PHONEME = 7
_POS_CHARACTER = 1
_CHARS_UTF8 = 1
_RATE, _PITCH = 1, 3
_MAX_RATE = 449  # espeak's own maximum is 450, where it switches to libsonic speed-up
_EE_OK = 0
_KIND_SILENCE, _KIND_VOICED, _KIND_UNVOICED = 0, 1, 2


class _Event(ctypes.Structure):  # espeak_EVENT, speak_lib.h (API revision 12)
    _fields_ = [("type", ctypes.c_int), ("unique_identifier", ctypes.c_uint),
                ("text_position", ctypes.c_int), ("length", ctypes.c_int),
                ("audio_position", ctypes.c_int), ("sample", ctypes.c_int),
                ("user_data", ctypes.c_void_p), ("id", ctypes.c_char * 8)]


class _Voice(ctypes.Structure):  # espeak_VOICE
    _fields_ = [("name", ctypes.c_char_p), ("languages", ctypes.c_void_p),
                ("identifier", ctypes.c_char_p), ("gender", ctypes.c_ubyte),
                ("age", ctypes.c_ubyte), ("variant", ctypes.c_ubyte), ("xx1", ctypes.c_ubyte),
                ("score", ctypes.c_int), ("spare", ctypes.c_void_p)]


_SYNTH_CB = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.POINTER(ctypes.c_short), ctypes.c_int,
                             ctypes.POINTER(_Event))
_PHONEME_CB = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_char_p)
_PHO_HOOK = ctypes.CFUNCTYPE(None, ctypes.c_char_p, ctypes.c_int)
_SAMPLE_HOOK = ctypes.CFUNCTYPE(None, ctypes.c_short)


class _Hooks(ctypes.Structure):  # espeak_ng_OUTPUT_HOOKS, espeak_ng.h
    _fields_ = [("outputPhoSymbol", _PHO_HOOK), ("outputSilence", _SAMPLE_HOOK),
                ("outputVoiced", _SAMPLE_HOOK), ("outputUnvoiced", _SAMPLE_HOOK)]


# Voice variants (espeak-ng-data/voices/!v) offered by list_voices: the plain male and female
# ones. The others are novelty or robotic voices; they still work if asked for by name.
_VARIANTS = ("m1", "m2", "m3", "m4", "m5", "m6", "m7", "f1", "f2", "f3", "f4", "f5")

_LOCK = threading.Lock()
_ENGINE: "_Engine | None" = None


def _languages(ptr: int | None) -> list[tuple[int, str]]:
    """Decode espeak_VOICE.languages: (priority byte, name, NUL)* then NUL."""
    out: list[tuple[int, str]] = []
    if not ptr:
        return out
    i = 0
    while True:
        prio = ctypes.c_ubyte.from_address(ptr + i).value
        if prio == 0:
            return out
        name = ctypes.string_at(ptr + i + 1)
        out.append((prio, name.decode("utf-8", "replace")))
        i += len(name) + 2


class _Engine:
    """The one espeak-ng instance of the process. Call only with _LOCK held."""

    def __init__(self) -> None:
        lib = None
        errors = []
        for name in ("libespeak-ng.so.1", ctypes.util.find_library("espeak-ng")):
            if not name:
                continue
            try:
                lib = ctypes.CDLL(name)
                break
            except OSError as e:
                errors.append(str(e))
        if lib is None:
            raise RuntimeError(
                "espeak-ng library libespeak-ng.so.1 not found (install the Debian package "
                f"libespeak-ng1 / espeak-ng): {'; '.join(errors) or 'not on the library path'}")
        self.lib = lib
        lib.espeak_Initialize.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_char_p,
                                          ctypes.c_int]
        lib.espeak_Initialize.restype = ctypes.c_int
        lib.espeak_SetSynthCallback.argtypes = [_SYNTH_CB]
        lib.espeak_SetPhonemeCallback.argtypes = [_PHONEME_CB]
        lib.espeak_SetPhonemeTrace.argtypes = [ctypes.c_int, ctypes.c_void_p]
        lib.espeak_SetParameter.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.espeak_SetVoiceByName.argtypes = [ctypes.c_char_p]
        lib.espeak_ListVoices.argtypes = [ctypes.POINTER(_Voice)]
        lib.espeak_ListVoices.restype = ctypes.POINTER(ctypes.POINTER(_Voice))
        lib.espeak_GetCurrentVoice.restype = ctypes.POINTER(_Voice)
        lib.espeak_Synth.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_uint,
                                     ctypes.c_int, ctypes.c_uint, ctypes.c_uint,
                                     ctypes.POINTER(ctypes.c_uint), ctypes.c_void_p]
        lib.espeak_Info.argtypes = [ctypes.POINTER(ctypes.c_char_p)]
        lib.espeak_Info.restype = ctypes.c_char_p

        rate = lib.espeak_Initialize(_AUDIO_OUTPUT_SYNCHRONOUS, _BUFFER_MS, None,
                                     _INITIALIZE_PHONEME_EVENTS | _INITIALIZE_DONT_EXIT)
        if rate <= 0:
            raise RuntimeError("espeak_Initialize failed: espeak-ng-data not found or unreadable")
        self.sample_rate = rate
        data = ctypes.c_char_p()
        self.version = (lib.espeak_Info(ctypes.byref(data)) or b"?").decode()
        self.data_path = Path((data.value or b"").decode())

        # Per-synthesis buffers, filled by the callbacks below.
        self._audio: list[bytes] = []
        self._events: list[tuple[int, str]] = []
        self._clauses: list[str] = []
        self._kinds = bytearray()
        # Keep references to the ctypes callbacks: espeak holds raw pointers to them.
        self._synth_cb = _SYNTH_CB(self._on_synth)
        self._phoneme_cb = _PHONEME_CB(self._on_clause)
        kinds = self._kinds
        self._hooks = _Hooks(_PHO_HOOK(lambda code, typ: None),
                             _SAMPLE_HOOK(lambda v: kinds.append(_KIND_SILENCE)),
                             _SAMPLE_HOOK(lambda v: kinds.append(_KIND_VOICED)),
                             _SAMPLE_HOOK(lambda v: kinds.append(_KIND_UNVOICED)))
        lib.espeak_SetSynthCallback(self._synth_cb)
        lib.espeak_SetPhonemeCallback(self._phoneme_cb)
        # Clause phoneme strings go to the callback only, phonemes separated by '|' (bits 8-23);
        # bits 0-3 are 0 so nothing is printed.
        lib.espeak_SetPhonemeTrace(ord("|") << 8, None)
        self.have_hooks = False
        try:
            lib.espeak_ng_SetOutputHooks.argtypes = [ctypes.POINTER(_Hooks)]
            self.have_hooks = lib.espeak_ng_SetOutputHooks(ctypes.byref(self._hooks)) == 0
        except AttributeError:  # older library without output hooks
            pass
        self._voices = self._list_all()

    # -- callbacks (run inside espeak_Synth, on this thread) --
    def _on_synth(self, wav, n, events) -> int:
        if wav and n > 0:
            self._audio.append(ctypes.string_at(wav, 2 * n))
        if events:
            i = 0
            while True:
                ev = events[i]
                if ev.type == _EVENT_LIST_TERMINATED:
                    break
                if ev.type == _EVENT_PHONEME:
                    self._events.append((ev.sample, ev.id.decode("utf-8", "replace")))
                i += 1
        return 0

    def _on_clause(self, phonemes) -> int:
        self._clauses.append((phonemes or b"").decode("utf-8", "replace"))
        return 0

    # -- voices --
    def _list(self, language: bytes) -> list[dict]:
        spec = _Voice()
        lang = ctypes.create_string_buffer(language)
        spec.languages = ctypes.cast(lang, ctypes.c_void_p)
        voices = self.lib.espeak_ListVoices(ctypes.byref(spec))
        out = []
        i = 0
        while voices[i]:
            v = voices[i].contents
            out.append({"name": (v.name or b"").decode(),
                        "identifier": (v.identifier or b"").decode(),
                        "languages": _languages(v.languages)})
            i += 1
        return out

    def _list_all(self) -> dict:
        # ListVoices(NULL) leaves out MBROLA voices; asking for language "en" gives them too.
        en = [v for v in self._list(b"en") if not v["identifier"].startswith("!v/")
              and any(code.lower().split("-")[0] == "en" for _, code in v["languages"])]
        variants = [v["identifier"][3:] for v in self._list(b"variant")
                    if v["identifier"].startswith("!v/")]
        return {"english": [v for v in en if not _is_mbrola(v)],
                "mbrola": [v for v in en if _is_mbrola(v)], "variants": variants}

    def voice_specs(self) -> list[str]:
        out = []
        present = set(self._voices["variants"])
        for v in sorted(self._voices["english"], key=lambda v: v["languages"][0][1]):
            code = v["languages"][0][1]
            out.append(code)
            out.extend(f"{code}+{var}" for var in _VARIANTS if var in present)
        return out

    def resolve(self, spec: str) -> tuple[str, str]:
        """Voice spec -> (name for espeak_SetVoiceByName, phoneme table name)."""
        if not isinstance(spec, str) or not spec.strip():
            raise ValueError(f"voice must be a non-empty string, got {spec!r}")
        base, _, variant = spec.strip().partition("+")
        low = base.lower()
        english_codes = {code.lower() for v in self._voices["english"]
                         for _, code in v["languages"]}
        mb = [v for v in self._voices["mbrola"]
              if low in (v["identifier"].lower(), v["identifier"].lower().split("/")[-1],
                         v["name"].lower())
              or (low not in english_codes and low in {c.lower() for _, c in v["languages"]})]
        if low.startswith(("mb-", "mb/")) or variant.lower().startswith("mb-") or mb:
            raise ValueError(f"voice {spec!r} is an MBROLA voice (mb-*): refused, the MBROLA "
                             "voices' licence forbids commercial use; use one of list_voices()")
        best = None
        for v in self._voices["english"]:
            names = {v["identifier"].lower(), v["name"].lower(),
                     v["name"].lower().replace(" ", "_")}
            for prio, code in v["languages"]:
                if code.lower() == low and (best is None or prio < best[0]):
                    best = (prio, v)
            if low in names and best is None:
                best = (0, v)
        if best is None:
            raise ValueError(f"unknown espeak-ng English voice {spec!r}; known: "
                             f"{', '.join(s for s in self.voice_specs() if '+' not in s)} "
                             f"(optionally +variant, e.g. en-us+f3)")
        voice = best[1]
        name = voice["identifier"]
        if variant:
            match = [x for x in self._voices["variants"] if x.lower() == variant.lower()]
            if not match:
                raise ValueError(f"unknown espeak-ng voice variant {variant!r} in {spec!r}; "
                                 f"e.g. {', '.join(_VARIANTS)}")
            name += "+" + match[0]
        return name, self._phoneme_table(voice["identifier"])

    def _phoneme_table(self, identifier: str) -> str:
        table = "en"
        try:
            text = (self.data_path / "lang" / identifier).read_text(errors="replace")
        except OSError:
            text = ""
        for line in text.splitlines():
            parts = line.split()
            if len(parts) >= 2 and parts[0] == "phonemes":
                table = parts[1]
        return table

    # -- synthesis --
    def synth(self, text: str, voice: str, rate: int, pitch: int):
        name, table = self.resolve(voice)
        lib = self.lib
        if lib.espeak_SetVoiceByName(name.encode()) != _EE_OK:
            raise RuntimeError(f"espeak_SetVoiceByName({name!r}) failed")
        cur = lib.espeak_GetCurrentVoice()
        got = (cur.contents.identifier or b"").decode() if cur else ""
        if got != name:
            raise RuntimeError(f"espeak selected voice {got!r} instead of {name!r}")
        for param, value in ((_RATE, rate), (_PITCH, pitch)):
            if lib.espeak_SetParameter(param, value, 0) != _EE_OK:
                raise RuntimeError(f"espeak_SetParameter({param}, {value}) failed")
        self._audio.clear()
        self._events.clear()
        self._clauses.clear()
        del self._kinds[:]
        data = text.encode("utf-8")
        buf = ctypes.create_string_buffer(data)
        err = lib.espeak_Synth(buf, len(data) + 1, 0, _POS_CHARACTER, 0, _CHARS_UTF8, None, None)
        if err != _EE_OK:
            raise RuntimeError(f"espeak_Synth failed with error {err}")
        audio = np.frombuffer(b"".join(self._audio), dtype="<i2").copy()
        kinds = np.frombuffer(bytes(self._kinds), dtype=np.uint8)
        return audio, list(self._events), list(self._clauses), kinds, table


def _is_mbrola(v: dict) -> bool:
    return v["identifier"].startswith("mb/") or v["name"].lower().startswith("mb-") \
        or v["identifier"].split("/")[-1].startswith("mb-")


def _engine() -> _Engine:
    global _ENGINE
    if _ENGINE is None:
        _ENGINE = _Engine()
    return _ENGINE


# ---- public API -----------------------------------------------------------------------------

def list_voices() -> list[str]:
    """Usable English espeak-ng voice specs: each accent (e.g. "en-us", "en-gb",
    "en-gb-scotland", "en-029") and each with the plain male/female variants ("en-us+f3").
    MBROLA voices are never listed."""
    with _LOCK:
        return _engine().voice_specs()


def synthesize(text: str, out_wav: str | Path, voice: str = "en-us", rate_wpm: int = 175,
               pitch: int = 50) -> list[tuple[float, float, str]]:
    """Speak ``text`` into ``out_wav`` (16-bit mono WAV, 22050 Hz) and return its phones.

    Returns ``[(start_s, end_s, phone)]`` from 0 to the file's duration, contiguous; phones are
    ARPAbet (see ``PHONES``), pauses "sil". ``rate_wpm`` is 80-449, ``pitch`` 0-100 (50 normal).
    Raises ValueError for bad arguments (unknown or MBROLA voice, rate or pitch out of range)
    and RuntimeError if the library is missing or synthesis fails.
    """
    import soundfile as sf

    audio, phones, rate = _synthesize_array(text, voice, rate_wpm, pitch)
    try:
        sf.write(str(out_wav), audio, rate, subtype="PCM_16")
    except Exception as e:  # noqa: BLE001 - report any writer failure the same way
        raise RuntimeError(f"could not write {out_wav}: {e}") from e
    return phones


def _synthesize_array(text: str, voice: str = "en-us", rate_wpm: int = 175, pitch: int = 50):
    """Like synthesize() but returns (int16 samples, phones, sample rate) and writes nothing."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("text must be a non-empty string")
    if not 80 <= int(rate_wpm) <= _MAX_RATE:
        raise ValueError(f"rate_wpm must be 80-{_MAX_RATE}, got {rate_wpm} (from 450 wpm espeak-ng "
                         "time-stretches its output with libsonic and its event times no longer "
                         "match the audio)")
    if not 0 <= int(pitch) <= 100:
        raise ValueError(f"pitch must be 0-100, got {pitch}")
    with _LOCK:
        eng = _engine()
        audio, events, clauses, kinds, table = eng.synth(text, voice, int(rate_wpm), int(pitch))
        rate = eng.sample_rate
    if audio.size == 0:
        raise RuntimeError(f"espeak produced no audio for {text!r} (voice {voice!r})")
    if not events:
        raise RuntimeError(f"espeak reported no phoneme events for {text!r}")
    if kinds.size > audio.size:  # the wavegen made more samples than came out: time-stretched
        raise RuntimeError("espeak-ng time-stretched its output (libsonic); phone times would "
                           f"not match the audio (voice {voice!r}, rate {rate_wpm})")
    phones = _phone_track(audio, rate, events, clauses, kinds, table, voice)
    return audio, phones, rate


# ---- events -> phone track ------------------------------------------------------------------

def _silence_mask(audio: np.ndarray, kinds: np.ndarray) -> np.ndarray:
    """True where the sample came from espeak's silence generator."""
    if kinds.size == audio.size:
        return kinds == _KIND_SILENCE
    return audio == 0  # hooks bypassed (Klatt voices): digital silence


def _stresses(events: list[tuple[int, str]], clauses: list[str]) -> list[bool | None]:
    """Per event: True (stressed), False (unstressed), None (unknown / not a vowel)."""
    tokens: list[tuple[str, bool]] = []
    for clause in clauses:
        for word in clause.split():
            for tok in word.split("|"):
                name = tok.lstrip(_STRESS_MARKS)
                if not name or name in _PAUSES:
                    continue
                marks = tok[: len(tok) - len(name)]
                tokens.append((name, "'" in marks or "," in marks))
    idx = [i for i, (_, p) in enumerate(events) if p not in _PAUSES]
    names = [events[i][1] for i in idx]
    out: list[bool | None] = [None] * len(events)
    tnames = [t[0] for t in tokens]
    if tnames == names:
        pairs = zip(range(len(names)), range(len(names)))
    else:
        sm = difflib.SequenceMatcher(a=names, b=tnames, autojunk=False)
        pairs = ((blk.a + k, blk.b + k) for blk in sm.get_matching_blocks()
                 for k in range(blk.size))
    for a, b in pairs:
        out[idx[a]] = tokens[b][1]
    return out


def _map(name: str, table: str, voice: str) -> tuple[str, ...]:
    over = _TABLE_OVERRIDES.get(table, {})
    if name in over:
        return over[name]
    if name in _BASE:
        return _BASE[name]
    raise RuntimeError(f"espeak phoneme {name!r} (voice {voice!r}, table {table!r}) has no "
                       "ARPAbet mapping in live2d_sync.training.synth.espeak._BASE")


def _vowel_onset(pe_cum: np.ndarray, lo: int, hi: int, half: int) -> int | None:
    """Sample in [lo, hi] with the largest energy rise (dB, ``half`` samples each side)."""
    n = pe_cum.size - 1
    lo, hi = max(lo, half), min(hi, n - half)
    if hi <= lo:
        return None
    t = np.arange(lo, hi + 1)
    left = (pe_cum[t] - pe_cum[t - half]) / half
    right = (pe_cum[t + half] - pe_cum[t]) / half
    rise = 10 * np.log10((right + 1.0) / (left + 1.0))
    k = int(np.argmax(rise))
    return int(t[k]) if rise[k] >= 3.0 else None


def _phone_track(audio, rate, events, clauses, kinds, table, voice, correct=True):
    """Events -> contiguous CMU phone track; ``correct=False`` keeps espeak's raw event times."""
    n = int(audio.size)
    stress = _stresses(events, clauses)
    # espeak events -> [start sample, name, stressed], in order, clipped to the audio.
    ev = [[min(max(int(s), 0), n), p, st] for (s, p), st in zip(events, stress)]
    ev.sort(key=lambda e: e[0])
    if not ev or ev[0][0] > 0:
        ev.insert(0, [0, "_", None])

    # (1) a silence run ending exactly at a phone's event is that phone's pre-pause (a stop's
    # closure); a silence run that goes on into a pause belongs to the pause.
    sil = _silence_mask(audio, kinds)
    edges = np.flatnonzero(np.diff(np.r_[0, sil.view(np.int8), 0]))
    run_a, run_b = edges[::2], edges[1::2]  # silence runs [a, b)
    min_gap = int(0.002 * rate)
    for i in range(1, len(ev) if correct else 0):
        s, name = ev[i][0], ev[i][1]
        prev_s, prev = ev[i - 1][0], ev[i - 1][1]
        if prev in _PAUSES or not 0 < s <= n:
            continue
        j = int(np.searchsorted(run_a, s - 1, side="right")) - 1
        if j < 0 or run_b[j] < s:  # sample s-1 is not silence
            continue
        a, b = int(run_a[j]), int(run_b[j])
        if (name in _PAUSES or b == s) and s - a >= min_gap and a > prev_s:
            ev[i][0] = a

    # (2) a vowel after a nasal starts at the energy rise before its late event.
    x = audio.astype(np.float64)
    pe = np.empty_like(x)
    pe[0] = x[0]
    pe[1:] = x[1:] - 0.9 * x[:-1]
    pe_cum = np.r_[0.0, np.cumsum(pe * pe)]
    half = int(0.010 * rate)
    for i in range(1, len(ev) if correct else 0):
        s, name = ev[i][0], ev[i][1]
        prev_s, prev = ev[i - 1][0], ev[i - 1][1]
        if name in _PAUSES or name in _CONSONANTS or prev not in _NASALS:
            continue
        lo = max(prev_s + (s - prev_s) // 4, s - int(0.1 * rate))
        t = _vowel_onset(pe_cum, lo, s, half)
        if t is not None:
            ev[i][0] = t

    # segments -> CMU phones
    out: list[list] = []
    for i, (s, name, st) in enumerate(ev):
        e = ev[i + 1][0] if i + 1 < len(ev) else n
        if e <= s:
            continue
        labels = _map(name, table, voice)
        labels = tuple(("AH" if st is None else "AH1" if st else "AH0") if lab == "AH" else lab
                       for lab in labels)
        if len(labels) == 1:
            cuts = [s, e]
        else:
            first = s + int(round((e - s) * _SPLIT))
            rest = np.linspace(first, e, len(labels)).round().astype(int).tolist()
            cuts = [s] + rest
        for lab, a, b in zip(labels, cuts[:-1], cuts[1:]):
            if b <= a:
                continue
            if out and out[-1][2] == lab:
                out[-1][1] = b
            else:
                out.append([a, b, lab])
    if not out:
        raise RuntimeError("espeak produced no phones")
    out[0][0] = 0
    out[-1][1] = n
    return [(a / rate, b / rate, lab) for a, b, lab in out]
