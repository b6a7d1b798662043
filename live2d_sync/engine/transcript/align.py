"""Viterbi alignment of a script's viseme sequence to the model's per-hop probabilities.

The script (:class:`Script`) is a left-to-right chain of states: each word's phones (a
diphthong is two states, as in the tables), and between words, and before the first and after
the last, an optional silence state (rest; breath and pauses) and an optional garbage state (a
free state that emits the model's best class at a per-hop penalty: words the speaker adds,
noise, a cough). Per hop a state may stay, advance one state, or jump over optional states
(silence, garbage) to the next word; a gap may also jump over a whole word at a penalty (a
word the speaker left out). A closure (M, B, P) is a run of states that cannot be stayed in
but for the last, so it lasts at least CLOSURE_MIN_HOPS hops. The emission of a phone state is
the log of the model's per-hop probability of its joint class (AH, whose mouth depends on its
stress and length, the sum of its two classes); of silence, that of the rest class, and
certain (log 1) on hops the pipeline measured as silent.

The search runs over the whole file with a band of states that follows the best state, so the
work is (hops x band), numpy over the band per hop: a file of an hour has a few hundred
thousand hops, and the script of a few seconds of speech fits the band many times over. The
band moves per chunk of hops; within a chunk a hop costs four numpy calls over the band (numpy
call overhead, not arithmetic, is what a hop costs), and the chunk's backpointers are read from
its kept candidates in a few calls.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.lib.stride_tricks import as_strided

from ..visemes import JOINT, N_JOINT, split_phone, SILENCE, phone_joint

_AH_C = JOINT.index(("Ah", "C"))
_UH_C = JOINT.index(("Uh", "C"))
_CLOSED = JOINT.index(("M", "A"))
# A closure of the script lasts at least this many hops (50 ms at the model's 10 ms hop): a
# lip closure takes that long, and without it the path may give a closure a hop or two, between
# neighbours that the model hears better. Picked on synthetic speech (docs/transcript.md).
CLOSURE_MIN_HOPS = 5
COL_AH = N_JOINT            # emission columns after the joint classes
COL_SIL = N_JOINT + 1
COL_GARBAGE = N_JOINT + 2
COL_NONE = N_JOINT + 3      # padding states past the script's end: never reached
N_COLS = N_JOINT + 4

PHONE, SIL, GARBAGE = 0, 1, 2
NEG = -np.inf
# Backpointer weights of the candidate rows (3, 2, 1, 0 states back; word skip): see viterbi.
_BP_WEIGHT = np.array([2, 3, 4, 5, 1], np.uint8)[None, :, None]


@dataclass(frozen=True)
class AlignParams:
    """Penalties (natural-log units, per hop or per event). Tuned on synthetic speech with
    exact labels (docs/transcript.md), never on the real recordings scored."""

    prob_floor: float = 1e-4          # a class the model rules out still costs at most log(1e4) per hop
    garbage_hop: float = 2.0          # per hop in a garbage state, under the model's best class
    garbage_enter: float = 4.0        # entering a garbage state
    silence_enter: float = 1.0        # entering an optional pause between words
    word_skip: float = 12.0           # leaving a script word out
    band: int = 384                   # states searched per hop (about 70 words)
    recentre_hops: int = 32           # how often the band moves to follow the best state (hops)


@dataclass
class Script:
    """The state chain of a transcript."""

    words: list[str]
    kind: np.ndarray                  # (S,) PHONE / SIL / GARBAGE
    col: np.ndarray                   # (S,) emission column
    word: np.ndarray                  # (S,) word index (1-based for phones; gaps k after word k)
    stress: np.ndarray                # (S,) AH's stress digit (-1: none), for its mouth
    phone: list[str] = field(default_factory=list)   # (S,) phone label ("" for gaps)
    stay: "np.ndarray | None" = None  # (S,) whether a hop may stay in the state (None: every state)

    @property
    def n_states(self) -> int:
        return len(self.kind)


def build_script(words: list[tuple[str, tuple[str, ...]]], closure_hops: int = CLOSURE_MIN_HOPS) -> Script:
    """[(word, phones)] -> the state chain: gap, word 1, gap, ..., word N, gap (each gap a
    silence then a garbage state). A closure (M, B, P) is ``closure_hops`` states in a row of
    which only the last may be stayed in: it lasts at least that many hops."""
    kind, col, widx, stress, phone, names, stay = [], [], [], [], [], [], []

    def gap(k):
        kind.extend([SIL, GARBAGE]); col.extend([COL_SIL, COL_GARBAGE]); widx.extend([k, k])
        stress.extend([-1, -1]); phone.extend(["", ""]); stay.extend([True, True])

    gap(0)
    for k, (w, phones) in enumerate(words, start=1):
        names.append(w)
        for p in phones:
            base, st = split_phone(p)
            if base in SILENCE:
                continue
            if base == "AH":
                cols = [COL_AH]
            else:
                try:
                    cols = list(phone_joint(p, 1.0))
                except ValueError:      # a symbol outside the tables: let the model decide
                    continue
            for c in cols:
                n = max(1, closure_hops) if c == _CLOSED else 1
                kind.extend([PHONE] * n); col.extend([c] * n); widx.extend([k] * n)
                stress.extend([st if (base == "AH" and st is not None) else (1 if base == "AH" else -1)] * n)
                phone.extend([base] * n); stay.extend([False] * (n - 1) + [True])
        gap(k)
    return Script(names, np.array(kind, np.int8), np.array(col, np.int64), np.array(widx, np.int64),
                  np.array(stress, np.int64), phone, np.array(stay, bool))


def emissions(probs: np.ndarray, silent: np.ndarray, params: AlignParams) -> np.ndarray:
    """(T, N_JOINT) per-hop joint probabilities and (T,) silent hops -> (T, N_COLS) log
    emissions of every column."""
    p = np.maximum(probs.astype(np.float64), params.prob_floor)
    E = np.empty((len(p), N_COLS))
    np.log(p, out=E[:, :N_JOINT])
    E[:, COL_AH] = np.log(p[:, _AH_C] + p[:, _UH_C])
    E[:, COL_SIL] = E[:, 0]
    E[silent, COL_SIL] = 0.0
    E[:, COL_GARBAGE] = E[:, :N_JOINT].max(axis=1) - params.garbage_hop
    E[silent, COL_GARBAGE] = -params.garbage_hop
    E[:, COL_NONE] = NEG
    return E


@dataclass
class Alignment:
    states: np.ndarray                # (T,) state of each hop
    score: float                      # path log-probability (emissions and penalties)
    mean_margin: float                # mean per hop of (path emission - best class's log-prob)
    garbage_share: float              # share of the hops spent in garbage states
    skipped_words: int
    script: "Script | None" = None


def viterbi(E: np.ndarray, script: Script, params: AlignParams = AlignParams()) -> Alignment:
    """Best state path through the script for the (T, N_COLS) log emissions."""
    T, S = len(E), script.n_states
    if T == 0:
        return Alignment(np.zeros(0, np.int64), 0.0, 0.0, 0.0, 0)
    W = max(4, min(params.band, S))
    pad = W + 4
    kind = np.concatenate([script.kind, np.full(pad, PHONE, np.int8)])
    col = np.concatenate([script.col, np.full(pad, COL_NONE)])
    opt = kind != PHONE
    pen_in = np.where(kind == GARBAGE, -params.garbage_enter, np.where(kind == SIL, -params.silence_enter, 0.0))
    pen_in[S:] = NEG
    n = len(kind)
    # A gap's silence can be reached from the garbage state of the gap before (word left out).
    wprev = np.full(n, -1, np.int64)
    sil_idx = np.flatnonzero(script.kind == SIL)
    wprev[sil_idx[1:]] = sil_idx[:-1] + 1
    # Transition weights into each state, one row per predecessor: 3, 2, 1 and 0 states back
    # (skips over optional states; advance; stay), then the gap before (word left out).
    A = np.full((5, n), NEG, np.float32)
    A[0, 3:] = np.where(opt[2:-1] & opt[1:-2], pen_in[3:], NEG)
    A[1, 2:] = np.where(opt[1:-1], pen_in[2:], NEG)
    A[2] = pen_in
    A[3] = 0.0
    if script.stay is not None:
        A[3, :S][~script.stay] = NEG
    A[4] = np.where(wprev >= 0, -params.word_skip, NEG)
    # Ends: the last gap and the last phone free; elsewhere each word still ahead costs a skip.
    n_words = len(script.words)
    remaining = n_words - script.word + (script.kind == PHONE)
    remaining[-3:] = np.where(script.kind[-3:] == PHONE, 0, remaining[-3:])
    end_pen = np.full(n, NEG)
    end_pen[:S] = -params.word_skip * remaining

    K = max(1, params.recentre_hops)
    bp = np.empty((T, W), np.int8)
    origin = np.zeros(T, np.int64)
    # float32: half the memory traffic per hop; a path's score stays far inside its precision
    # relative to the differences that decide it (the search re-bases to the maximum per chunk).
    E32 = E.astype(np.float32)
    # The band is fixed for a chunk of K hops. D[j]: its scores after hop t0 + j - 1, with three
    # unreachable slots in front (so the predecessors 3..0 back are one strided view of the row)
    # and one behind (the source of a word skip that has none). Views are made once, so a hop
    # costs four numpy calls: the four near predecessors, the word skip, their maximum, the
    # emission. The choices (backpointers) are read per chunk from the kept candidates.
    D = np.full((K + 1, W + 4), NEG, np.float32)
    rows = [D[j] for j in range(K + 1)]
    near = [as_strided(D[j], shape=(4, W), strides=(D.itemsize, D.itemsize)) for j in range(K + 1)]
    scores = [D[j, 3:3 + W] for j in range(K + 1)]
    C = np.empty((K, 5, W), np.float32)                  # each hop's candidates, rows as A's
    M = np.empty((K, W), np.float32)                     # each hop's best candidate (before the emission)
    Ech = np.empty((K, W), np.float32)
    EQ = np.empty((K, 5, W), bool)
    WQ = np.empty((K, 5, W), np.uint8)
    hop = [(near[j], rows[j], C[j], C[j, :4], C[j, 4], M[j], Ech[j], scores[j + 1]) for j in range(K)]
    first = min(3, S)
    D[0, 3:3 + first] = E[0, col[:first]] + np.where(np.arange(first) > 0, pen_in[:first], 0.0)
    bp[0] = 0
    base = 0.0
    o = 0

    def window(o):
        src = wprev[o:o + W] - o + 3
        src[src < 3] = W + 3
        return src, A[:4, o:o + W], A[4, o:o + W], col[o:o + W]

    wsrc, a_near, a_skip, colw = window(o)
    t0 = 1
    while t0 < T:
        k = min(K, T - t0)
        np.take(E32[t0:t0 + k], colw, axis=1, out=Ech[:k])
        for j in range(k):
            near_j, row_j, Cj, Cnear, Cskip, Mj, Ej, out_j = hop[j]
            np.add(near_j, a_near, out=Cnear)
            np.add(row_j[wsrc], a_skip, out=Cskip)
            np.maximum.reduce(Cj, axis=0, out=Mj)
            np.add(Mj, Ej, out=out_j)
        # Backpointer: the nearest predecessor that gave the maximum (stay, then advance, ...,
        # then the word skip: np.argmax's order over 0..4 back). Rows weigh 5 - (states back),
        # the word skip 1; 5 - the largest weight among the candidates equal to the maximum.
        np.equal(C[:k], M[:k, None, :], out=EQ[:k])
        np.multiply(EQ[:k], _BP_WEIGHT, out=WQ[:k])
        np.subtract(5, np.maximum.reduce(WQ[:k], axis=1), out=bp[t0:t0 + k], casting="unsafe")
        origin[t0:t0 + k] = o
        t0 += k
        last = scores[k]
        m = int(last.argmax())
        top = float(last[m])
        base += top
        last -= top
        shift = min(m - W // 3, S - W - o) if S > W else 0
        if shift > 0:
            last[:-shift] = last[shift:].copy()
            last[-shift:] = NEG
            o += shift
            wsrc, a_near, a_skip, colw = window(o)
        scores[0][:] = last
    delta = scores[0]
    total = delta + end_pen[o:o + W]
    s_loc = int(total.argmax())
    score = float(total[s_loc]) + base
    s = o + s_loc
    states = np.empty(T, np.int64)
    skipped = int(remaining[s]) if s < S else 0
    for t in range(T - 1, 0, -1):
        states[t] = s
        k = bp[t, s - origin[t]]
        if k == 4:
            s = int(wprev[s])
            skipped += 1
        else:
            s -= int(k)
    states[0] = s
    em = E[np.arange(T), col[states]]
    best = E[:, :N_JOINT].max(axis=1)
    best = np.maximum(best, E[:, COL_SIL])
    kinds = script.kind[states]
    return Alignment(states, score, float(np.mean(em - best)), float(np.mean(kinds == GARBAGE)), skipped)


def joint_labels(al: Alignment, script: Script, probs: np.ndarray, hop_ms: int) -> np.ndarray:
    """(T,) joint class of each hop from the path; garbage hops get -1 (the caller decides
    them as the plain model would). AH takes Ah when stressed and at least 70 ms long, else Uh
    (the rule of visemes.md, with the aligned length)."""
    from ..visemes import AH_MIN_STRESSED_S

    st = al.states
    cols = script.col[st]
    out = np.where(cols < N_JOINT, cols, 0).astype(np.int64)
    out[script.kind[st] == GARBAGE] = -1
    ah = cols == COL_AH
    if ah.any():
        # Runs of one AH state.
        change = np.flatnonzero(np.diff(st)) + 1
        starts = np.concatenate([[0], change])
        ends = np.concatenate([change, [len(st)]])
        for a, b in zip(starts, ends):
            if cols[a] == COL_AH:
                long_enough = (b - a) * hop_ms / 1000.0 >= AH_MIN_STRESSED_S - 1e-6
                out[a:b] = _AH_C if (script.stress[st[a]] > 0 and long_enough) else _UH_C
    return out
