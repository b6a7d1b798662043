"""Render one Kokoro voice reading the ARCTIC prompts: a held-out voice with exact labels, for
measuring what minutes of adaptation bring (benchmarks/adapt_eval.py). The first sentences up
to --train-min minutes go to OUT/train, the last --test sentences to OUT/test.

    python benchmarks/render_voice.py data/kokoro_kumo --voice jm_kumo --train-min 10 --test 40
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import soundfile as sf
import soxr

from live2d_sync.training.corpus import CORPUS_SAMPLE_RATE, read_sentences, write_manifest
from live2d_sync.training.synth import kokoro
from live2d_sync.engine.visemes import write_phones


def render(s, voice, d: Path, rows):
    raw = d / f"{s.id}.raw.wav"
    phones = kokoro.synthesize(s.text, raw, voice)
    a, sr = sf.read(str(raw), dtype="float32")
    raw.unlink()
    a = soxr.resample(a, sr, CORPUS_SAMPLE_RATE, quality="HQ")
    a = a * min(1.0, 0.99 / max(1e-9, float(np.abs(a).max())))
    dur = len(a) / CORPUS_SAMPLE_RATE
    sf.write(str(d / f"{s.id}.wav"), a, CORPUS_SAMPLE_RATE, subtype="PCM_16")
    write_phones(d / f"{s.id}.phones.tsv", [(x, min(y, dur), p) for x, y, p in phones if x < dur])
    (d / f"{s.id}.txt").write_text(s.text + "\n")
    rows.append(dict(id=s.id, speaker=f"kokoro-{voice}", duration_s=f"{dur:.3f}", label_source="synth-exact",
                     license="generated", origin="kokoro " + voice, sentence=s.id))
    return dur


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("out")
    ap.add_argument("--voice", default="jm_kumo")
    ap.add_argument("--train-min", type=float, default=10)
    ap.add_argument("--test", type=int, default=40)
    ap.add_argument("--text", default="../shared/data/text/arctic_prompts.txt")
    a = ap.parse_args()
    ss = read_sentences(a.text)
    out = Path(a.out)
    for part, sents, limit in (("test", ss[-a.test:], None), ("train", ss[:-a.test], a.train_min * 60)):
        d = out / part
        d.mkdir(parents=True, exist_ok=True)
        rows, total = [], 0.0
        for s in sents:
            total += render(s, a.voice, d, rows)
            if len(rows) % 10 == 0:
                print(part, len(rows), f"{total / 60:.1f} min", flush=True)
            if limit and total >= limit:
                break
        write_manifest(d, rows)
        print(part, "done", len(rows), f"{total / 60:.1f} min", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
