"""DTW audio time-warping: carry a labelled rendition's track onto another recording of the text.

As in the reference paper: two recordings of the same sentence are aligned by dynamic time
warping of their cepstra, and each hop of the unlabelled one takes the label of the hop of
the labelled one it is matched to. Used to label recordings nobody aligned, such as a user
reading the prompts in their own voice, from a synthetic rendition with exact timings.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .features import FeatureConfig, compute_features

# Cepstra without c0 (loudness) and without deltas: the spectral shape is what two voices saying
# the same phone share; per-utterance normalisation removes each voice's own average timbre.
_CEPSTRA = slice(1, 13)


def alignment_features(feats: np.ndarray) -> np.ndarray:
    """(n, 28) features -> (n, 12) per-utterance normalised cepstra for matching."""
    c = feats[:, _CEPSTRA].astype(np.float64)
    return (c - c.mean(0)) / (c.std(0) + 1e-6)


def dtw_path(a: np.ndarray, b: np.ndarray, band: float = 0.25) -> np.ndarray:
    """Optimal warping path between (n, d) and (m, d) sequences, as (k, 2) index pairs.

    dtaidistance's C implementation (Euclidean frame distance, steps (1,0), (0,1), (1,1)); a
    band of ``band`` times the longer length (at least the length difference) keeps the path
    near the diagonal, as two readings of one sentence differ in tempo, not in order.
    """
    from dtaidistance import dtw_ndim

    n, m = len(a), len(b)
    if not n or not m:
        raise ValueError("cannot align an empty sequence")
    window = max(int(band * max(n, m)), abs(n - m) + 1)
    path = dtw_ndim.warping_path(np.ascontiguousarray(a, np.float64), np.ascontiguousarray(b, np.float64),
                                 window=window, use_c=True)
    return np.array(path, dtype=np.int64)


def transfer_phones(ref_audio: np.ndarray, ref_phones, target_audio: np.ndarray,
                    cfg: FeatureConfig = FeatureConfig()) -> list[tuple[float, float, str]]:
    """The reference's phones warped onto the target recording, as ``(start_s, end_s, phone)``.

    Each reference phone boundary moves to the target time its hop is matched to, so the
    result is a phone file like any other and goes through the same tables.
    """
    ra, ta = compute_features(ref_audio, cfg), compute_features(target_audio, cfg)
    path = dtw_path(alignment_features(ra), alignment_features(ta))
    hop_s = cfg.hop_ms / 1000.0
    # For each reference hop, the first target hop matched to it.
    first = np.full(len(ra), -1)
    for i, j in path[::-1]:
        first[i] = j
    dur = len(target_audio) / cfg.sample_rate

    def warp(t):
        i = min(len(ra) - 1, int(t / hop_s))
        return min(dur, first[i] * hop_s)

    out = []
    for s, e, p in ref_phones:
        ws = 0.0 if not out else out[-1][1]
        we = dur if e >= ref_phones[-1][1] - 1e-9 else max(ws, warp(e))
        if we > ws:
            out.append((ws, we, p))
    return out


def label_own_recordings(recordings_dir: str | Path, reference_corpus: str | Path, out_dir: str | Path,
                         reference_voice: str = "flite-slt", progress: bool = True) -> list[dict]:
    """Turn a user's readings of corpus sentences into a labelled corpus folder.

    Each recording is named by its sentence id (``arctic_a0001.wav``, any audio format); it gets
    the phones of a synthetic rendition of that sentence warped onto it, and the output folder
    has the corpus layout, so ``train`` can fine-tune on the user's own voice.
    """
    import soundfile as sf

    from .audio import load_audio
    from .corpus import load_utterance, read_manifest, write_manifest
    from .export import find_audio
    from .visemes import write_phones

    ref_rows = read_manifest(reference_corpus)
    by_sentence: dict[str, list[dict]] = {}
    for r in ref_rows:
        by_sentence.setdefault(r.get("sentence", ""), []).append(r)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    files = find_audio(Path(recordings_dir))
    if not files:
        raise ValueError(f"{recordings_dir} holds no audio files")
    it = files
    if progress:
        from tqdm import tqdm
        it = tqdm(files, unit="file", desc="labelling")
    for w in it:
        sid = w.stem
        cands = by_sentence.get(sid)
        if not cands:
            raise ValueError(f"{w}: no rendition of sentence {sid!r} in {reference_corpus} "
                             "(recordings are named by the sentence id they read)")
        # A neutral-rate rendition of the preferred voice: tempo differences are what DTW absorbs.
        cands = sorted(cands, key=lambda r: (not r["id"].startswith(reference_voice), r.get("rate_pct") != "100"))
        ref = cands[0]
        ref_audio, ref_phones = load_utterance(reference_corpus, ref["id"])
        audio = load_audio(w)
        phones = transfer_phones(ref_audio, ref_phones, audio)
        uid = f"own__{sid}"
        sf.write(str(out / f"{uid}.wav"), audio, 16000, subtype="PCM_16")
        write_phones(out / f"{uid}.phones.tsv", phones)
        (out / f"{uid}.txt").write_text((Path(reference_corpus) / f"{ref['id']}.txt").read_text(encoding="utf-8"),
                                         encoding="utf-8")
        rows.append(dict(id=uid, speaker="own", duration_s=f"{len(audio) / 16000:.3f}",
                         label_source=f"dtw-transfer from {ref['id']}", license="user recording",
                         origin=str(w), engine="recording", voice="own", rate_pct="", pitch_pct="",
                         sentence=sid))
    write_manifest(out, rows)
    return rows
