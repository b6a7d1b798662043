"""Festival, driven through its command line in batches: English diphone and HTS voices,
and ``festival-foreign``, its Italian, Czech and Finnish voices reading English text with
their phones folded onto ARPAbet."""
from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path

import soundfile as sf

from .base import Phones, SynthesisError, Voice, ends_to_phones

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
    # English voices already speak the phone spelling live2d_sync.engine.visemes reads.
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
            out.append(ends_to_phones(ends, sf.info(str(wav)).duration))
        return out


