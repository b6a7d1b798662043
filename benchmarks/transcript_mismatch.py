"""Where the transcript-mismatch threshold comes from: each clip of a corpus folder aligned to
its own transcript and to another clip's, and the path's mean margin per hop of each.

    python benchmarks/transcript_mismatch.py data/heldout_text/kokoro [more folders] [--shift 7]

Prints the margins' spread for right and wrong transcripts, how many of each the shipped
threshold (engine.transcript.MISMATCH_MARGIN) accepts, and the threshold halfway between the
lowest right and highest wrong margin. Pick it on synthetic speech, not on the recordings scored.
"""
import argparse
import warnings
from pathlib import Path

import numpy as np

from live2d_sync.engine.transcript import MISMATCH_MARGIN, track_file_with_text
from live2d_sync.training.corpus import read_manifest


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--shift", type=int, default=7, help="the wrong transcript is the clip this many rows on")
    a = ap.parse_args()
    right, wrong = [], []
    for d in map(Path, a.dirs):
        rows = read_manifest(d)
        texts = [(d / f"{r['id']}.txt").read_text(encoding="utf-8") for r in rows]
        for i, r in enumerate(rows):
            wav = d / f"{r['id']}.wav"
            other = texts[(i + a.shift) % len(texts)]
            if other.strip() == texts[i].strip():
                other = texts[(i + a.shift + 1) % len(texts)]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                right.append(track_file_with_text(wav, texts[i], 24, "rhubarb", warn=False).alignment.mean_margin)
                wrong.append(track_file_with_text(wav, other, 24, "rhubarb", warn=False).alignment.mean_margin)
    right, wrong = np.array(right), np.array(wrong)
    q = lambda x: " ".join(f"{v:.2f}" for v in np.percentile(x, [0, 5, 50, 95, 100]))  # noqa: E731
    print(f"| transcript | clips | margin min / 5 % / median / 95 % / max | accepted at {MISMATCH_MARGIN} |")
    print("|---|---|---|---|")
    print(f"| right | {len(right)} | {q(right)} | {(right >= MISMATCH_MARGIN).sum()} |")
    print(f"| another clip's | {len(wrong)} | {q(wrong)} | {(wrong >= MISMATCH_MARGIN).sum()} |")
    print(f"\nhalfway between the lowest right ({right.min():.2f}) and the highest wrong ({wrong.max():.2f}): "
          f"{(right.min() + wrong.max()) / 2:.2f}")


if __name__ == "__main__":
    main()
