"""How well DTW time-warping carries one rendition's labels onto another of the same sentence.

For sentences of a corpus, a reference rendition (flite slt, normal rate) is warped onto every
other voice's rendition; the warped track is compared, frame by frame at 24 fps, with the
exact track that voice's synthesizer reported. Prints a table per target engine.

    python benchmarks/dtw_transfer.py data/corpus --sentences 40
"""
import argparse
import collections
import time


from live2d_sync.training.align import transfer_phones
from live2d_sync.training.corpus import load_utterance, read_manifest
from live2d_sync.training.evaluate import Counts, truth_frames
from live2d_sync.engine.visemes import CLOSED, MOUTH_SETS


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("corpus")
    ap.add_argument("--sentences", type=int, default=40)
    ap.add_argument("--reference", default="flite-slt-r100-p100")
    a = ap.parse_args()
    rows = read_manifest(a.corpus)
    by_sentence = collections.defaultdict(list)
    for r in rows:
        by_sentence[r["sentence"]].append(r)
    sentences = [s for s, rs in sorted(by_sentence.items())
                 if any(r["id"].startswith(a.reference + "__") for r in rs)][: a.sentences]
    stats = {}
    t0 = time.time()
    for s in sentences:
        ref = next(r for r in by_sentence[s] if r["id"].startswith(a.reference + "__"))
        ref_audio, ref_phones = load_utterance(a.corpus, ref["id"])
        for r in by_sentence[s]:
            if r is ref:
                continue
            audio, phones = load_utterance(a.corpus, r["id"])
            warped = transfer_phones(ref_audio, ref_phones, audio)
            dur_ms = len(audio) / 16
            for ms in ("canonical", "rhubarb"):
                names = MOUTH_SETS[ms]
                truth = truth_frames(phones, dur_ms, 24, ms)
                pred = truth_frames(warped, dur_ms, 24, ms)
                c = stats.setdefault((r["engine"], ms), Counts(len(names)))
                c.add(truth, pred, names.index(CLOSED[ms]), dur_ms / 1000)
    print(f"{len(sentences)} sentences, reference {a.reference}, {time.time() - t0:.0f} s\n")
    print("| target engine | set | frames | strict % | ±1 % | closed R±1 % | closed P % |")
    print("|---|---|---|---|---|---|---|")
    for (engine, ms), c in sorted(stats.items()):
        m = c.metrics()
        print(f"| {engine} | {ms} | {c.frames} | {100 * m['strict']:.1f} | {100 * m['tol1']:.1f} | "
              f"{100 * m['closed_R1']:.1f} | {100 * m['closed_P']:.1f} |")


if __name__ == "__main__":
    main()
