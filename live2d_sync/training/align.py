"""Labels fitted to audio: DTW transfer between recordings, and closures snapped to the sound.

DTW audio time-warping carries a labelled rendition's track onto another recording of the text.

As in the reference paper: two recordings of the same sentence are aligned by dynamic time
warping of their cepstra, and each hop of the unlabelled one takes the label of the hop of
the labelled one it is matched to. Used to label recordings nobody aligned, such as a user
reading the prompts in their own voice, from a synthetic rendition with exact timings.

A synthesizer's timings are exact for its own segmentation, but each voice's database was cut
by its own conventions, so closures begin and end up to tens of ms away from the sound (see
docs/experiments.md, closure boundaries). The lips close when the sound stops and open at the
burst, so :func:`snap_closures` moves each closed-mouth phone's edges to those moments when the
audio shows them clearly, and every voice teaches the same closure.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from live2d_sync.engine.features import FeatureConfig, compute_features
from live2d_sync.engine.visemes import CLOSED_PHONES, SILENCE, Phone, split_phone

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

    from live2d_sync.engine.audio import load_audio
    from .corpus import load_utterance, read_manifest, write_manifest
    from live2d_sync.engine.batch import find_audio
    from live2d_sync.engine.visemes import write_phones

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


# Every stop and nasal: the sound stops or drops at their closure whatever makes it.
STOP_PHONES = CLOSED_PHONES | {"T", "D", "K", "G", "N", "NG"}
SNAP_HOP_MS = 2.5          # fine enough that snapping adds no error of its own at a 10 ms hop
SNAP_WINDOW_MS = 10        # one pitch period or two: short enough to see a 10 ms closure onset
# A lip closure cuts the sound above the voice bar and the nasal murmur by 15-40 dB within
# 10 ms; a change smaller than this is a vowel's own movement, and the label stays where it is.
SNAP_MIN_JUMP_DB = 9.0
SNAP_MIN_PHONE_MS = 10     # what a neighbour, or the closure itself, keeps after a move


def _emphasised_level_db(audio: np.ndarray, sample_rate: int) -> tuple[np.ndarray, float]:
    """(n,) audio -> (frames,) level in dB of the pre-emphasised signal every SNAP_HOP_MS.

    Pre-emphasis weakens what sounds through closed lips (the voice bar of a B, the murmur of
    an M), so a closure shows as a drop for every closed phone. Frame ``i`` is centred on
    ``i * hop``; the second value is the hop in seconds.
    """
    x = np.asarray(audio, np.float64)
    # The features' coefficient; any near 1 would do, as only changes of level are compared.
    k = FeatureConfig().preemphasis
    x = np.concatenate([x[:1], x[1:] - k * x[:-1]]) if len(x) else x
    hop = max(1, int(round(sample_rate * SNAP_HOP_MS / 1000)))
    half = max(1, int(round(sample_rate * SNAP_WINDOW_MS / 2000)))
    c = np.concatenate([[0.0], np.cumsum(x * x)])
    centres = np.arange(0, len(x), hop)
    lo, hi = np.clip(centres - half, 0, len(x)), np.clip(centres + half, 0, len(x))
    power = (c[hi] - c[lo]) / np.maximum(hi - lo, 1)
    return 10 * np.log10(power + 1e-10), hop / sample_rate


def snap_closures(audio: np.ndarray, phones: list[Phone], sample_rate: int = 16000,
                  radius_ms: float = 40.0, which: frozenset[str] = CLOSED_PHONES) -> list[Phone]:
    """Phones with each M, B and P's edges moved to where the sound shows the lips close and open.

    An edge moves to the steepest 10 ms fall (start) or rise (end) of the pre-emphasised level
    within ``radius_ms`` of it, when that change is at least SNAP_MIN_JUMP_DB; the neighbour
    takes up the difference, so the phones stay contiguous (``which``: the phones to move,
    STOP_PHONES for every closure of the tract). An edge against silence stays:
    the mouth is at rest there either way. No phone is left shorter than SNAP_MIN_PHONE_MS.
    """
    out = [list(p) for p in phones]
    if not out or radius_ms <= 0:
        return [tuple(p) for p in out]
    level, hop_s = _emphasised_level_db(audio, sample_rate)
    half = max(1, int(round(SNAP_WINDOW_MS / 2 / SNAP_HOP_MS)))
    # change[i]: level after frame i minus level before it, 10 ms apart.
    change = np.full(len(level), 0.0)
    if len(level) > 2 * half:
        change[half:-half] = level[2 * half:] - level[:-2 * half]
    keep = SNAP_MIN_PHONE_MS / 1000.0
    radius = radius_ms / 1000.0

    def steepest(lo_s: float, hi_s: float, sign: float) -> float | None:
        i0, i1 = int(np.ceil(lo_s / hop_s)), int(np.floor(hi_s / hop_s))
        i0, i1 = max(i0, half), min(i1, len(level) - half - 1)
        if i1 < i0:
            return None
        seg = sign * change[i0:i1 + 1]
        j = int(np.argmax(seg))
        return (i0 + j) * hop_s if seg[j] >= SNAP_MIN_JUMP_DB else None

    def silent(k: int) -> bool:
        return split_phone(out[k][2])[0] in SILENCE

    for k, (_, _, p) in enumerate(out):
        if split_phone(p)[0] not in which:
            continue
        if k > 0 and not silent(k - 1):
            lo = max(out[k][0] - radius, out[k - 1][0] + keep)
            hi = min(out[k][0] + radius, out[k][1] - keep)
            t = steepest(lo, hi, -1.0)
            if t is not None:
                out[k][0] = out[k - 1][1] = t
        if k + 1 < len(out) and not silent(k + 1):
            lo = max(out[k][1] - radius, out[k][0] + keep)
            hi = min(out[k][1] + radius, out[k + 1][1] - keep)
            t = steepest(lo, hi, +1.0)
            if t is not None:
                out[k][1] = out[k + 1][0] = t
    return [tuple(p) for p in out]
