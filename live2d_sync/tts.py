"""Speech synthesis engines that report exact phone timings: the source of training labels.

Each engine renders a sentence to a WAV file and returns the phones it spoke with their times,
``[(start_s, end_s, phone)]`` covering the file from 0 to its end. Phones come back in the
engines' own lower-case radio/ARPAbet spelling (``pau``, ``ax``, ``ah``, ...), which
:mod:`live2d_sync.visemes` understands. Flite and festival are driven through their command
lines; espeak-ng through its C API (:mod:`live2d_sync.tts_espeak`); Piper's neural voices
through its Python package (:mod:`live2d_sync.tts_piper`); Kokoro-82M's through onnxruntime
(:mod:`live2d_sync.tts_kokoro`). ``festival-foreign`` is festival's
Italian, Czech and Finnish voices reading English text, their phones folded onto ARPAbet.
"""
from __future__ import annotations

import hashlib
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

import soundfile as sf

Phones = list[tuple[float, float, str]]

FLITE_VOICES = ("kal", "kal16", "awb", "rms", "slt")
FESTIVAL_VOICES = {
    "kal": "voice_kal_diphone",          # festvox-kallpc16k
    "ked": "voice_ked_diphone",          # festvox-kdlpc16k
    "slt-hts": "voice_cmu_us_slt_arctic_hts",  # festvox-us-slt-hts
}


# Festival's voices of other languages are recordings of other people: more vocal tracts and
# more ways of articulating than the English voices alone. They read the English prompts with
# their own letter-to-sound rules, so the words come out foreign but every phone is timed
# exactly; each voice's phone set is folded onto the ARPAbet phone with the same mouth
# (shared/docs/visemes.md), so labels follow the same tables.
_ITALIAN = {
    "#": "pau", "i": "iy", "e": "eh", "E": "eh", "a": "aa", "o": "ao", "O": "ao", "u": "uw",
    "j": "y", "w": "w", "p": "p", "t": "t", "k": "k", "b": "b", "d": "d", "g": "g", "f": "f",
    "s": "s", "S": "sh", "v": "v", "z": "z", "Z": "zh", "ts": "ch", "tS": "ch", "dz": "jh",
    "dZ": "jh", "m": "m", "n": "n", "J": "n", "ng": "ng", "l": "l", "L": "l",
    # [ɱ] before f/v: lower lip on the upper teeth, not closed lips.
    "nf": "f",
    # A trilled r is the tongue tip's work; English R's rounded lips are not part of it.
    "r": "d",
}
_CZECH = {
    "#": "pau", "_": "pau", "a": "aa", "e": "eh", "i": "iy", "o": "ao", "u": "uw",
    "b": "b", "c": "ch", "c~": "ch", "ch": "k", "d": "d", "d~": "d", "dz": "jh", "dz~": "jh",
    "f": "f", "g": "g", "h": "hh", "j": "y", "k": "k", "l": "l", "m": "m", "n": "n",
    "n*": "ng", "n~": "n", "p": "p", "r": "d", "r~": "zh", "r~*": "sh", "s": "s", "s~": "sh",
    "t": "t", "t~": "t", "v": "v", "z": "z", "z~": "zh",
}
_FINNISH = {
    "#": "pau", "##": "pau", "a": "aa", "e": "eh", "i": "iy", "o": "ao", "u": "uw",
    "y": "uw", "@": "ae", "7": "ao", "&": "ae",  # y, ö: rounded; ä: open front
    "p": "p", "t": "t", "k": "k", "b": "b", "d": "d", "g": "g", "f": "f", "T": "th", "D": "dh",
    "s": "s", "z": "z", "S": "sh", "Z": "zh", "h": "hh", "v": "v", "m": "m", "n": "n",
    "N": "ng", "l": "l", "L": "l", "r": "d", "j": "y", "w": "w",
}
# name: (folder under /usr/share/festival/voices, scheme command, phone map); Debian packages
# festvox-italp16k, -itapc16k, -czech-dita, -czech-krb (a boy), -czech-machac, -czech-ph,
# -suopuhe-lj, -suopuhe-mv.
FESTIVAL_FOREIGN_VOICES: dict[str, tuple[str, str, dict[str, str]]] = {
    "it-lp": ("italian/lp_diphone", "voice_lp_diphone", _ITALIAN),
    "it-pc": ("italian/pc_diphone", "voice_pc_diphone", _ITALIAN),
    "cs-dita": ("czech/czech_dita", "voice_czech_dita", _CZECH),
    "cs-krb": ("czech/czech_krb", "voice_czech_krb", _CZECH),
    "cs-machac": ("czech/czech_machac", "voice_czech_machac", _CZECH),
    "cs-ph": ("czech/czech_ph", "voice_czech_ph", _CZECH),
    "fi-lj": ("finnish/suo_fi_lj_diphone", "voice_suo_fi_lj_diphone", _FINNISH),
    "fi-mv": ("finnish/hy_fi_mv_diphone", "voice_hy_fi_mv_diphone", _FINNISH),
}
FESTIVAL_VOICE_DIR = Path("/usr/share/festival/voices")


def installed_foreign_voices() -> list[str]:
    return [n for n, (folder, _, _) in FESTIVAL_FOREIGN_VOICES.items() if (FESTIVAL_VOICE_DIR / folder).is_dir()]


def foreign_phone(voice: str, phone: str) -> str:
    """A foreign festival voice's phone -> the ARPAbet phone with its mouth ('a1:' -> 'aa')."""
    table = FESTIVAL_FOREIGN_VOICES[voice][2]
    p = phone if phone in table else phone.rstrip(":")
    if p not in table and p[-1:] == "1":  # Italian marks stressed vowels with a 1
        p = p[:-1]
    if p not in table:
        raise SynthesisError(f"festival voice {voice} spoke phone {phone!r}, which has no mouth mapping")
    return table[p]


class SynthesisError(RuntimeError):
    pass


@dataclass(frozen=True)
class Voice:
    """One way of speaking: an engine, a voice of it, and a rate and pitch setting.

    ``rate_pct`` is speaking rate relative to the voice's own (100 = as shipped; 125 = faster);
    ``pitch_pct`` scales the mean pitch. Engines without a control for one ignore it.
    """

    engine: str
    name: str
    rate_pct: int = 100
    pitch_pct: int = 100

    @property
    def id(self) -> str:
        return f"{self.engine}-{self.name}-r{self.rate_pct}-p{self.pitch_pct}".replace("+", "_")


def _ends_to_phones(ends: list[tuple[float, str]], duration_s: float) -> Phones:
    """Engine end-time lists -> contiguous segments from 0 to the end of the audio."""
    out: Phones = []
    start = 0.0
    for end, phone in ends:
        end = min(end, duration_s)
        if end > start:
            out.append((start, end, phone))
            start = end
    if duration_s > start:
        out.append((start, duration_s, "pau"))
    return out


def flite(text: str, out_wav: Path, voice: Voice) -> Phones:
    # flite's duration_stretch is a time scale: >1 is slower, so it is the inverse of the rate.
    stretch = 100.0 / voice.rate_pct
    cmd = ["flite", "-voice", voice.name, "-psdur", "--setf", f"duration_stretch={stretch:.3f}"]
    if voice.pitch_pct != 100:
        base_f0 = 100 if voice.name in ("kal", "kal16", "awb", "rms") else 160
        cmd += ["--setf", f"int_f0_target_mean={base_f0 * voice.pitch_pct / 100:.0f}"]
    cmd += ["-t", text, "-o", str(out_wav)]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=120, check=True)
    except (OSError, subprocess.SubprocessError) as e:
        raise SynthesisError(f"flite failed for voice {voice.name}: {e}") from e
    ends = []
    for tok in res.stdout.split():
        phone, _, t = tok.rpartition(":")
        if phone:
            ends.append((float(t), phone))
    return _ends_to_phones(ends, sf.info(str(out_wav)).duration)


def _scheme_string(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


# Diphone voices lacking a diphone say so and splice in silence ("#-#"): the audio then lacks
# phones its timing file claims, so such a sentence would teach wrong labels and is dropped.
_STAND_IN = "using default diphone"


def _festival_script(command: str, voice: Voice, items: list[tuple[str, Path]], tmp: Path, first: int) -> str:
    lines = [f"({command})", f"(Parameter.set 'Duration_Stretch {100.0 / voice.rate_pct:.3f})"]
    for i, (text, wav) in enumerate(items[first:], start=first):
        # A marker on stderr before each sentence ties festival's warnings to the sentence.
        lines += [f'(format stderr "@@ {i}\\n")',
                  f"(set! utt (Utterance Text {_scheme_string(text)}))", "(utt.synth utt)",
                  f"(utt.save.wave utt {_scheme_string(str(wav))} 'riff)",
                  f"(utt.save.segs utt {_scheme_string(str(tmp / f'{i}.segs'))})"]
    return "\n".join(lines) + "\n"


def festival_batch(items: list[tuple[str, Path]], voice: Voice) -> list[Phones | None]:
    """Render many sentences in one festival process (its start-up dominates a single one).

    A sentence festival cannot say (it stops with an error) or says with a stand-in diphone
    comes back as ``None`` and leaves no WAV; the rest of the batch goes on.
    """
    foreign = voice.engine == "festival-foreign"
    table = FESTIVAL_FOREIGN_VOICES if foreign else FESTIVAL_VOICES
    if voice.name not in table:
        raise SynthesisError(f"unknown {voice.engine} voice {voice.name!r} (have {sorted(table)})")
    command = table[voice.name][1] if foreign else table[voice.name]
    # English voices already speak the phone spelling visemes.py reads.
    fold = (lambda p: foreign_phone(voice.name, p)) if foreign else (lambda p: p)
    dropped: set[int] = set()
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        first = 0
        while first < len(items):
            script = tmp / "run.scm"
            script.write_text(_festival_script(command, voice, items, tmp, first))
            try:
                res = subprocess.run(["festival", "-b", str(script)], capture_output=True, text=True,
                                     errors="replace", timeout=3600)
            except (OSError, subprocess.SubprocessError) as e:
                raise SynthesisError(f"festival failed for voice {voice.name}: {e}") from e
            current, last = None, first - 1
            for line in res.stderr.splitlines():
                if line.startswith("@@ "):
                    current = last = int(line[3:])
                elif _STAND_IN in line and current is not None:
                    dropped.add(current)
            if res.returncode == 0:
                break
            if last < first:
                raise SynthesisError(f"festival failed for voice {voice.name}: {res.stderr.strip()[-300:]}")
            dropped.add(last)  # the sentence it stopped on; go on after it
            first = last + 1
        out: list[Phones | None] = []
        for i, (_, wav) in enumerate(items):
            seg = tmp / f"{i}.segs"
            if i in dropped or not seg.exists() or not wav.exists():
                wav.unlink(missing_ok=True)
                out.append(None)
                continue
            ends = []
            for line in seg.read_text().splitlines():
                parts = line.split()
                if len(parts) == 3 and not line.startswith("#"):
                    ends.append((float(parts[0]), fold(parts[2])))
            out.append(_ends_to_phones(ends, sf.info(str(wav)).duration))
        return out


def available_engines() -> dict[str, bool]:
    espeak_ok = False
    try:
        from . import tts_espeak  # noqa: F401  (ctypes load of libespeak-ng)
        espeak_ok = bool(tts_espeak.list_voices())
    except Exception:
        espeak_ok = False
    from . import tts_piper

    piper_ok = tts_piper.available()
    from . import tts_kokoro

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
        from . import tts_espeak
        rate_wpm = round(175 * voice.rate_pct / 100)
        pitch = max(0, min(99, round(50 * voice.pitch_pct / 100)))
        return [tts_espeak.synthesize(text, wav, voice=voice.name, rate_wpm=rate_wpm, pitch=pitch)
                for text, wav in items]
    if voice.engine in ("piper", "piper-accents"):
        from . import tts_piper
        # The seed picks the prosody noise scales, fixed per voice setting and sentence; the
        # network samples the noise itself unseeded, so no two renderings are identical.
        return [tts_piper.synthesize(text, wav, voice.name, voice.rate_pct,
                                     seed=int(hashlib.sha1(f"{voice.id}|{text}".encode()).hexdigest()[:8], 16))
                for text, wav in items]
    if voice.engine == "kokoro":
        from . import tts_kokoro
        return [tts_kokoro.synthesize(text, wav, voice.name, voice.rate_pct) for text, wav in items]
    raise SynthesisError(f"unknown engine {voice.engine!r}")
