"""Transcript-aware offline export: the words said, aligned to what the model heard.

:func:`track_file_with_text` runs the file through the ordinary offline pipeline (so the
plain track, its probabilities and mouth openings, come for free), keeps the model's per-hop
joint probabilities, turns the transcript into the script's viseme sequence
(:mod:`.pronounce`: words -> phones; :mod:`live2d_sync.engine.visemes`: phones -> classes)
and aligns it to those probabilities over the whole file (:mod:`.align`: Viterbi). The
aligned per-hop classes then go through the same hop -> frame conversion and minimum hold as
the plain track, so every format works; every M, B and P of the script the speaker said
shows as a closure (a closure too short to hold a frame centre takes its nearest frame).

A transcript that does not fit the audio (its path's mean log-probability per hop falls too
far under the model's own best per hop) is reported with a :class:`TranscriptMismatch`
warning naming the file, and the plain track is returned. Offline only: the streaming path is
not touched.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..audio import AudioWarning, iter_file_blocks
from ..lipsync import FrameBlock, LipSync, Track, _offline_blocks, _track, checked_blocks
from ..timeline import MinimumHold, TimelineConfig
from ..visemes import CLOSED, MOUTH_SETS, joint_to_set_matrix
from .align import GARBAGE, PHONE, AlignParams, Alignment, build_script, emissions, joint_labels, viterbi
from .pronounce import pronounce, words_of

__all__ = ["track_file_with_text", "align_file", "TextResult", "TranscriptMismatch", "AlignParams", "MISMATCH_MARGIN",
           "pronounce", "words_of", "text_for", "build_script_for"]

# A path whose emissions fall on average more than this (natural log per hop) under the
# model's best class per hop is not the transcript of this audio. Picked on synthetic speech
# (benchmarks/transcript_mismatch.py on data/heldout_text, docs/transcript.md): with closures of
# at least CLOSURE_MIN_HOPS, right transcripts from -0.64 to -0.11 (median -0.29), another
# sentence's from -1.37 to -0.58 (median -0.94); under the lowest right one with room for real
# recordings, whose margins run lower (the test's LJ001-0002 reads -0.65), so a right
# transcript is kept.
MISMATCH_MARGIN = -0.70

# A frame shows a closure that covers at least this share of its time (a third: 14 ms at 24 fps),
# not only one whose centre it holds: the aligned closure's edges are a frame or so uncertain,
# and a 40-80 ms closure sampled at frame centres alone is often shown short or not at all.
# Picked on synthetic speech (docs/transcript.md), not on real_dev.
CLOSURE_COVER = 1 / 3
# A B or P after a pause closes the lips this long before its burst (a stop's closure, 50-100
# ms; its silence is heard as the pause): see stop_closure_phase. Picked on synthetic speech.
STOP_CLOSURE_MS = 60.0


class TranscriptMismatch(AudioWarning):
    """The transcript does not match the audio; the plain model's track was used. An
    :class:`~live2d_sync.engine.audio.AudioWarning`, so the CLI and folder exports report it
    as they report the others: one line naming the file."""


@dataclass
class TextResult:
    track: Track
    used_text: bool                 # False: fell back to the plain model
    alignment: Alignment | None
    words: int
    message: str = ""


def build_script_for(result: TextResult):
    """The state chain a result's alignment ran over (for inspection and tests)."""
    return result.alignment.script


def text_for(audio: str | Path) -> Path | None:
    """The transcript beside an audio file (``speech.wav`` -> ``speech.txt``), if there is one."""
    p = Path(audio).with_suffix(".txt")
    return p if p.is_file() else None


class _Recording(LipSync):
    """The offline pipeline, keeping what the alignment needs: every model step's output and
    every hop's silence."""

    def reset(self) -> None:
        super().reset()
        self.rec_steps: list[np.ndarray] = []
        self.rec_silent: list[np.ndarray] = []

    def _read_level(self, feats):
        out, silent = super()._read_level(feats)
        self.rec_silent.append(silent)
        return out, silent

    def _piece_probs(self, pieces):
        out = super()._piece_probs(pieces)
        self.rec_steps.extend(out)
        return out


def _hop_probs(ls: _Recording) -> tuple[np.ndarray, np.ndarray]:
    """(n_hops, N_JOINT) model probabilities and (n_hops,) silence of the final hops."""
    n, d = ls._hops_final, ls.model.info.delay_hops
    steps = np.concatenate(ls.rec_steps) if ls.rec_steps else np.zeros((0, len(ls.model.info.classes)), np.float32)
    probs = steps[d:d + n]
    silent = np.concatenate(ls.rec_silent)[:n] if ls.rec_silent else np.zeros(0, bool)
    if len(probs) < n:  # cannot happen with the flush's padding; kept safe
        probs = np.concatenate([probs, np.zeros((n - len(probs), probs.shape[1]), probs.dtype)])
        probs[len(probs):, 0] = 1.0
    return probs, silent


def stop_closure_phase(joint: np.ndarray, al: Alignment, script, hop_ms: float, ms: float = STOP_CLOSURE_MS
                       ) -> np.ndarray:
    """Per-hop joint classes with the silent closure of a B or P that follows a pause shown
    closed: up to ``ms`` of the pause (silence or garbage hops) just before the stop's
    aligned hops take its class. The lips close before the burst, but that closure sounds
    like the pause, so the path gives it to the pause and the stop keeps only its burst.
    Returns a new array."""
    out = joint.copy()
    st = al.states
    if len(st) < 2:
        return out
    n = int(round(ms / hop_ms))
    gap = script.kind[st] != PHONE
    stop = np.isin(np.asarray(script.phone, dtype=object), ("B", "P"))
    a = np.flatnonzero(gap[:-1] & ~gap[1:]) + 1                # first hop of a phone after a pause
    a = a[stop[st[a]]]
    if not len(a) or n <= 0:
        return out
    for start in a.tolist():
        lo = start
        while lo > 0 and start - lo < n and gap[lo - 1]:
            lo -= 1
        out[lo:start] = script.col[st[start]]
    return out


def closure_frames(is_closed: np.ndarray, hop_ms: float, fps: int, n_frames: int, cover: float = CLOSURE_COVER
                   ) -> np.ndarray:
    """Frames that show a closure of the per-hop (``hop_ms``) mask ``is_closed``, beyond those
    whose centre falls in it: every frame the closure covers for at least ``cover`` of its
    time, and a closure that covers no frame that much takes the frame holding its middle.
    (n,) frame indices, ascending, possibly repeated."""
    edges = np.diff(np.concatenate([[0], is_closed.astype(np.int8), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if not len(starts) or not n_frames:
        return np.zeros(0, np.int64)
    t0, t1 = starts * (hop_ms / 1000.0) * fps, ends * (hop_ms / 1000.0) * fps      # in frames
    k0 = np.floor(t0).astype(np.int64)
    k1 = np.maximum(np.ceil(t1).astype(np.int64) - 1, k0)                        # last frame touched
    span = k1 - k0 + 1
    run = np.repeat(np.arange(len(k0)), span)
    k = k0[run] + np.arange(len(run)) - np.repeat(np.cumsum(span) - span, span)
    overlap = np.minimum(t1[run], k + 1) - np.maximum(t0[run], k)
    shown = overlap >= cover - 1e-9
    # A closure shorter than that (a hop or so) still shows, on the frame holding its middle.
    none = np.ones(len(k0), bool)
    none[run[shown]] = False
    out = np.concatenate([k[shown], np.floor((t0[none] + t1[none]) / 2.0).astype(np.int64)])
    return out[(out >= 0) & (out < n_frames)]


def _aligned_frames(ls: LipSync, plain: Track, probs: np.ndarray, silent: np.ndarray, joint: np.ndarray,
                    cover: float | None = None) -> np.ndarray:
    """Per-hop joint classes (-1: decide as the plain model) -> the track's frame labels."""
    cover = CLOSURE_COVER if cover is None else cover
    to_set = joint_to_set_matrix(ls.mouth_set)
    names = MOUTH_SETS[ls.mouth_set]
    closed = names.index(CLOSED[ls.mouth_set])
    set_of_joint = to_set.argmax(axis=1)
    hop_labels = set_of_joint[np.maximum(joint, 0)]
    free = joint < 0
    if free.any():
        sp = probs[free] @ to_set
        sp[:, closed] *= ls._closed_gain
        lab = sp.argmax(axis=1)
        lab[silent[free]] = 0
        hop_labels[free] = lab
    n_frames = len(plain.viseme)
    n_hops = len(hop_labels)
    if not n_frames or not n_hops:
        return plain.viseme.copy()
    k = np.arange(n_frames)
    fh = np.minimum(ls._hop_of(k).astype(np.int64), n_hops - 1)
    labels = hop_labels[fh]
    labels[closure_frames(hop_labels == closed, ls.features_cfg.hop_ms, ls.fps, n_frames, cover)] = closed
    hold = MinimumHold(ls.timeline, ls.fps)
    return hold.push(labels, labels == closed)


def track_file_with_text(path: str | Path, text: str, fps: int = 24, mouth_set: str = "canonical", model=None,
                         timeline: TimelineConfig = TimelineConfig(), check_silent: bool = True,
                         params: AlignParams = AlignParams(), warn: bool = True) -> TextResult:
    """Track of an audio file whose transcript is known: the script's visemes, in its order,
    aligned to the model's per-hop probabilities (see the module docstring)."""
    rate, blocks = iter_file_blocks(path)
    ls = _Recording(rate, fps, mouth_set, model, timeline)
    plain = _track(ls, FrameBlock.concat(_offline_blocks(ls, checked_blocks(path, blocks, ls, check_silent))), str(path))
    probs, silent = _hop_probs(ls)
    words = pronounce(text)
    if not words:
        msg = f"{path}: the transcript has no words; used the plain model"
        if warn:
            warnings.warn(TranscriptMismatch(msg), stacklevel=2)
        return TextResult(plain, False, None, 0, msg)
    script = build_script(words)
    al = viterbi(emissions(probs, silent, params), script, params)
    al.script = script
    if al.mean_margin < MISMATCH_MARGIN:
        msg = (f"{path}: the transcript does not match the audio (aligned {al.mean_margin:.2f} per hop under the "
               f"model's own best, limit {MISMATCH_MARGIN}); used the plain model")
        if warn:
            warnings.warn(TranscriptMismatch(msg), stacklevel=2)
        return TextResult(plain, False, al, len(words), msg)
    joint = stop_closure_phase(joint_labels(al, script, probs, ls.features_cfg.hop_ms), al, script,
                               ls.features_cfg.hop_ms)
    viseme = _aligned_frames(ls, plain, probs, silent, joint)
    track = Track(plain.fps, plain.mouth_set, plain.duration_ms, viseme, plain.probabilities, plain.intensity,
                  plain.lookahead_ms, plain.model_name, plain.sound_file)
    return TextResult(track, True, al, len(words))


def align_file(path: str | Path, text: str, model=None, params: AlignParams = AlignParams()) -> np.ndarray | None:
    """Per-hop (10 ms) joint classes of an audio file read from its transcript: the script's
    visemes aligned to the model's probabilities, as :func:`track_file_with_text` aligns them
    (what ``live2d-sync adapt`` trains on). Hop ``i`` is the features' hop ``i`` of the file at
    the model's sample rate; -1 where the script decides nothing (garbage: words not in the
    script, noise). None when the transcript has no words or does not fit the audio (the
    :data:`MISMATCH_MARGIN` test)."""
    rate, blocks = iter_file_blocks(path)
    ls = _Recording(rate, 24, "canonical", model, TimelineConfig())
    _track(ls, FrameBlock.concat(_offline_blocks(ls, checked_blocks(path, blocks, ls, False))), str(path))
    probs, silent = _hop_probs(ls)
    words = pronounce(text)
    if not words:
        return None
    script = build_script(words)
    al = viterbi(emissions(probs, silent, params), script, params)
    if al.mean_margin < MISMATCH_MARGIN:
        return None
    # As track_file_with_text labels them: a B or P after a pause takes its silent closure.
    return stop_closure_phase(joint_labels(al, script, probs, ls.features_cfg.hop_ms), al, script,
                              ls.features_cfg.hop_ms)
