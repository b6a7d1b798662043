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
import zlib
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

from live2d_sync.training import synth as tts
from live2d_sync.engine.visemes import read_phones, write_phones

CORPUS_SAMPLE_RATE = 16000
DROPPED_FILE = "dropped.txt"
# Every engine that reports exact phone timings, in the order a build renders them.
ENGINES = ("flite", "festival", "festival-foreign", "espeak", "piper", "piper-accents", "kokoro")
MANIFEST_COLUMNS = ("id", "speaker", "duration_s", "label_source", "license", "origin",
                    "engine", "voice", "rate_pct", "pitch_pct", "sentence")
# A revoiced corpus also names the rendering each entry was made from.
REVOICED_COLUMNS = MANIFEST_COLUMNS + ("source_id",)

# (rate_pct, pitch_pct) settings a voice is rendered at; each sentence takes a few of them,
# so the corpus covers slow and fast, low and high speech without rendering every combination.
FLITE_VARIANTS = ((100, 100), (80, 100), (125, 100), (100, 85), (100, 120), (112, 110), (90, 92))
FESTIVAL_DIPHONE_VARIANTS = ((100, 100), (85, 100), (118, 100))
ESPEAK_VARIANTS = ((100, 100), (80, 90), (120, 110), (110, 70), (90, 130))
# Piper has no pitch control; its prosody noise varies per sentence instead (see synth.piper).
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
        from live2d_sync.training.synth import espeak as tts_espeak
        plan += [("espeak", v, ESPEAK_VARIANTS, tuple(v + s for s in ESPEAK_SPEAKERS))
                 for v in tts_espeak.list_voices() if "+" not in v]
    if have["piper"] and ("piper" in engines or "piper-accents" in engines):
        from live2d_sync.training.synth import piper as tts_piper
        voices = tts_piper.installed_voices()
        if "piper" in engines:
            plan += fixed("piper", voices, PIPER_VARIANTS)
        if "piper-accents" in engines:
            plan += fixed("piper-accents", [f"{v}+{a}" for v in voices for a in tts_piper.PIPER_ACCENTS],
                          PIPER_VARIANTS)
    if "kokoro" in engines and have["kokoro"]:
        from live2d_sync.training.synth import kokoro as tts_kokoro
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


def _in_workers(job, batches: list[tuple], total: int, jobs: int | None, progress: bool, desc: str):
    """Run ``job(*batch)`` for each batch in worker processes, with a progress bar over ``total``
    utterances; yields ``(n, rows, lost)`` as the n-th batch finishes (``job`` returns the
    batch's manifest rows and the ids it could not make)."""
    if not batches:
        return
    from tqdm import tqdm

    with tqdm(total=total, unit="utt", disable=not progress, desc=desc) as bar, \
            ProcessPoolExecutor(max_workers=jobs or os.cpu_count() or 1) as ex:
        futs = [ex.submit(job, *batch) for batch in batches]
        for n, fut in enumerate(as_completed(futs)):
            rows, lost = fut.result()
            bar.update(len(rows) + len(lost))
            yield n, rows, lost


def read_manifest(corpus_dir: str | Path) -> list[dict]:
    path = Path(corpus_dir) / "manifest.tsv"
    if not path.exists():
        raise FileNotFoundError(f"{corpus_dir} has no manifest.tsv (not a corpus folder)")
    lines = [l.split("\t") for l in path.read_text(encoding="utf-8").splitlines() if l.strip()]
    return [dict(zip(lines[0], l)) for l in lines[1:]]


def write_manifest(out: Path, rows: list[dict], columns: tuple[str, ...] = MANIFEST_COLUMNS) -> None:
    tmp = out / "manifest.tsv.tmp"
    with open(tmp, "w", encoding="utf-8") as f:
        f.write("\t".join(columns) + "\n")
        for r in sorted(rows, key=lambda r: r["id"]):
            f.write("\t".join(str(r.get(c, "")) for c in columns) + "\n")
    os.replace(tmp, out / "manifest.tsv")


def _write_dropped(path: Path, dropped: set[str]) -> None:
    if dropped:
        path.write_text("".join(f"{d}\n" for d in sorted(dropped)))


def read_dropped(corpus_dir: str | Path) -> set[str]:
    """Ids of renderings a voice could not say faithfully (see synth.festival.festival_batch)."""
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
    # Sentences a voice could not say faithfully (see synth.festival.festival_batch), kept so a
    # rerun does not try them again.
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
    for n, new, lost in _in_workers(_render_job, [(str(out), v, ss) for v, ss in jobs_list],
                                    sum(len(s) for _, s in jobs_list), jobs, progress, "rendering"):
        rows += new
        dropped.update(lost)
        if n % 10 == 0:  # a killed build keeps what it rendered
            write_manifest(out, rows)
            _write_dropped(dropped_file, dropped)
    write_manifest(out, rows)
    _write_dropped(dropped_file, dropped)
    tmp = out / ".tmp"
    if tmp.exists() and not any(tmp.iterdir()):
        tmp.rmdir()
    return rows


# What revoice_corpus draws per rendering. Pitch 0.75-1.9 times the voice's own: on the Piper
# voice (about 150 Hz) that spans a deep male voice to a high female or child voice (110-290
# Hz). Formants follow pitch loosely, as vocal tracts do (women's formants sit about 15 %
# above men's at about 1.8 times the pitch: 1.8 ** 0.2 = 1.12), with a 4 % spread of their
# own and within the range training's VTLP warps to (0.88-1.12, plus a little). Intonation
# 0.6 (flat) to 1.5 (lively) times the voice's own excursions.
REVOICE_F0_RATIO = (0.75, 1.9)
REVOICE_FORMANT_EXPONENT = 0.2
REVOICE_FORMANT_SPREAD = 0.04
REVOICE_FORMANT_RATIO = (0.88, 1.2)
REVOICE_F0_RANGE = (0.6, 1.5)


def revoice_draw(uid: str, seed: int = 0) -> tuple[float, float, float]:
    """(pitch ratio, formant ratio, intonation range) for one rendering, the same on a rerun."""
    # Seed 0 draws from the rendering's id alone, so the default reproduces the revoiced
    # corpora of docs/experiments.md.
    key = zlib.crc32(uid.encode())
    rng = np.random.default_rng(key if seed == 0 else [key, seed])
    lo, hi = REVOICE_F0_RATIO
    f0_ratio = float(np.exp(rng.uniform(np.log(lo), np.log(hi))))
    formant = f0_ratio ** REVOICE_FORMANT_EXPONENT * float(np.exp(rng.normal(0.0, REVOICE_FORMANT_SPREAD)))
    formant = float(np.clip(formant, *REVOICE_FORMANT_RATIO))
    return f0_ratio, formant, float(rng.uniform(*REVOICE_F0_RANGE))


def _revoice_job(src_dir: str, out_dir: str, rows: list[dict], seed: int) -> tuple[list[dict], list[str]]:
    """Revoice some renderings -> (their new manifest rows, "id: reason" of those that failed)."""
    from .augment import revoice

    src, out = Path(src_dir), Path(out_dir)
    new, failed = [], []
    for r in rows:
        f0_ratio, formant, f0_range = revoice_draw(r["id"], seed)
        voice, _, sentence = r["id"].partition("__")
        tag = f"-rv{round(f0_ratio * 100)}f{round(formant * 100)}"
        uid = f"{voice}{tag}__{sentence}" if sentence else f"{voice}{tag}"
        try:
            audio, phones = load_utterance(src, r["id"])
            if not len(audio):
                raise ValueError("no audio")
            text = (src / f"{r['id']}.txt").read_text(encoding="utf-8")
            y = revoice(audio, CORPUS_SAMPLE_RATE, f0_ratio, formant, f0_range)
        except (OSError, ValueError, RuntimeError) as e:   # a broken file, not the whole batch
            failed.append(f"{r['id']}: {e}")
            continue
        tmp = out / f"{uid}.tmp.wav"
        sf.write(str(tmp), y, CORPUS_SAMPLE_RATE, subtype="PCM_16")
        write_phones(out / f"{uid}.phones.tsv", phones)
        (out / f"{uid}.txt").write_text(text, encoding="utf-8")
        os.replace(tmp, out / f"{uid}.wav")
        new.append(dict(r, id=uid, speaker=f"{r.get('speaker', voice)}-revoiced",
                        origin=f"{r.get('origin', voice)}, revoiced (pitch x{f0_ratio:.2f}, formants "
                               f"x{formant:.2f}, intonation x{f0_range:.2f})",
                        pitch_pct=str(round(f0_ratio * 100)), source_id=r["id"]))
    return new, failed


def revoice_corpus(src_dir: str | Path, out_dir: str | Path, *, seed: int = 0, jobs: int | None = None,
                   limit: int | None = None, progress: bool = True, batch_size: int = 40
                   ) -> tuple[list[dict], list[str]]:
    """Every rendering of ``src_dir`` once more in another speaker's voice (:func:`augment.revoice`,
    pitch and formants drawn by :func:`revoice_draw`), with the same labels; resumable.
    Returns the manifest rows and "id: reason" for each rendering that could not be read.

    A neural voice carries one real speaker's coarticulation and timing, but only one vocal
    tract and pitch; this gives the same speech many. Ids keep their sentence (``__`` part), so
    training's held-out sentences stay held out.
    """
    src, out = Path(src_dir), Path(out_dir)
    if src.resolve() == out.resolve():
        raise ValueError("revoice writes a new corpus folder; give an output other than the source")
    rows = read_manifest(src)[:limit] if limit else read_manifest(src)
    out.mkdir(parents=True, exist_ok=True)
    done = {r.get("source_id"): r for r in read_manifest(out)} if (out / "manifest.tsv").exists() else {}
    todo = [r for r in rows if r["id"] not in done]
    result, failed = list(done.values()), []
    batches = [(str(src), str(out), todo[i:i + batch_size], seed) for i in range(0, len(todo), batch_size)]
    for n, new, lost in _in_workers(_revoice_job, batches, len(todo), jobs, progress, "revoicing"):
        result += new
        failed += lost
        if n % 10 == 0:  # a killed run keeps what it made
            write_manifest(out, result, REVOICED_COLUMNS)
    write_manifest(out, result, REVOICED_COLUMNS)
    return result, failed


def load_utterance(corpus_dir: str | Path, uid: str) -> tuple[np.ndarray, list]:
    """(16 kHz float32 audio, phones) of one corpus entry."""
    d = Path(corpus_dir)
    audio, sr = sf.read(str(d / f"{uid}.wav"), dtype="float32", always_2d=True)
    audio = audio.mean(axis=1)
    if sr != CORPUS_SAMPLE_RATE:
        audio = soxr.resample(audio, sr, CORPUS_SAMPLE_RATE, quality="HQ")
    return audio, read_phones(d / f"{uid}.phones.tsv")
