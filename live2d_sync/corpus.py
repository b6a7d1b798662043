"""Training corpora rendered by speech synthesizers, with exact phone timings as labels.

``build_corpus`` renders every sentence of a text file with several voices, rates and pitches
and writes the layout of ``shared/data/real_dev``: ``<id>.wav`` (16 kHz mono 16-bit),
``<id>.txt``, ``<id>.phones.tsv`` and ``manifest.tsv``. A corpus folder is what ``train`` and
``eval`` read, so the same code scores synthetic and real folders.
"""
from __future__ import annotations

import hashlib
import os
import random
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

from . import tts
from .visemes import read_phones, write_phones

CORPUS_SAMPLE_RATE = 16000
DROPPED_FILE = "dropped.txt"
# Every engine that reports exact phone timings, in the order a build renders them.
ENGINES = ("flite", "festival", "festival-foreign", "espeak", "piper", "piper-accents", "kokoro")
MANIFEST_COLUMNS = ("id", "speaker", "duration_s", "label_source", "license", "origin",
                    "engine", "voice", "rate_pct", "pitch_pct", "sentence")

# (rate_pct, pitch_pct) settings a voice is rendered at; each sentence takes a few of them,
# so the corpus covers slow and fast, low and high speech without rendering every combination.
FLITE_VARIANTS = ((100, 100), (80, 100), (125, 100), (100, 85), (100, 120), (112, 110), (90, 92))
FESTIVAL_DIPHONE_VARIANTS = ((100, 100), (85, 100), (118, 100))
ESPEAK_VARIANTS = ((100, 100), (80, 90), (120, 110), (110, 70), (90, 130))
# Piper has no pitch control; its prosody noise varies per sentence instead (see tts_piper).
PIPER_VARIANTS = ((100, 100), (85, 100), (115, 100), (125, 100), (92, 100))
# Kokoro has a speed control and no pitch control either. Each sentence is read by one of its
# voices (drawn per sentence, as espeak's speaker variants are): a neural voice renders at
# about twice real time on one core, so every voice reading every sentence would take hours.
KOKORO_VARIANTS = ((100, 100), (88, 100), (112, 100), (122, 100))
# espeak-ng has eight English accents and a dozen speaker variants of each; every sentence
# takes one variant per accent, so all 104 combinations are heard without rendering each.
ESPEAK_SPEAKERS = ("", "+m1", "+m3", "+m5", "+m7", "+f1", "+f2", "+f3", "+f4", "+f5")


@dataclass(frozen=True)
class Sentence:
    id: str
    text: str


def read_sentences(path: str | Path) -> list[Sentence]:
    """``id<TAB>text`` lines (the arctic prompts' layout) or plain lines of text."""
    if not Path(path).is_file():
        raise FileNotFoundError(f"{path}: no such text file")
    out = []
    for i, line in enumerate(Path(path).read_text(encoding="utf-8").splitlines()):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        if "\t" in line:
            sid, text = line.split("\t", 1)
        else:
            sid, text = f"s{i + 1:05d}", line
        out.append(Sentence(sid.strip(), text.strip()))
    return out


def check_engines(engines: tuple[str, ...]) -> None:
    """An engine name nothing here knows would render nothing, silently: refuse it."""
    unknown = [e for e in engines if e not in ENGINES]
    if unknown:
        raise ValueError(f"unknown engine {', '.join(map(repr, unknown))} (choose from {', '.join(ENGINES)})")


def voice_plan(engines: tuple[str, ...] = ENGINES) -> list[tuple[str, str, tuple, tuple[str, ...]]]:
    """[(engine, plan name, variants, speakers)] for every voice that reports exact timings here.

    Each sentence is read by one of ``speakers``, drawn per sentence when there are several
    (espeak's speaker variants of an accent, Kokoro's voices); the plan name seeds the draws.
    """
    check_engines(engines)
    have = tts.available_engines()
    plan = []

    def fixed(engine, names, variants):
        return [(engine, v, variants, (v,)) for v in names]

    if "flite" in engines and have["flite"]:
        plan += fixed("flite", tts.FLITE_VOICES, FLITE_VARIANTS)
    if "festival" in engines and have["festival"]:
        for v in tts.FESTIVAL_VOICES:
            # Festival's HTS voice ignores Duration_Stretch, so it gets one setting.
            plan += fixed("festival", [v], ((100, 100),) if v.endswith("hts") else FESTIVAL_DIPHONE_VARIANTS)
    if "festival-foreign" in engines and have["festival-foreign"]:
        plan += fixed("festival-foreign", tts.installed_foreign_voices(), FESTIVAL_DIPHONE_VARIANTS)
    if "espeak" in engines and have["espeak"]:
        from . import tts_espeak
        plan += [("espeak", v, ESPEAK_VARIANTS, tuple(v + s for s in ESPEAK_SPEAKERS))
                 for v in tts_espeak.list_voices() if "+" not in v]
    if have["piper"] and ("piper" in engines or "piper-accents" in engines):
        from . import tts_piper
        voices = tts_piper.installed_voices()
        if "piper" in engines:
            plan += fixed("piper", voices, PIPER_VARIANTS)
        if "piper-accents" in engines:
            plan += fixed("piper-accents", [f"{v}+{a}" for v in voices for a in tts_piper.PIPER_ACCENTS],
                          PIPER_VARIANTS)
    if "kokoro" in engines and have["kokoro"]:
        from . import tts_kokoro
        plan.append(("kokoro", "", KOKORO_VARIANTS, tts_kokoro.VOICES))
    return plan


def _seed(*parts: str) -> int:
    return int.from_bytes(hashlib.sha1("|".join(parts).encode()).digest()[:8], "little")


def _render_job(out_dir: str, voice: tts.Voice, sentences: list[Sentence]) -> tuple[list[dict], list[str]]:
    """Render sentences with one voice; returns manifest rows and the ids the voice could not
    say faithfully. Runs in a worker process."""
    out = Path(out_dir)
    items, ids = [], []
    tmp_dir = out / ".tmp"
    tmp_dir.mkdir(exist_ok=True)
    for s in sentences:
        uid = f"{voice.id}__{s.id}"
        ids.append(uid)
        items.append((s.text, tmp_dir / f"{uid}.raw.wav"))
    phones_list = tts.synthesize_batch(items, voice)
    rows, dropped = [], []
    for s, uid, (_, raw), phones in zip(sentences, ids, items, phones_list):
        if phones is None:
            dropped.append(uid)
            continue
        audio, sr = sf.read(str(raw), dtype="float32", always_2d=True)
        audio = audio.mean(axis=1)
        if sr != CORPUS_SAMPLE_RATE:
            audio = soxr.resample(audio, sr, CORPUS_SAMPLE_RATE, quality="HQ")
        raw.unlink()
        peak = float(np.max(np.abs(audio))) if len(audio) else 0.0
        if peak > 0.99:  # some voices clip after resampling; scale rather than wrap
            audio = audio * (0.99 / peak)
        duration_s = len(audio) / CORPUS_SAMPLE_RATE
        phones = [(a, min(b, duration_s), p) for a, b, p in phones if a < duration_s]
        sf.write(str(out / f"{uid}.wav"), audio, CORPUS_SAMPLE_RATE, subtype="PCM_16")
        write_phones(out / f"{uid}.phones.tsv", phones)
        (out / f"{uid}.txt").write_text(s.text + "\n", encoding="utf-8")
        rows.append(dict(id=uid, speaker=f"{voice.engine}-{voice.name}", duration_s=f"{duration_s:.3f}",
                         label_source="synth-exact", license="generated (CMU ARCTIC prompts)",
                         origin=f"{voice.engine} {voice.name}", engine=voice.engine, voice=voice.name,
                         rate_pct=str(voice.rate_pct), pitch_pct=str(voice.pitch_pct), sentence=s.id))
    return rows, dropped


def read_manifest(corpus_dir: str | Path) -> list[dict]:
    path = Path(corpus_dir) / "manifest.tsv"
    if not path.exists():
        raise FileNotFoundError(f"{corpus_dir} has no manifest.tsv (not a corpus folder)")
    lines = [l.split("\t") for l in path.read_text(encoding="utf-8").splitlines() if l.strip()]
    return [dict(zip(lines[0], l)) for l in lines[1:]]


def write_manifest(out: Path, rows: list[dict]) -> None:
    tmp = out / "manifest.tsv.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("\t".join(MANIFEST_COLUMNS) + "\n")
        for r in sorted(rows, key=lambda r: r["id"]):
            f.write("\t".join(str(r.get(c, "")) for c in MANIFEST_COLUMNS) + "\n")
    os.replace(tmp, out / "manifest.tsv")


def _write_dropped(path: Path, dropped: set[str]) -> None:
    if dropped:
        path.write_text("".join(f"{d}\n" for d in sorted(dropped)))


def read_dropped(corpus_dir: str | Path) -> set[str]:
    """Ids of renderings a voice could not say faithfully (see tts.festival_batch)."""
    path = Path(corpus_dir) / DROPPED_FILE
    return set(path.read_text().split()) if path.exists() else set()


def build_corpus(text_file: str | Path, out_dir: str | Path, *, variants_per_voice: int = 2,
                 engines: tuple[str, ...] = ENGINES, limit: int | None = None,
                 jobs: int | None = None, batch_size: int = 40, progress: bool = True,
                 seed: int = 0) -> list[dict]:
    """Render ``text_file`` with every available voice; resumable (done ids are kept).

    ``seed`` picks which rate/pitch settings (and espeak speaker variants) each sentence gets;
    another seed renders another selection.
    """
    sentences = read_sentences(text_file)
    if limit:
        sentences = sentences[:limit]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    done = {r["id"]: r for r in read_manifest(out)} if (out / "manifest.tsv").exists() else {}
    # Sentences a voice could not say faithfully (see tts.festival_batch), kept so a rerun
    # does not try them again.
    dropped_file = out / DROPPED_FILE
    dropped = read_dropped(out)
    jobs_list = []
    for engine, name, variants, speakers in voice_plan(engines):
        per_voice: dict[tts.Voice, list[Sentence]] = {}
        for s in sentences:
            rng = random.Random(_seed(engine, name, s.id, *([str(seed)] if seed else [])))
            # One speaker draws nothing, so fixed voices keep the settings they always had.
            speaker = rng.choice(speakers) if len(speakers) > 1 else speakers[0]
            for rate, pitch in rng.sample(variants, min(variants_per_voice, len(variants))):
                v = tts.Voice(engine, speaker, rate, pitch)
                if f"{v.id}__{s.id}" not in done and f"{v.id}__{s.id}" not in dropped:
                    per_voice.setdefault(v, []).append(s)
        for v, ss in per_voice.items():
            for i in range(0, len(ss), batch_size):
                jobs_list.append((v, ss[i:i + batch_size]))
    rows = list(done.values())
    if jobs_list:
        from tqdm import tqdm
        bar = tqdm(total=sum(len(s) for _, s in jobs_list), unit="utt", disable=not progress,
                   desc="rendering")
        with ProcessPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as ex:
            futs = [ex.submit(_render_job, str(out), v, ss) for v, ss in jobs_list]
            for n, fut in enumerate(as_completed(futs)):
                new, lost = fut.result()
                rows += new
                dropped.update(lost)
                bar.update(len(new) + len(lost))
                if n % 10 == 0:  # a killed build keeps what it rendered
                    write_manifest(out, rows)
                    _write_dropped(dropped_file, dropped)
        bar.close()
    write_manifest(out, rows)
    _write_dropped(dropped_file, dropped)
    tmp = out / ".tmp"
    if tmp.exists() and not any(tmp.iterdir()):
        tmp.rmdir()
    return rows


def load_utterance(corpus_dir: str | Path, uid: str) -> tuple[np.ndarray, list]:
    """(16 kHz float32 audio, phones) of one corpus entry."""
    d = Path(corpus_dir)
    audio, sr = sf.read(str(d / f"{uid}.wav"), dtype="float32", always_2d=True)
    audio = audio.mean(axis=1)
    if sr != CORPUS_SAMPLE_RATE:
        audio = soxr.resample(audio, sr, CORPUS_SAMPLE_RATE, quality="HQ")
    return audio, read_phones(d / f"{uid}.phones.tsv")
