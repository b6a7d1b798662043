"""Characters: layered sprites described by ``character.toml``, and the mouth fallback chain.

A character is a folder holding ``character.toml`` and PNG sprites. Layers are drawn in the
order the file lists them; one of them may be the mouth slot, where the sprite for the current
viseme goes, centred on the mouth anchor. Mouth sprites may be keyed by canonical viseme names,
Rhubarb letters or Preston Blair names; a character with only some shapes still works, because
every request walks the fallback chain of :func:`fallback_chain` (documented in
``docs/characters.md``).

Images are HxWx4 uint8 BGRA with straight (non-premultiplied) alpha, the OpenCV layout.
Coordinates are pixels of the character's canvas, ``(x, y)`` with y down.
"""
from __future__ import annotations

import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable

import numpy as np

from live2d_sync.engine.visemes import CANONICAL, MOUTH_SETS, PRESTON_BLAIR, RHUBARB, canonical_to

NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,64}$")
TOML_NAME = "character.toml"
DEFAULT_CHARACTER = "mochi"
ART_ENV = "LIVE2D_SYNC_ART"
# Larger than any stream overlay needs; beyond this a typo (an extra zero) is likelier than intent.
MAX_CANVAS_PX = 4096
MIN_CANVAS_PX = 16

# Rhubarb's own fallback for art that has only the six basic shapes (A-F).
RHUBARB_FALLBACK = {"G": "A", "H": "C", "X": "A"}
# The canonical viseme a Rhubarb or Preston Blair shape looks most like; used only to find art
# drawn under another set's names, never to convert tracks.
_RHUBARB_TO_CANON = {"X": "Neutral", "A": "M", "B": "S", "C": "Uh", "D": "Ah", "E": "Oh",
                     "F": "W-Oo", "G": "F", "H": "L"}
_PB_TO_CANON = {"rest": "Neutral", "MBP": "M", "FV": "F", "L": "L", "WQ": "W-Oo", "O": "Oh",
                "U": "Uh", "E": "Ee", "AI": "Ah", "etc": "D"}
_SET_ORDER = ("canonical", "rhubarb", "preston-blair")
SET_LABELS = {"canonical": "canonical", "rhubarb": "Rhubarb", "preston-blair": "Preston Blair"}

Key = tuple[str, str]  # (mouth set, name in that set)


class CharacterError(ValueError):
    """A character that cannot be used; the message names the character, file and problem."""


# --- viseme names -------------------------------------------------------------------------

def parse_viseme(name: str, mouth_set: str | None = None) -> Key:
    """'Ah' -> ('canonical', 'Ah'); 'rhubarb:D' -> ('rhubarb', 'D').

    Some names exist in several sets with different meanings (D and F are canonical and Rhubarb,
    E is Rhubarb and Preston Blair), so a bare name is read in ``mouth_set`` when given, else in
    the first set that has it: canonical, then Rhubarb, then Preston Blair. Matching ignores
    case, since PSD layer names and hand-written files are not consistent about it.
    """
    text = str(name).strip()
    sets = _SET_ORDER
    if ":" in text:
        prefix, text = (s.strip() for s in text.split(":", 1))
        mouth_set = _parse_set(prefix)
    if mouth_set is not None:
        sets = (_parse_set(mouth_set),)
    for s in sets:
        for n in MOUTH_SETS[s]:
            if n == text:
                return s, n
        for n in MOUTH_SETS[s]:
            if n.lower() == text.lower():
                return s, n
    where = SET_LABELS[sets[0]] if len(sets) == 1 else "any mouth set"
    raise KeyError(f"unknown viseme {name!r} (not a name in {where}; known: "
                   f"canonical {' '.join(CANONICAL)}; Rhubarb {' '.join(RHUBARB)}; "
                   f"Preston Blair {' '.join(PRESTON_BLAIR)})")


def _parse_set(name: str) -> str:
    s = name.strip().lower().replace("_", "-").replace(" ", "-")
    s = {"pb": "preston-blair", "prestonblair": "preston-blair", "canon": "canonical"}.get(s, s)
    if s not in MOUTH_SETS:
        raise KeyError(f"unknown mouth set {name!r} (known: {', '.join(MOUTH_SETS)})")
    return s


def to_canonical(key: Key) -> str:
    s, n = key
    return n if s == "canonical" else _RHUBARB_TO_CANON[n] if s == "rhubarb" else _PB_TO_CANON[n]


def to_rhubarb(key: Key) -> str:
    s, n = key
    return n if s == "rhubarb" else canonical_to("rhubarb", to_canonical(key))


def fallback_chain(key: Key) -> list[Key]:
    """Every sprite a request may use, best first.

    1. the shape itself; 2. the same shape under the other sets' names (canonical, Rhubarb,
    Preston Blair); 3. Rhubarb's own fallback (G to A, H to C, X to A) and that letter's
    equivalents; 4. the rest mouth, then the closed mouth, in each set's names.
    """
    out: list[Key] = []

    def add(k: Key) -> None:
        if k not in out:
            out.append(k)

    def same_shape(k: Key) -> list[Key]:
        c = to_canonical(k) if k[0] != "canonical" else k[1]
        names = {"canonical": c, "rhubarb": to_rhubarb(k) if k[0] == "rhubarb" else canonical_to("rhubarb", c),
                 "preston-blair": canonical_to("preston-blair", c)}
        return [(s, names[s]) for s in _SET_ORDER]

    add(key)
    for k in same_shape(key):
        add(k)
    letter = to_rhubarb(key)
    while letter in RHUBARB_FALLBACK:
        letter = RHUBARB_FALLBACK[letter]
        add(("rhubarb", letter))
        for k in same_shape(("rhubarb", letter)):
            add(k)
    for rest in (("canonical", "Neutral"), ("rhubarb", "X"), ("preston-blair", "rest"),
                 ("canonical", "M"), ("rhubarb", "A"), ("preston-blair", "MBP")):
        add(rest)
    return out


def key_label(key: Key) -> str:
    return key[1] if key[0] == "canonical" else f"{key[0]}:{key[1]}"


# --- the character ------------------------------------------------------------------------

@dataclass(frozen=True)
class Sprite:
    """One mouth shape: ``image`` is HxWx4 BGRA, centred on the mouth anchor plus ``offset``."""
    key: Key
    label: str          # the key as written in character.toml
    file: Path
    image: np.ndarray = field(repr=False)
    offset: tuple[int, int] = (0, 0)


@dataclass(frozen=True)
class Layer:
    """One layer; ``closed_image`` replaces ``image`` during blinks. A mouth slot has no image."""
    name: str
    is_mouth: bool = False
    file: Path | None = None
    image: np.ndarray | None = field(default=None, repr=False)
    closed_file: Path | None = None
    closed_image: np.ndarray | None = field(default=None, repr=False)
    offset: tuple[int, int] = (0, 0)
    opacity: float = 1.0


@dataclass(frozen=True)
class Blink:
    """Blink timing: one blink per ``interval_ms`` on average, placed within ±``jitter_ms``/2.

    ``double_chance`` is the probability a blink is a quick double blink, which reads as alive.
    """
    interval_ms: float = 4000.0
    jitter_ms: float = 2000.0
    duration_ms: float = 140.0
    double_chance: float = 0.15
    seed: int = 0


@dataclass
class Character:
    name: str
    root: Path
    canvas_size: tuple[int, int]                 # (width, height) of the drawing
    layers: list[Layer]
    mouths: dict[Key, Sprite]
    mouth_anchor: tuple[float, float]
    mouth_scale: float = 1.0
    scale: float = 1.0                           # output size = canvas_size * scale
    blink: Blink = field(default_factory=Blink)
    display_name: str = ""
    description: str = ""
    author: str = ""
    license: str = ""
    warnings: list[str] = field(default_factory=list)
    _resolved: dict = field(default_factory=dict, repr=False)

    @property
    def has_blink(self) -> bool:
        return any(l.closed_image is not None for l in self.layers)

    def resolve(self, viseme: str, mouth_set: str | None = None) -> Sprite:
        """The sprite drawn for ``viseme`` (any set's name), following :func:`fallback_chain`."""
        memo = (viseme, mouth_set)
        hit = self._resolved.get(memo)
        if hit is None:
            try:
                key = parse_viseme(viseme, mouth_set)
            except KeyError as e:
                raise CharacterError(f"character {self.name!r}: {e.args[0]}") from None
            hit = self._resolve_key(key)
            self._resolved[memo] = hit
        return hit

    def _resolve_key(self, key: Key) -> Sprite:
        for k in fallback_chain(key):
            if k in self.mouths:
                return self.mouths[k]
        # Art without even a rest or closed mouth: any shape beats no mouth at all.
        return self.mouths[sorted(self.mouths)[0]]

    def coverage(self, mouth_set: str) -> dict[str, Sprite]:
        """{viseme name in ``mouth_set``: sprite it draws}."""
        return {n: self._resolve_key((mouth_set, n)) for n in MOUTH_SETS[mouth_set]}


# --- search path --------------------------------------------------------------------------

def character_dirs() -> list[Path]:
    """Folders searched for characters by name: the repo's ``art/``, then $LIVE2D_SYNC_ART."""
    dirs = [Path(__file__).resolve().parents[2] / "art"]
    for d in os.environ.get(ART_ENV, "").split(os.pathsep):
        if d.strip():
            dirs.append(Path(d).expanduser())
    return dirs


def _search_path(extra_dirs: Iterable[str | Path]) -> list[Path]:
    return [Path(d).expanduser() for d in extra_dirs] + character_dirs()


def list_characters(extra_dirs: Iterable[str | Path] = ()) -> list[str]:
    names: set[str] = set()
    for d in _search_path(extra_dirs):
        if d.is_dir():
            for sub in d.iterdir():
                if NAME_RE.match(sub.name) and (sub / TOML_NAME).is_file():
                    names.add(sub.name)
    return sorted(names)


def find_character(name_or_path: str | Path, extra_dirs: Iterable[str | Path] = ()) -> Path:
    """The ``character.toml`` a name or path refers to.

    A bare name is only ever joined to a search folder after it matches ``NAME_RE``, so a name
    taken from a URL or a config file cannot reach outside the art folders.
    """
    extra_dirs = list(extra_dirs)
    if isinstance(name_or_path, str) and NAME_RE.match(name_or_path):
        for d in _search_path(extra_dirs):
            toml = d / name_or_path / TOML_NAME
            if toml.is_file():
                return toml
        available = ", ".join(list_characters(extra_dirs)) or "none"
        raise CharacterError(f"unknown character {name_or_path!r} (available: {available})")
    text = str(name_or_path)
    looks_like_path = (isinstance(name_or_path, Path) or "/" in text or os.sep in text
                       or text.endswith(".toml") or text.startswith("."))
    if not looks_like_path:
        raise CharacterError(f"invalid character name {text!r}: use letters, digits, '-' and '_' "
                             f"(at most 64), or a path to a character folder")
    p = Path(text).expanduser()
    if p.is_dir():
        p = p / TOML_NAME
    if not p.is_file():
        raise CharacterError(f"{p}: no such file (a character is a folder with {TOML_NAME})")
    return p


# --- loading and validation ---------------------------------------------------------------

@dataclass
class CheckReport:
    """What :func:`check_character` found; ``character`` is None when there are errors."""
    path: Path | None
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    character: Character | None = None

    @property
    def ok(self) -> bool:
        return not self.errors


def load_character(name_or_path: str | Path, extra_dirs: Iterable[str | Path] = ()) -> Character:
    """Load and validate a character; raises :class:`CharacterError` listing every problem."""
    report = check_character(name_or_path, extra_dirs)
    if report.errors:
        where = report.path if report.path is not None else name_or_path
        raise CharacterError(f"character {str(where)!r} is not usable:\n  "
                             + "\n  ".join(report.errors))
    assert report.character is not None
    return report.character


def check_character(name_or_path: str | Path, extra_dirs: Iterable[str | Path] = ()) -> CheckReport:
    """Validate a character, collecting every problem rather than stopping at the first."""
    try:
        toml = find_character(name_or_path, extra_dirs)
    except CharacterError as e:
        return CheckReport(None, errors=[str(e)])
    return _Loader(toml).run()


class _Loader:
    def __init__(self, toml: Path):
        self.toml = toml
        self.root = toml.parent.resolve()
        self.report = CheckReport(toml)
        self.err = self.report.errors.append
        self.warn = self.report.warnings.append

    def run(self) -> CheckReport:
        try:
            data = tomllib.loads(self.toml.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError) as e:
            self.err(f"{self.toml}: cannot read ({e})")
            return self.report
        except tomllib.TOMLDecodeError as e:
            self.err(f"{self.toml}: not valid TOML ({e})")
            return self.report
        self._unknown(data, {"name", "display_name", "description", "author", "license", "canvas",
                             "mouth", "blink", "layers", "mouths"}, "the top level")
        name = self.root.name
        if not NAME_RE.match(name):
            self.warn(f"folder name {name!r} cannot be used as a character name "
                      f"(letters, digits, '-' and '_'); load it by path")

        canvas = self._table(data, "canvas")
        self._unknown(canvas, {"width", "height", "scale"}, "[canvas]")
        width = self._int(canvas, "width", "[canvas]")
        height = self._int(canvas, "height", "[canvas]")
        for n, v in (("width", width), ("height", height)):
            if v is not None and not MIN_CANVAS_PX <= v <= MAX_CANVAS_PX:
                self.err(f"bad size: [canvas] {n} = {v} (must be {MIN_CANVAS_PX}..{MAX_CANVAS_PX} px)")
        scale = self._float(canvas, "scale", "[canvas]", 1.0, 0.05, 8.0)
        size = (width, height) if width and height else None
        if size and scale and not (MIN_CANVAS_PX <= round(size[0] * scale) <= MAX_CANVAS_PX
                                   and MIN_CANVAS_PX <= round(size[1] * scale) <= MAX_CANVAS_PX):
            self.err(f"bad size: [canvas] scale = {scale} makes the output "
                     f"{round(size[0] * scale)}x{round(size[1] * scale)} px")

        mouth = self._table(data, "mouth")
        self._unknown(mouth, {"anchor", "scale", "names"}, "[mouth]")
        anchor = self._pair(mouth, "anchor", "[mouth]", required=True, cast=float)
        if anchor and size and not (0 <= anchor[0] <= size[0] and 0 <= anchor[1] <= size[1]):
            self.err(f"[mouth] anchor = {list(anchor)} is outside the {size[0]}x{size[1]} canvas")
        mouth_scale = self._float(mouth, "scale", "[mouth]", 1.0, 0.05, 8.0)
        names_mode = mouth.get("names", "auto")
        if names_mode != "auto":
            try:
                names_mode = _parse_set(str(names_mode))
            except KeyError as e:
                self.err(f"[mouth] names: {e.args[0]} (or \"auto\")")
                names_mode = "auto"

        blink = self._blink(self._table(data, "blink"), name)
        layers = self._layers(data.get("layers"), size)
        mouths = self._mouths(self._table(data, "mouths"), names_mode, size, mouth_scale)

        if not self.report.errors:
            self.report.character = Character(
                name=name, root=self.root, canvas_size=size, layers=layers, mouths=mouths,
                mouth_anchor=anchor, mouth_scale=mouth_scale, scale=scale, blink=blink,
                display_name=str(data.get("display_name", data.get("name", name))),
                description=str(data.get("description", "")), author=str(data.get("author", "")),
                license=str(data.get("license", "")), warnings=list(self.report.warnings))
        return self.report

    # -- sections --

    def _blink(self, t: dict, name: str) -> Blink:
        self._unknown(t, {"interval_ms", "jitter_ms", "duration_ms", "double_chance", "seed"}, "[blink]")
        d = Blink()
        interval = self._float(t, "interval_ms", "[blink]", d.interval_ms, 0.0, 600000.0)
        duration = self._float(t, "duration_ms", "[blink]", d.duration_ms, 10.0, 2000.0)
        jitter = self._float(t, "jitter_ms", "[blink]", min(d.jitter_ms, interval or 0.0), 0.0, 600000.0)
        double = self._float(t, "double_chance", "[blink]", d.double_chance, 0.0, 1.0)
        seed = t.get("seed")
        if seed is None:
            # Stable per character, so two characters on one stream do not blink in unison.
            import zlib
            seed = zlib.crc32(name.encode())
        elif not isinstance(seed, int) or isinstance(seed, bool):
            self.err(f"[blink] seed must be an integer, got {seed!r}")
            seed = 0
        if None in (interval, duration, jitter, double):
            return d
        if interval and interval < 3 * duration:
            self.err(f"[blink] interval_ms = {interval:g} is shorter than three blinks "
                     f"(duration_ms = {duration:g}); use 0 to turn blinking off")
        return Blink(interval, min(jitter, max(0.0, interval - 3 * duration)), duration, double, seed)

    def _layers(self, raw, size) -> list[Layer]:
        if raw is None:
            self.err("no [[layers]]: list the layers in draw order, back to front")
            return []
        if not isinstance(raw, list) or not all(isinstance(x, dict) for x in raw):
            self.err("[[layers]] must be an array of tables")
            return []
        out, seen, n_mouth = [], set(), 0
        for i, t in enumerate(raw):
            lname = str(t.get("name", f"layer {i + 1}"))
            where = f"layer {lname!r}"
            self._unknown(t, {"name", "file", "closed_file", "offset", "mouth", "opacity"}, where)
            if lname in seen:
                self.warn(f"two layers are named {lname!r}")
            seen.add(lname)
            if t.get("mouth", False) is True:
                n_mouth += 1
                if n_mouth == 2:
                    self.err("more than one layer has mouth = true")
                for k in ("file", "closed_file"):
                    if k in t:
                        self.err(f"{where} is the mouth slot and cannot have a {k}")
                out.append(Layer(name=lname, is_mouth=True))
                continue
            offset = self._pair(t, "offset", where, default=(0, 0), cast=int)
            opacity = self._float(t, "opacity", where, 1.0, 0.0, 1.0)
            if "file" not in t:
                self.err(f"{where} has no file (or set mouth = true for the mouth slot)")
                continue
            path, img = self._image(t["file"], where)
            cpath = cimg = None
            if "closed_file" in t:
                cpath, cimg = self._image(t["closed_file"], f"{where} closed_file")
                if img is not None and cimg is not None and cimg.shape[:2] != img.shape[:2]:
                    self.err(f"bad size: {cpath.relative_to(self.root)} is {cimg.shape[1]}x{cimg.shape[0]} "
                             f"but {path.relative_to(self.root)} is {img.shape[1]}x{img.shape[0]}; "
                             f"a closed_file swaps in place so both must be the same size")
            if img is not None and size and offset:
                self._on_canvas(img, offset, size, where, path)
            out.append(Layer(name=lname, file=path, image=img, closed_file=cpath, closed_image=cimg,
                             offset=offset or (0, 0), opacity=opacity if opacity is not None else 1.0))
        if n_mouth == 0:
            self.warn("no layer has mouth = true; the mouth is drawn on top of every layer")
        return out

    def _mouths(self, t: dict, names_mode: str, size, mouth_scale) -> dict[Key, Sprite]:
        if not t:
            self.err("no [mouths]: give at least one mouth sprite (name = \"file.png\")")
            return {}
        mode = names_mode
        if mode == "auto":
            mode = guess_mouth_set(t.keys())
        out: dict[Key, Sprite] = {}
        for label, v in t.items():
            try:
                key = parse_viseme(label, None if ":" in label else mode)
            except KeyError as e:
                self.err(f"[mouths] {label!r}: {e.args[0]}")
                continue
            where = f"mouth {label!r}"
            if isinstance(v, str):
                file, offset = v, (0, 0)
            elif isinstance(v, dict):
                self._unknown(v, {"file", "offset"}, f"[mouths] {label}")
                if "file" not in v:
                    self.err(f"[mouths] {label!r} has no file")
                    continue
                file, offset = v["file"], self._pair(v, "offset", where, default=(0, 0), cast=int)
            else:
                self.err(f"[mouths] {label!r} must be a file name or {{ file = ..., offset = [x, y] }}")
                continue
            if key in out:
                self.err(f"[mouths] {label!r} and {out[key].label!r} are the same viseme "
                         f"({SET_LABELS[key[0]]} {key[1]})")
                continue
            path, img = self._image(file, where)
            if img is None:
                continue
            if size and mouth_scale and (img.shape[1] * mouth_scale > size[0] or img.shape[0] * mouth_scale > size[1]):
                self.err(f"bad size: {path.relative_to(self.root)} is {img.shape[1]}x{img.shape[0]}, "
                         f"larger than the {size[0]}x{size[1]} canvas")
            if img[..., 3].min() == 255:
                self.warn(f"{path.relative_to(self.root)} has no transparent pixels; the mouth will "
                          f"cover the face with a rectangle")
            out[key] = Sprite(key=key, label=label, file=path, image=img, offset=offset or (0, 0))
        return out

    # -- files --

    def _image(self, rel, where: str) -> tuple[Path | None, np.ndarray | None]:
        if not isinstance(rel, str) or not rel:
            self.err(f"{where}: file must be a non-empty string, got {rel!r}")
            return None, None
        if Path(rel).is_absolute():
            self.err(f"{where}: file {rel!r} must be relative to the character folder")
            return None, None
        path = (self.root / rel).resolve()
        if not path.is_relative_to(self.root):
            self.err(f"{where}: file {rel!r} is outside the character folder")
            return None, None
        if not path.is_file():
            self.err(f"missing file {rel} ({where})")
            return None, None
        img = read_image(path)
        if img is None:
            self.err(f"{rel}: not a readable image ({where})")
            return None, None
        h, w = img.shape[:2]
        if not (1 <= w <= MAX_CANVAS_PX and 1 <= h <= MAX_CANVAS_PX):
            self.err(f"bad size: {rel} is {w}x{h} px ({where})")
            return None, None
        if img[..., 3].max() == 0:
            self.warn(f"{rel} is fully transparent ({where})")
        return path, img

    def _on_canvas(self, img, offset, size, where, path) -> None:
        x, y = offset
        h, w = img.shape[:2]
        rel = path.relative_to(self.root)
        if x >= size[0] or y >= size[1] or x + w <= 0 or y + h <= 0:
            self.err(f"bad size: {rel} ({w}x{h} at offset [{x}, {y}]) lies entirely outside "
                     f"the {size[0]}x{size[1]} canvas ({where})")
        elif x < 0 or y < 0 or x + w > size[0] or y + h > size[1]:
            self.warn(f"{rel} ({w}x{h} at offset [{x}, {y}]) is cropped by the "
                      f"{size[0]}x{size[1]} canvas ({where})")

    # -- typed fields --

    def _table(self, data: dict, key: str) -> dict:
        v = data.get(key, {})
        if not isinstance(v, dict):
            self.err(f"[{key}] must be a table")
            return {}
        return v

    def _unknown(self, t: dict, known: set[str], where: str) -> None:
        for k in t:
            if k not in known:
                self.warn(f"unknown key {k!r} in {where} (ignored; known: {', '.join(sorted(known))})")

    def _int(self, t: dict, key: str, where: str) -> int | None:
        v = t.get(key)
        if v is None:
            self.err(f"{where} {key} is missing")
        elif not isinstance(v, int) or isinstance(v, bool):
            self.err(f"{where} {key} must be an integer, got {v!r}")
        else:
            return v
        return None

    def _float(self, t: dict, key: str, where: str, default: float, lo: float, hi: float) -> float | None:
        v = t.get(key, default)
        if not isinstance(v, (int, float)) or isinstance(v, bool) or not lo <= v <= hi:
            self.err(f"{where} {key} must be a number in {lo:g}..{hi:g}, got {v!r}")
            return None
        return float(v)

    def _pair(self, t: dict, key: str, where: str, default=None, required=False, cast=int):
        v = t.get(key)
        if v is None:
            if required:
                self.err(f"{where} {key} is missing (an [x, y] pair in canvas pixels)")
            return default
        if (not isinstance(v, list) or len(v) != 2
                or not all(isinstance(a, (int, float)) and not isinstance(a, bool) for a in v)):
            self.err(f"{where} {key} must be an [x, y] pair of numbers, got {v!r}")
            return default
        return (cast(v[0]), cast(v[1]))


def guess_mouth_set(labels: Iterable[str]) -> str | None:
    """How bare [mouths] keys are read when ``names = "auto"``.

    Keys that are all Rhubarb letters, at least one not also a canonical name (D and F are in
    both), are read as Rhubarb; likewise Preston Blair; otherwise each key is read in the first
    set that has it (None).
    """
    bare = [l.strip() for l in labels if ":" not in l]
    for s in ("rhubarb", "preston-blair"):
        names = {n.lower() for n in MOUTH_SETS[s]}
        only = names - {n.lower() for n in CANONICAL}
        low = {l.lower() for l in bare}
        if low and low <= names and low & only:
            return s
    return None


def read_image(path: str | Path) -> np.ndarray | None:
    """Any image OpenCV reads -> HxWx4 uint8 BGRA (opaque if it had no alpha), or None."""
    import cv2
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        return None
    img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        return None
    if img.dtype == np.uint16:
        img = (img.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif img.dtype != np.uint8:
        return None
    if img.ndim == 2:
        img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGRA)
    elif img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2BGRA)
    elif img.shape[2] != 4:
        return None
    return np.ascontiguousarray(img)


def describe(character: Character) -> list[str]:
    """Human-readable coverage: which sprite each viseme of each set draws, and how."""
    lines = []
    for s in _SET_ORDER:
        parts = []
        for n, sp in character.coverage(s).items():
            exact = sp.key == (s, n)
            parts.append(n if exact else f"{n}->{sp.label}")
        lines.append(f"{SET_LABELS[s]}: " + "  ".join(parts))
    return lines

