"""Mouth sets and the phone -> mouth tables of ``shared/docs/visemes.md``.

The model does not predict the 12 canonical visemes directly. Canonical and Rhubarb sets cut
phones differently (EH is canonical Ee but Rhubarb C; ER is canonical R but Rhubarb E; UH is
canonical Uh but Rhubarb F), so a Rhubarb track is not a function of a canonical one. The model
predicts the 17 *joint* classes, the distinct (canonical, Rhubarb) pairs the tables produce;
each mouth set's probabilities are sums over joint classes, so both sets come from one model.
Preston Blair's set is a function of the canonical one.

Times in this module are seconds (the unit of the phone files), frames are integers.
"""
from __future__ import annotations

import re
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

CANONICAL: tuple[str, ...] = ("Neutral", "Ah", "D", "Ee", "F", "L", "M", "Oh", "R", "S", "Uh", "W-Oo")
RHUBARB: tuple[str, ...] = ("X", "A", "B", "C", "D", "E", "F", "G", "H")
PRESTON_BLAIR: tuple[str, ...] = ("rest", "MBP", "FV", "L", "WQ", "O", "U", "E", "AI", "etc")

MOUTH_SETS: dict[str, tuple[str, ...]] = {
    "canonical": CANONICAL,
    "rhubarb": RHUBARB,
    "preston-blair": PRESTON_BLAIR,
}
REST = {"canonical": "Neutral", "rhubarb": "X", "preston-blair": "rest"}
CLOSED = {"canonical": "M", "rhubarb": "A", "preston-blair": "MBP"}

# The joint classes the model predicts: (canonical, Rhubarb) pairs, in the model's output order.
JOINT: tuple[tuple[str, str], ...] = (
    ("Neutral", "X"), ("M", "A"), ("F", "G"), ("L", "H"),
    ("D", "B"), ("S", "B"), ("R", "B"), ("R", "E"),
    ("Uh", "B"), ("Uh", "F"), ("Uh", "C"),
    ("Ah", "C"), ("Ah", "D"),
    ("Ee", "B"), ("Ee", "C"),
    ("Oh", "E"), ("W-Oo", "F"),
)
JOINT_NAMES: tuple[str, ...] = tuple(f"{c}/{r}" for c, r in JOINT)
N_JOINT = len(JOINT)

_CANON_TO_PB = {"Neutral": "rest", "M": "MBP", "F": "FV", "L": "L", "W-Oo": "WQ", "Oh": "O",
                "Uh": "U", "Ee": "E", "Ah": "AI", "D": "etc", "S": "etc", "R": "etc"}


def _joint_index(canonical: str, rhubarb: str) -> int:
    return JOINT.index((canonical, rhubarb))


def joint_to_set_matrix(mouth_set: str) -> np.ndarray:
    """(N_JOINT, len(set)) 0/1 matrix: joint probabilities @ matrix = the set's probabilities."""
    names = MOUTH_SETS[mouth_set]
    m = np.zeros((N_JOINT, len(names)), dtype=np.float32)
    for j, (c, r) in enumerate(JOINT):
        name = {"canonical": c, "rhubarb": r, "preston-blair": _CANON_TO_PB[c]}[mouth_set]
        m[j, names.index(name)] = 1.0
    return m


def canonical_to(mouth_set: str, canonical: str) -> str:
    """The usual shape of another set for a canonical viseme (for art fallback and display).

    Exact for Preston Blair; for Rhubarb it is the shape most of the viseme's phones take,
    since the sets cut phones differently (see the module docstring).
    """
    if mouth_set == "canonical":
        return canonical
    if mouth_set == "preston-blair":
        return _CANON_TO_PB[canonical]
    return {"Neutral": "X", "M": "A", "F": "G", "L": "H", "D": "B", "S": "B", "R": "B",
            "Uh": "C", "Ee": "B", "Ah": "D", "Oh": "E", "W-Oo": "F"}[canonical]


# --- phones -------------------------------------------------------------------------------

SILENCE = frozenset({"SIL", "SP", "PAU", "SPN", "<SIL>", "", "H#", "_", "<S>", "</S>",
                     "SILENCE", "BRTH", "NSN", "SSIL"})
# Non-CMU symbols some aligners and synthesizers emit, folded onto their CMU equivalent.
ALIASES = {"DX": "D", "AXR": "ER", "IX": "IH", "UX": "UW", "EL": "L", "EM": "M", "EN": "N",
           "ENG": "NG", "NX": "N", "HV": "HH", "Q": "T"}
# visemes.md: stressed AH shorter than this is the neutral Uh, not the wide-open Ah.
AH_MIN_STRESSED_S = 0.070
# visemes.md: a diphthong's first mouth takes this share of its time.
DIPHTHONG_SPLIT = 0.6

_J = _joint_index
_PHONE_JOINT: dict[str, tuple[int, ...]] = {}
for _pair, _phones in [
    (("M", "A"), "M B P"), (("F", "G"), "F V"), (("L", "H"), "L"),
    (("D", "B"), "T D N NG K G TH DH"), (("S", "B"), "S Z SH ZH CH JH"),
    (("R", "B"), "R"), (("R", "E"), "ER"),
    (("Uh", "B"), "HH"), (("Uh", "F"), "UH"), (("Uh", "C"), "AX"),
    (("Ee", "B"), "IY IH Y"), (("Ee", "C"), "EH"),
    (("Ah", "D"), "AA"), (("Ah", "C"), "AE"),
    (("Oh", "E"), "AO"), (("W-Oo", "F"), "W UW"),
]:
    for _p in _phones.split():
        _PHONE_JOINT[_p] = (_J(*_pair),)
_PHONE_JOINT.update({
    "AY": (_J("Ah", "D"), _J("Ee", "B")),
    "AW": (_J("Ah", "D"), _J("W-Oo", "F")),
    "OY": (_J("Oh", "E"), _J("Ee", "B")),
    "OW": (_J("Oh", "E"), _J("W-Oo", "F")),
    "EY": (_J("Ee", "C"), _J("Ee", "B")),
})
KNOWN_PHONES = frozenset(_PHONE_JOINT) | {"AH"}
# Phones the mouth is closed for (canonical M, Rhubarb A): read from the table above.
CLOSED_PHONES = frozenset(p for p, j in _PHONE_JOINT.items() if j == (_J("M", "A"),))
_STRESS = re.compile(r"^([A-Z<>/#_]+?)([0-2])?$")


def split_phone(label: str) -> tuple[str, int | None]:
    """'AH1' -> ('AH', 1); 'ax' -> ('AX', None); aliases folded ('dx' -> 'D')."""
    p = label.strip().upper()
    m = _STRESS.match(p)
    if not m:
        return p, None
    base = ALIASES.get(m.group(1), m.group(1))
    return base, (int(m.group(2)) if m.group(2) is not None else None)


def phone_joint(label: str, dur_s: float) -> tuple[int, ...]:
    """Joint class(es) of one phone: one, or two for a diphthong (split 60/40)."""
    base, stress = split_phone(label)
    if base in SILENCE:
        return (0,)
    if base == "AH":
        # Without a stress digit (flite, pocketsphinx) only the duration rule can decide.
        stressed = stress is None or stress > 0
        return (_J("Ah", "C"),) if stressed and dur_s >= AH_MIN_STRESSED_S - 1e-6 else (_J("Uh", "C"),)
    try:
        return _PHONE_JOINT[base]
    except KeyError:
        raise ValueError(f"phone {label!r} is not in the tables of visemes.md") from None


Phone = tuple[float, float, str]


def joint_segments(phones: Iterable[Phone]) -> list[tuple[float, float, int]]:
    """[(start_s, end_s, phone)] -> [(start_s, end_s, joint class)], diphthongs split."""
    out = []
    for s, e, p in phones:
        if e <= s:
            continue
        js = phone_joint(p, e - s)
        if len(js) == 1:
            out.append((s, e, js[0]))
        else:
            mid = s + DIPHTHONG_SPLIT * (e - s)
            out.append((s, mid, js[0]))
            out.append((mid, e, js[1]))
    return out


def sample_segments(segments: Sequence[tuple[float, float, int]], times_s: np.ndarray) -> np.ndarray:
    """Joint class at each time; times in gaps or outside every segment are rest (class 0)."""
    out = np.zeros(len(times_s), dtype=np.int64)
    if not segments:
        return out
    segs = sorted(segments)
    starts = np.array([s for s, _, _ in segs])
    ends = np.array([e for _, e, _ in segs])
    vals = np.array([v for _, _, v in segs], dtype=np.int64)
    i = np.searchsorted(starts, times_s, side="right") - 1
    ok = i >= 0
    ok[ok] &= times_s[ok] < ends[i[ok]]
    out[ok] = vals[i[ok]]
    return out


def n_output_frames(duration_ms: float, fps: int) -> int:
    """Frames whose centre (k + 0.5) / fps lies inside the audio."""
    return max(0, int(np.ceil(duration_ms * fps / 1000.0 - 0.5 - 1e-9)))


def frame_centres_s(n: int, fps: int) -> np.ndarray:
    return (np.arange(n) + 0.5) / fps


def joint_to_names(joint: np.ndarray, mouth_set: str) -> list[str]:
    names = MOUTH_SETS[mouth_set]
    col = joint_to_set_matrix(mouth_set).argmax(axis=1)
    return [names[col[j]] for j in joint]


def read_phones(path: str | Path) -> list[Phone]:
    """Read ``start<TAB>end<TAB>phone`` (seconds); blank and '#' lines are skipped."""
    out = []
    for line in Path(path).read_text().splitlines():
        if not line.strip() or line.startswith("#"):
            continue
        parts = line.split("\t") if "\t" in line else line.split()
        out.append((float(parts[0]), float(parts[1]), parts[2].strip()))
    return out


def write_phones(path: str | Path, phones: Iterable[Phone]) -> None:
    Path(path).write_text("".join(f"{s:.3f}\t{e:.3f}\t{p}\n" for s, e, p in phones))
