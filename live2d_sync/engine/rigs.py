"""From visemes to the parameters the avatars people already run read: Live2D's mouth, vowel
blendshapes (VRM, Live2D vowel rigs), Meta's 15 OVR visemes and ARKit's mouth blendshapes.

Each output frame's 12 canonical probabilities and its intensity become a rig's values in two
steps. :func:`frame_targets` is the static mapping: the expected value, under the frame's
probabilities, of per-viseme target values (one table per rig, below), with the opening channels
scaled by loudness. :class:`RigFollower` then moves each value toward its target one frame at a
time, causally (no lookahead, no added latency): a one-pole filter with an attack, a release and
a fast closing time constant, so shapes blend instead of switching and a closure as short as one
or two frames still shuts the mouth. :func:`rig_track` is the follower run over a whole track.

docs/rigs.md is the documented copy of every table and constant here (and its pictures are made
from this module by docs/img/make_rig_plots.py).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .visemes import CANONICAL

RIGS = ("live2d", "vowels", "ovr", "arkit")

# ----- the tables: viseme -> target values at full loudness (docs/rigs.md has the same) -----

_LIVE2D_NAMES = ["ParamMouthOpenY", "ParamMouthForm"]
# (open, form): open 0..1, form -1 (pucker) .. +1 (smile). Openings are a cartoon's, wider than
# a real mouth's, so that ordinary speech (soft probabilities, mean ~0.4) reads as talking.
_LIVE2D = {
    "Neutral": (0.00, 0.0),
    "Ah": (1.00, 0.0),
    "D": (0.45, 0.2),
    "Ee": (0.50, 0.9),
    "F": (0.10, 0.3),
    "L": (0.60, 0.1),
    "M": (0.00, 0.0),
    "Oh": (0.80, -0.7),
    "R": (0.45, -0.4),
    "S": (0.30, 0.8),
    "Uh": (0.70, 0.0),
    "W-Oo": (0.35, -1.0),
}

_VOWEL_NAMES = ["A", "I", "U", "E", "O"]
_VOWELS = {
    "Neutral": (0.0, 0.0, 0.0, 0.0, 0.0),
    "Ah": (1.0, 0.0, 0.0, 0.0, 0.0),
    "D": (0.1, 0.2, 0.0, 0.15, 0.0),
    "Ee": (0.0, 0.7, 0.0, 0.4, 0.0),
    "F": (0.0, 0.1, 0.0, 0.0, 0.0),
    "L": (0.3, 0.0, 0.0, 0.3, 0.0),
    "M": (0.0, 0.0, 0.0, 0.0, 0.0),
    "Oh": (0.0, 0.0, 0.0, 0.0, 1.0),
    "R": (0.0, 0.0, 0.3, 0.0, 0.3),
    "S": (0.0, 0.4, 0.0, 0.0, 0.0),
    "Uh": (0.35, 0.0, 0.0, 0.25, 0.0),
    "W-Oo": (0.0, 0.0, 1.0, 0.0, 0.0),
}
VOWEL_STYLES = {
    "canonical": _VOWEL_NAMES,
    "vrm0": ["A", "I", "U", "E", "O"],
    "vrm1": ["aa", "ih", "ou", "ee", "oh"],
    "live2d": ["ParamA", "ParamI", "ParamU", "ParamE", "ParamO"],
}

_OVR_NAMES = ["sil", "PP", "FF", "TH", "DD", "kk", "CH", "SS", "nn", "RR", "aa", "E", "I", "O", "U"]
# Only the non-silence weights: sil is what is left (1 - the others), so a frame's weights sum to 1.
_OVR = {
    "Neutral": {},
    "Ah": {"aa": 1.0},
    "D": {"DD": 0.5, "kk": 0.2, "TH": 0.15, "nn": 0.15},
    "Ee": {"I": 0.6, "E": 0.4},
    "F": {"FF": 1.0},
    "L": {"nn": 1.0},  # OVR's nn is "n, l"
    "M": {"PP": 1.0},
    "Oh": {"O": 1.0},
    "R": {"RR": 1.0},
    "S": {"SS": 0.7, "CH": 0.3},
    "Uh": {"aa": 0.4, "E": 0.4, "U": 0.2},
    "W-Oo": {"U": 1.0},
}

_ARKIT_NAMES = ["jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthSmileLeft", "mouthSmileRight",
                "mouthStretchLeft", "mouthStretchRight", "mouthPressLeft", "mouthPressRight", "mouthRollLower",
                "mouthRollUpper", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
                "mouthUpperUpRight"]
# Left/right pairs are given once (without the side) and written to both.
_ARKIT = {
    "Neutral": {},
    "Ah": {"jawOpen": 0.7, "mouthLowerDown": 0.4, "mouthUpperUp": 0.2, "mouthStretch": 0.1},
    "D": {"jawOpen": 0.15, "mouthLowerDown": 0.1, "mouthStretch": 0.1},
    "Ee": {"jawOpen": 0.15, "mouthSmile": 0.5, "mouthStretch": 0.4, "mouthLowerDown": 0.2, "mouthUpperUp": 0.2},
    "F": {"jawOpen": 0.03, "mouthRollLower": 0.7, "mouthUpperUp": 0.25, "mouthClose": 0.1},
    "L": {"jawOpen": 0.35, "mouthLowerDown": 0.2, "mouthUpperUp": 0.1},
    "M": {"mouthClose": 0.8, "mouthPress": 0.5, "mouthRollLower": 0.15, "mouthRollUpper": 0.15},
    "Oh": {"jawOpen": 0.5, "mouthFunnel": 0.6, "mouthPucker": 0.3},
    "R": {"jawOpen": 0.15, "mouthFunnel": 0.3, "mouthPucker": 0.3},
    "S": {"jawOpen": 0.04, "mouthSmile": 0.3, "mouthStretch": 0.5, "mouthLowerDown": 0.3, "mouthUpperUp": 0.3},
    "Uh": {"jawOpen": 0.35, "mouthLowerDown": 0.2, "mouthUpperUp": 0.1},
    "W-Oo": {"jawOpen": 0.1, "mouthPucker": 0.9, "mouthFunnel": 0.4},
}

# Channels that open the mouth: scaled by loudness (the others are shapes, kept at any level).
_OPENING = {
    "live2d": {"ParamMouthOpenY"},
    "vowels": set(_VOWEL_NAMES),
    "ovr": set(_OVR_NAMES) - {"sil", "PP", "FF"},
    "arkit": {"jawOpen", "mouthFunnel", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
              "mouthUpperUpRight"},
}

# The canonical range of each channel (configs map it onto the avatar's own range).
_FORM_RANGE = (-1.0, 1.0)
_UNIT_RANGE = (0.0, 1.0)

# ----- the envelope -----
# Moving away from rest (opening, rounding, spreading): 30 ms, under a frame at 24 fps, so an
# onset shows in its own frame at three quarters of its size and a frame later in full.
ATTACK_MS = 30.0
# Moving back toward rest: 70 ms, a jaw coming to rest over two or three frames at 24 fps
# instead of snapping shut at every gap between two vowels.
RELEASE_MS = 70.0
# Moving toward the closed mouth while the frame is a closure (M, half of F): 10 ms, so a
# 1-frame M at 24 fps already reads shut (1.5 % of the opening left) and one at 60 fps within
# 2 frames. Lips close in about that: a bilabial closure is the fastest gesture of speech.
CLOSE_MS = 10.0
# How much loudness scales the opening channels: scale = 1 - LOUDNESS * (1 - intensity), so a
# whisper (intensity 0) still opens 30 % of the way and a shout (1) fully.
LOUDNESS = 0.7
# A frame's closure weight: p(M) plus this share of p(F) (lower lip under the teeth: half shut).
F_CLOSURE = 0.5


def vowel_names(style: str) -> list[str]:
    """The five vowel channels' names in a naming style: "vrm0" (A I U E O), "vrm1" (aa ih ou ee
    oh), "live2d" (ParamA ... ParamO) or "canonical" (the rig's own, A I U E O)."""
    try:
        return list(VOWEL_STYLES[style])
    except KeyError:
        raise ValueError(f"unknown vowel naming style {style!r} (choose one of {', '.join(VOWEL_STYLES)})") from None


def _check_rig(rig: str) -> str:
    if rig not in RIGS:
        raise ValueError(f"unknown rig {rig!r} (choose one of {', '.join(RIGS)})")
    return rig


def rig_names(rig: str) -> list[str]:
    """A rig's canonical output names, in order."""
    return list({"live2d": _LIVE2D_NAMES, "vowels": _VOWEL_NAMES, "ovr": _OVR_NAMES,
                 "arkit": _ARKIT_NAMES}[_check_rig(rig)])


def canonical_range(rig: str, name: str) -> tuple[float, float]:
    """The range a rig's channel takes before a config maps it onto the avatar's own."""
    return _FORM_RANGE if (rig, name) == ("live2d", "ParamMouthForm") else _UNIT_RANGE


def _sided(row: dict[str, float], names: list[str]) -> list[float]:
    out = []
    for n in names:
        base = n[:-4] if n.endswith("Left") else n[:-5] if n.endswith("Right") else n
        out.append(float(row.get(n, row.get(base, 0.0))))
    return out


def table(rig: str) -> np.ndarray:
    """(12, n_names): each canonical viseme's target values at full loudness (for ovr, sil is
    the rest of the weights)."""
    names = rig_names(rig)
    if rig == "live2d":
        rows = [_LIVE2D[v] for v in CANONICAL]
    elif rig == "vowels":
        rows = [_VOWELS[v] for v in CANONICAL]
    elif rig == "ovr":
        rows = [_sided(_OVR[v], names) for v in CANONICAL]
        for r in rows:
            r[0] = 1.0 - sum(r[1:])
    else:
        rows = [_sided(_ARKIT[v], names) for v in CANONICAL]
    return np.asarray(rows, np.float64)


_TABLES = {r: table(r) for r in RIGS}
_OPEN_MASK = {r: np.array([n in _OPENING[r] for n in rig_names(r)]) for r in RIGS}
_M, _F, _NEUTRAL = CANONICAL.index("M"), CANONICAL.index("F"), CANONICAL.index("Neutral")


def frame_targets(probabilities, intensity, rig: str, loudness: float = LOUDNESS) -> np.ndarray:
    """The static mapping, no smoothing: (12,) probabilities and a float intensity -> (n_names,),
    or (n, 12) and (n,) -> (n, n_names).

    Each value is the expected value of the viseme targets under the probabilities (weights, not
    the argmax); the opening channels are then scaled by ``1 - loudness * (1 - intensity)``.
    For ovr, sil takes what the other weights leave, so the weights sum to 1.
    """
    tab = _TABLES[_check_rig(rig)]
    p = np.asarray(probabilities, np.float64)
    single = p.ndim == 1
    p = p.reshape(-1, len(CANONICAL))
    i = np.clip(np.asarray(intensity, np.float64).reshape(-1), 0.0, 1.0)
    if i.size == 1 and len(p) != 1:
        i = np.full(len(p), i[0])
    # Multiply and sum, not a matrix product: the same sums, in the same order, for one frame
    # and for a block of them, so a live stream's values equal a file's to the last bit.
    out = (p[:, :, None] * tab[None, :, :]).sum(axis=1)
    scale = 1.0 - loudness * (1.0 - i)
    out = np.where(_OPEN_MASK[rig][None, :], out * scale[:, None], out)
    if rig == "ovr":
        out[:, 0] = np.clip(1.0 - out[:, 1:].sum(axis=1), 0.0, 1.0)
    lo = np.array([canonical_range(rig, n)[0] for n in rig_names(rig)])
    hi = np.array([canonical_range(rig, n)[1] for n in rig_names(rig)])
    out = np.clip(out, lo, hi)
    return out[0] if single else out


def closure_weight(probabilities) -> np.ndarray | float:
    """How much a frame is a closure: p(M) + F_CLOSURE * p(F), from (12,) or (n, 12)."""
    p = np.asarray(probabilities, np.float64)
    w = np.clip(p[..., _M] + F_CLOSURE * p[..., _F], 0.0, 1.0)
    return float(w) if p.ndim == 1 else w


# ----- per-avatar overrides -----

class RigConfigError(ValueError):
    """A rig config file that cannot be used; the message names the file and the key."""


@dataclass
class RigConfig:
    """Per-avatar overrides, usually from a small TOML file (:func:`load_rig_config`).

    ``rig`` is "" when the file leaves it to the command. ``names`` maps a canonical channel name
    to the avatar's parameter name; ``names_style`` (vowels only) renames all five at once
    ("vrm0", "vrm1", "live2d"). ``ranges`` maps a channel's canonical range onto (lo, hi), which
    may be inverted. ``gains`` multiply a channel before its range (clipped to the canonical
    range). The time constants and ``loudness`` are as the module's constants.
    """

    rig: str = ""
    names: dict[str, str] = field(default_factory=dict)
    ranges: dict[str, tuple[float, float]] = field(default_factory=dict)
    gains: dict[str, float] = field(default_factory=dict)
    attack_ms: float = ATTACK_MS
    release_ms: float = RELEASE_MS
    close_ms: float = CLOSE_MS
    loudness: float = LOUDNESS
    names_style: str = ""
    source: str = ""

    def check(self, rig: str) -> None:
        """Raise RigConfigError if this config cannot drive ``rig``."""
        where = self.source or "rig config"
        if self.rig and self.rig != rig:
            raise RigConfigError(f"{where}: the config is for rig {self.rig!r}, not {rig!r}")
        known = rig_names(rig)
        for key, d in (("names", self.names), ("ranges", self.ranges), ("gains", self.gains)):
            for k in d:
                if k not in known:
                    raise RigConfigError(f"{where}: [{key}] {k!r} is not a {rig} channel "
                                         f"(the {rig} rig has {', '.join(known)})")
        if self.names_style and rig != "vowels":
            raise RigConfigError(f"{where}: names_style is for the vowels rig, not {rig!r}")

    def output_names(self, rig: str) -> list[str]:
        base = rig_names(rig)
        styled = vowel_names(self.names_style) if self.names_style else base
        return [self.names.get(n, s) for n, s in zip(base, styled)]


_TOP_KEYS = {"rig", "names", "ranges", "gains", "attack_ms", "release_ms", "close_ms", "loudness", "names_style"}


def _number(where: str, key: str, v, lo: float | None = 0.0, hi: float | None = None) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise RigConfigError(f"{where}: {key} must be a number, not {v!r}")
    if (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f"from {lo:g}" + (f" to {hi:g}" if hi is not None else " up")
        raise RigConfigError(f"{where}: {key} = {v!r} is out of range ({rng})")
    return float(v)


def rig_config_from_dict(data: dict, source: str = "rig config") -> RigConfig:
    """A RigConfig from the parsed TOML's table; errors name ``source`` and the bad key."""
    where = source
    for k in data:
        if k not in _TOP_KEYS:
            raise RigConfigError(f"{where}: unknown key {k!r} (known: {', '.join(sorted(_TOP_KEYS))})")
    cfg = RigConfig(source=source)
    rig = data.get("rig", "")
    if rig != "" and rig not in RIGS:
        raise RigConfigError(f"{where}: rig = {rig!r} is not a rig (choose one of {', '.join(RIGS)})")
    cfg.rig = rig
    known = set(rig_names(rig)) if rig else {n for r in RIGS for n in rig_names(r)}
    for key in ("names", "ranges", "gains"):
        d = data.get(key, {})
        if not isinstance(d, dict):
            raise RigConfigError(f"{where}: [{key}] must be a table of channel = value")
        for k, v in d.items():
            if k not in known:
                raise RigConfigError(f"{where}: [{key}] {k!r} is not a channel of "
                                     f"{'the ' + rig + ' rig' if rig else 'any rig'} "
                                     f"(known: {', '.join(rig_names(rig) if rig else sorted(known))})")
            if key == "names":
                if not isinstance(v, str) or not v:
                    raise RigConfigError(f"{where}: names.{k} must be a non-empty string, not {v!r}")
                cfg.names[k] = v
            elif key == "ranges":
                if (not isinstance(v, list) or len(v) != 2):
                    raise RigConfigError(f"{where}: ranges.{k} must be [lo, hi], not {v!r}")
                lo = _number(where, f"ranges.{k}", v[0], None)
                hi = _number(where, f"ranges.{k}", v[1], None)
                if lo == hi:
                    raise RigConfigError(f"{where}: ranges.{k} = {v!r} is empty (lo equals hi)")
                cfg.ranges[k] = (lo, hi)
            else:
                cfg.gains[k] = _number(where, f"gains.{k}", v, 0.0, 100.0)
    for key in ("attack_ms", "release_ms", "close_ms"):
        if key in data:
            setattr(cfg, key, _number(where, key, data[key], 0.0, 10000.0))
    if "loudness" in data:
        cfg.loudness = _number(where, "loudness", data["loudness"], 0.0, 1.0)
    if "names_style" in data:
        style = data["names_style"]
        if style not in VOWEL_STYLES:
            raise RigConfigError(f"{where}: names_style = {style!r} is not one of {', '.join(VOWEL_STYLES)}")
        if rig and rig != "vowels":
            raise RigConfigError(f"{where}: names_style is for the vowels rig, not {rig!r}")
        cfg.names_style = style
    return cfg


def load_rig_config(path: str | Path) -> RigConfig:
    """A RigConfig from a TOML file (format: docs/rigs.md). Raises RigConfigError, a ValueError,
    whose message begins with the file's name and names the bad key."""
    import tomllib

    path = Path(path)
    try:
        text = path.read_bytes()
    except OSError as e:
        raise RigConfigError(f"{path}: cannot read the rig config ({e.strerror or e})") from None
    try:
        data = tomllib.loads(text.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise RigConfigError(f"{path}: not valid TOML ({e})") from None
    return rig_config_from_dict(data, str(path))


# ----- the follower -----

def _alpha(ms: float, fps: int) -> float:
    """One-pole coefficient of a time constant: the share of the way to the target covered in
    one frame."""
    return 1.0 if ms <= 0 else 1.0 - math.exp(-1000.0 / (fps * ms))


class RigFollower:
    """A rig's values, one output frame at a time: causal, so a frame's values depend only on
    it and the frames before it, and a live stream adds no latency.

    Each channel moves toward this frame's target (:func:`frame_targets`) by a one-pole step:
    ``y += a * (x - y)`` with ``a`` from the attack time constant when the move is away from rest
    (the Neutral row), the release one when it is back toward rest, and, when the move is toward
    the closed mouth (the M row), at least ``closure * a_close``; on the lip channels (those
    where the M row differs from rest: PP, mouthClose, mouthPress, ...), a move away from the
    closed mouth takes at least ``(1 - closure) * a_close``, so the lips part as fast as they
    shut. Then gains (clipped to the canonical range) and the config's ranges.
    """

    def __init__(self, rig: str, fps: int, config: RigConfig | None = None):
        self.rig = _check_rig(rig)
        if fps <= 0:
            raise ValueError(f"fps must be positive, not {fps!r}")
        self.fps = int(fps)
        self.config = config or RigConfig()
        self.config.check(rig)
        cfg = self.config
        self.names: list[str] = cfg.output_names(rig)
        base = rig_names(rig)
        self._loudness = cfg.loudness
        self._a_attack = _alpha(cfg.attack_ms, self.fps)
        self._a_release = _alpha(cfg.release_ms, self.fps)
        self._a_close = _alpha(cfg.close_ms, self.fps)
        self._rest = frame_targets(np.eye(len(CANONICAL))[_NEUTRAL], 1.0, rig)
        self._closed = frame_targets(np.eye(len(CANONICAL))[_M], 1.0, rig)
        self._closed_at_level = frame_targets(np.eye(len(CANONICAL))[_M], 1.0, rig, self._loudness)
        self._lip = self._closed != self._rest  # the lip channels: PP, sil, mouthClose, mouthPress...
        self._lo = np.array([canonical_range(rig, n)[0] for n in base])
        self._hi = np.array([canonical_range(rig, n)[1] for n in base])
        self._gain = np.array([cfg.gains.get(n, 1.0) for n in base])
        out_lo = np.array([cfg.ranges.get(n, canonical_range(rig, n))[0] for n in base])
        out_hi = np.array([cfg.ranges.get(n, canonical_range(rig, n))[1] for n in base])
        self._mul = (out_hi - out_lo) / (self._hi - self._lo)
        self._add = out_lo - self._lo * self._mul
        self._identity = not cfg.ranges and not cfg.gains
        self.reset()

    def reset(self) -> None:
        """Back to the rest pose, as at a new stream's start."""
        self._y = self._rest.copy()

    def _step(self, x: np.ndarray, closure: float) -> np.ndarray:
        y = self._y
        away = np.abs(x - self._rest) > np.abs(y - self._rest)
        a = np.where(away, self._a_attack, self._a_release)
        closing = np.abs(x - self._closed) < np.abs(y - self._closed)
        a = np.where(closing, np.maximum(a, closure * self._a_close), a)
        # The lips part as fast as they close (a plosive's release), though the jaw opens at
        # the attack's pace: channels that only a closure sets leave it at the closing speed.
        parting = self._lip & (np.abs(x - self._closed) > np.abs(y - self._closed))
        a = np.where(parting, np.maximum(a, (1.0 - closure) * self._a_close), a)
        y = y + a * (x - y)
        self._y = y
        if self._identity:
            return y.copy()
        v = np.clip(y * self._gain, self._lo, self._hi)
        return v * self._mul + self._add

    def push(self, probabilities, intensity, closed: bool = False) -> np.ndarray:
        """This frame's values, (n_names,), in the avatar's names and ranges.

        ``closed``: the engine showed this frame as the closed mouth (its canonical viseme is
        M), so the rig shuts too, as the sprite does, however soft the probabilities were.
        """
        p = np.asarray(probabilities, np.float64).reshape(1, len(CANONICAL))
        if closed:
            return self._step(self._closed_at_level, 1.0)
        x = frame_targets(p, np.asarray([intensity], np.float64).reshape(1), self.rig, self._loudness)[0]
        return self._step(x, float(closure_weight(p)[0]))

    def run(self, probabilities: np.ndarray, intensity: np.ndarray, closed: np.ndarray | None = None) -> np.ndarray:
        """Push (n, 12) frames in order: (n, n_names), the same values push gives one by one.
        ``closed``: (n,) bool, the frames the engine showed closed (see :meth:`push`)."""
        p = np.asarray(probabilities, np.float64).reshape(-1, len(CANONICAL))
        i = np.asarray(intensity, np.float64).reshape(-1)
        c = np.zeros(len(p), bool) if closed is None else np.asarray(closed, bool).reshape(-1)
        out = np.empty((len(p), len(self.names)))
        block = 4096
        for a in range(0, len(p), block):
            x = frame_targets(p[a:a + block], i[a:a + block], self.rig, self._loudness)
            w = closure_weight(p[a:a + block])
            for k in range(len(x)):
                out[a + k] = self._step(self._closed_at_level, 1.0) if c[a + k] else self._step(x[k], float(w[k]))
        return out


def rig_track(track, rig: str, config: RigConfig | None = None) -> tuple[list[str], np.ndarray]:
    """A whole track's rig values: (names, (n_frames, n_names)), equal to pushing every frame
    through a fresh :class:`RigFollower` with ``closed`` where the track shows the closed mouth."""
    from .visemes import CLOSED

    f = RigFollower(rig, track.fps, config)
    closed = np.asarray(track.viseme) == track.names.index(CLOSED[track.mouth_set])
    return list(f.names), f.run(track.probabilities, track.intensity, closed)
