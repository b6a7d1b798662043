"""Import a layered PSD in Adobe Character Animator's puppet convention as a character folder.

The convention, as far as lip sync needs it:

* a group named ``Mouth`` (a leading ``+`` is allowed) holds one layer or group per viseme,
  named by viseme (Character Animator uses the canonical names: Neutral, Ah, D, Ee, F, L, M, Oh,
  R, S, Uh, W-Oo; Rhubarb letters and Preston Blair names work too); other children such as
  Smile or Surprised are skipped with a warning;
* eye layers or groups (``Left Eye``, ``Right Eye``, ``Left Pupil``, ``Eyeball`` ...) are what
  shows with the eyes open, and layers named ``... Blink`` (``Left Blink``, ``Right Blink``) are
  shown instead while blinking;
* every other visible layer is art, kept in draw order; hidden layers are skipped (sketches,
  references) except visemes and blinks, which Character Animator keeps hidden until used.

Groups that hold none of the special layers are flattened into one layer, with the blend
modes and opacities psd-tools applies when compositing them.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from live2d_sync.characters.character import (CheckReport, guess_mouth_set, check_character, key_label, parse_viseme)

# Live rendering cost grows with pixels; Character Animator puppets are often 2000-4000 px,
# far more than an overlay needs, so big canvases get a display scale (sprites stay full size).
DEFAULT_MAX_OUTPUT_PX = 1024

_MOUTH_RE = re.compile(r"^mouths?$", re.I)
_BLINK_RE = re.compile(r"\bblink\b", re.I)
_EYE_RE = re.compile(r"\b(eyes?|eyeball|eyelid|eyelids|pupil|iris|eyelash(es)?)\b", re.I)


class PSDImportError(ValueError):
    """A PSD that cannot be imported; the message names the file and the problem."""


@dataclass
class ImportResult:
    out_dir: Path
    mouths: list[str]                    # viseme keys as written to character.toml
    layers: list[str]                    # layer names in draw order
    warnings: list[str] = field(default_factory=list)
    check: CheckReport | None = None


def _clean(name: str) -> str:
    return name.strip().lstrip("+").strip()


def _slug(name: str, taken: set[str]) -> str:
    base = re.sub(r"[^a-z0-9]+", "_", _clean(name).lower()).strip("_") or "layer"
    slug, k = base, 2
    while slug in taken:
        slug, k = f"{base}_{k}", k + 1
    taken.add(slug)
    return slug


def _is_mouth(node) -> bool:
    return node.is_group() and bool(_MOUTH_RE.match(_clean(node.name)))


def _is_blink(node) -> bool:
    return bool(_BLINK_RE.search(_clean(node.name)))


def _is_eye(node) -> bool:
    n = _clean(node.name)
    return bool(_EYE_RE.search(n)) and "brow" not in n.lower() and not _is_blink(node)


def _contains(node, pred) -> bool:
    return node.is_group() and any(pred(d) for d in node.descendants())


def _rgba(node, size, force_visible: bool = False, skip_blinks: bool = False) -> np.ndarray:
    """Full-canvas HxWx4 uint8 BGRA of one layer or group; transparent pixels zeroed.

    ``force_visible``: visemes and blinks are hidden in the file, so show the node itself but
    keep its children's own visibility (a hidden sketch inside a viseme group stays hidden).
    ``skip_blinks``: an eye group's open look, without the blink layers inside it.
    """
    w, h = size
    if force_visible:
        keep = lambda l: l is node or l.visible  # noqa: E731
    elif skip_blinks:
        keep = lambda l: l.is_visible() and not _is_blink(l)  # noqa: E731
    else:
        keep = None
    img = node.composite(viewport=(0, 0, w, h), layer_filter=keep)
    if img is None:
        return np.zeros((h, w, 4), np.uint8)
    a = np.asarray(img.convert("RGBA"), dtype=np.uint8)
    out = np.ascontiguousarray(a[..., [2, 1, 0, 3]])
    out[out[..., 3] == 0] = 0
    return out


def _bbox(alpha: np.ndarray) -> tuple[int, int, int, int] | None:
    ys, xs = np.nonzero(alpha)
    if len(xs) == 0:
        return None
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def _union(boxes) -> tuple[int, int, int, int] | None:
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    return (min(b[0] for b in boxes), min(b[1] for b in boxes), max(b[2] for b in boxes), max(b[3] for b in boxes))


def import_psd(psd_path: str | Path, out_dir: str | Path, *, force: bool = False,
               max_output_px: int = DEFAULT_MAX_OUTPUT_PX, sheet: bool = True) -> ImportResult:
    """Turn a Character Animator style PSD into ``out_dir``/character.toml plus PNGs."""
    import cv2
    from psd_tools import PSDImage

    psd_path, out_dir = Path(psd_path), Path(out_dir)
    if not psd_path.is_file():
        raise PSDImportError(f"{psd_path}: no such file")
    try:
        psd = PSDImage.open(psd_path)
    except Exception as e:  # psd-tools raises many kinds on a corrupt or non-PSD file
        raise PSDImportError(f"{psd_path}: not a readable PSD ({e})") from None
    if (out_dir / "character.toml").exists() and not force:
        raise PSDImportError(f"{out_dir}/character.toml exists; pass --force to overwrite it")
    size = (int(psd.width), int(psd.height))
    warnings: list[str] = []

    mouth_groups = [n for n in psd.descendants() if _is_mouth(n)]
    if not mouth_groups:
        raise PSDImportError(f"{psd_path}: no group named 'Mouth' (Character Animator's puppet "
                             f"convention keeps one layer per viseme in a Mouth group)")
    if len(mouth_groups) > 1:
        warnings.append(f"{len(mouth_groups)} Mouth groups; using the first, "
                        f"{'/'.join(_clean(p.name) for p in _ancestry(mouth_groups[0]))}")
    mouth_group = mouth_groups[0]

    # Draw order: psd-tools lists children bottom to top, as the PSD stores them.
    items: list[tuple[str, object]] = []   # ("art", node) | ("mouth", group) | ("eyes", None)
    eye_parts, blink_parts = [], []

    def walk(group) -> None:
        for node in group:
            if node is mouth_group:
                items.append(("mouth", node))
            elif _is_blink(node):
                blink_parts.append(node)
                if not any(k == "eyes" for k, _ in items):
                    items.append(("eyes", None))
            elif _is_eye(node) and not _contains(node, _is_mouth):
                if not node.visible:
                    continue
                eye_parts.append(node)
                if node.is_group():
                    blink_parts.extend(d for d in node.descendants() if _is_blink(d))
                if not any(k == "eyes" for k, _ in items):
                    items.append(("eyes", None))
            elif node.is_group() and (_contains(node, _is_mouth) or _contains(node, _is_blink)
                                      or _contains(node, _is_eye)):
                if not node.visible:
                    warnings.append(f"group {_clean(node.name)!r} is hidden but holds the mouth or "
                                    f"eyes; importing its contents anyway")
                walk(node)
            elif node.visible:
                items.append(("art", node))
            else:
                warnings.append(f"skipped hidden layer {_clean(node.name)!r}")

    walk(psd)

    out_dir.mkdir(parents=True, exist_ok=True)
    for old in list(out_dir.glob("layers/*.png")) + list(out_dir.glob("mouths/*.png")):
        old.unlink()  # a re-import must not leave the previous import's files behind

    def write(rel: str, img: np.ndarray) -> None:
        p = out_dir / rel
        p.parent.mkdir(parents=True, exist_ok=True)
        ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        if not ok:
            raise PSDImportError(f"could not encode {rel}")
        p.write_bytes(buf.tobytes())

    # Mouths: one crop box for all, so every sprite shares the anchor at the box centre.
    children = [n for n in mouth_group]
    labels = [_clean(n.name) for n in children]
    mode = guess_mouth_set(labels)
    sprites: dict[str, tuple[str, np.ndarray]] = {}
    for node, label in zip(children, labels):
        try:
            key = parse_viseme(label, mode)
        except KeyError:
            warnings.append(f"skipped mouth layer {label!r}: not a viseme name")
            continue
        name = key_label(key)
        if name in sprites:
            warnings.append(f"mouth layer {label!r} repeats viseme {name}; using the first")
            continue
        img = _rgba(node, size, force_visible=True)
        if not img[..., 3].any():
            warnings.append(f"mouth layer {label!r} is empty")
            continue
        sprites[name] = (label, img)
    if not sprites:
        raise PSDImportError(f"{psd_path}: the Mouth group has no layer named by a viseme "
                             f"(found: {', '.join(labels) or 'nothing'})")
    box = _union(_bbox(img[..., 3]) for _, img in sprites.values())
    x0, y0, x1, y1 = box
    # An even-sized box puts the anchor on a whole pixel, so sprites land exactly where they were.
    x1 += (x1 - x0) & 1
    y1 += (y1 - y0) & 1
    anchor = ((x0 + x1) // 2, (y0 + y1) // 2)
    mouth_lines = []
    taken: set[str] = set()
    for name, (label, img) in sprites.items():
        slug = _slug(name.replace("-", "_").replace(":", "_"), taken)
        crop = np.zeros((y1 - y0, x1 - x0, 4), np.uint8)
        src = img[y0:min(y1, size[1]), x0:min(x1, size[0])]
        crop[:src.shape[0], :src.shape[1]] = src
        write(f"mouths/{slug}.png", crop)
        key = name if re.match(r"^[A-Za-z0-9_]+$", name) else f'"{name}"'
        mouth_lines.append(f'{key} = "mouths/{slug}.png"')

    # Layers.
    layer_lines, layer_names = [], []
    slugs: set[str] = set()
    for kind, node in items:
        if kind == "mouth":
            layer_lines += ["[[layers]]", 'name = "mouth"', "mouth = true", ""]
            layer_names.append("mouth")
            continue
        if kind == "eyes":
            open_img = _stack([_rgba(n, size, skip_blinks=True) for n in eye_parts], size)
            closed_img = _stack([_rgba(n, size, force_visible=True) for n in blink_parts], size)
            if not blink_parts:
                warnings.append("no Blink layers (Left Blink, Right Blink): the character will not blink")
            ub = _union([_bbox(open_img[..., 3]), _bbox(closed_img[..., 3])])
            if ub is None:
                continue
            ex0, ey0, ex1, ey1 = ub
            slug = _slug("eyes", slugs)
            write(f"layers/{slug}.png", open_img[ey0:ey1, ex0:ex1])
            lines = ["[[layers]]", f'name = "{slug}"', f'file = "layers/{slug}.png"']
            if blink_parts:
                write(f"layers/{slug}_closed.png", closed_img[ey0:ey1, ex0:ex1])
                lines.append(f'closed_file = "layers/{slug}_closed.png"')
            layer_lines += lines + [f"offset = [{ex0}, {ey0}]", ""]
            layer_names.append(slug)
            continue
        img = _rgba(node, size)
        b = _bbox(img[..., 3])
        if b is None:
            warnings.append(f"skipped empty layer {_clean(node.name)!r}")
            continue
        slug = _slug(node.name, slugs)
        write(f"layers/{slug}.png", img[b[1]:b[3], b[0]:b[2]])
        name = _clean(node.name).replace("\\", "\\\\").replace('"', '\\"')
        layer_lines += ["[[layers]]", f'name = "{name}"', f'file = "layers/{slug}.png"',
                        f"offset = [{b[0]}, {b[1]}]", ""]
        layer_names.append(name)

    scale = 1.0
    if max(size) > max_output_px > 0:
        scale = round(max_output_px / max(size), 4)
    lines = [f"# Imported from {psd_path.name} by `live2d-sync character import`.",
             f'display_name = "{_clean(psd_path.stem)}"', "",
             "[canvas]", f"width = {size[0]}", f"height = {size[1]}"]
    if scale != 1.0:
        lines.append(f"scale = {scale}  # output size; the sprites keep the PSD's resolution")
    lines += ["", "[mouth]", f"anchor = [{anchor[0]}, {anchor[1]}]", "", "[blink]",
              "interval_ms = 4000", "jitter_ms = 2000", "duration_ms = 140", "", *layer_lines,
              "[mouths]", *mouth_lines]
    (out_dir / "character.toml").write_text("\n".join(lines) + "\n", encoding="utf-8")

    report = check_character(out_dir)
    result = ImportResult(out_dir, list(sprites), layer_names, warnings, report)
    if sheet and report.character is not None:
        from live2d_sync.characters.plot import contact_sheet
        contact_sheet(report.character, out_dir / "sheet.png")
    return result


def _stack(images: list[np.ndarray], size) -> np.ndarray:
    """Straight-alpha images composited in order (first at the bottom)."""
    from live2d_sync.characters.compositor import over, premultiply, unpremultiply
    acc = np.zeros((size[1], size[0], 4), np.float32)
    for img in images:
        over(acc, premultiply(img), 0, 0)
    return unpremultiply(acc)


def _ancestry(node) -> list:
    out = []
    while node is not None and hasattr(node, "name") and node.kind != "psdimage":
        out.append(node)
        node = node.parent
    return out[::-1]
