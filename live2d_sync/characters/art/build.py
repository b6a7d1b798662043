"""A drawn character (:class:`Built`) and how it is written: layer PNGs, mouth sprites,
``character.toml`` and ``sheet.png``."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from .paint import Painter, SS, crop, write_png
from .mouths import MouthStyle, draw_mouth


@dataclass
class Built:
    """A drawn character: full-canvas layer images in draw order (None marks the mouth slot)."""
    name: str
    display_name: str
    description: str
    size: tuple[int, int]
    layers: list[tuple[str, np.ndarray | None, np.ndarray | None]]
    mouth_style: MouthStyle
    mouth_anchor: tuple[int, int]
    blink: dict


def shift_mask(m: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """A coverage mask moved by (dx, dy) output pixels (sub-pixel exact at SS scale)."""
    M = np.float32([[1, 0, dx * SS], [0, 1, dy * SS]])
    return cv2.warpAffine(m, M, (m.shape[1], m.shape[0]), flags=cv2.INTER_LINEAR, borderValue=0)


def y_below(p: Painter, y: float) -> np.ndarray:
    """Coverage of the half-plane below y (output pixels)."""
    yy = (np.arange(p.buf.shape[0], dtype=np.float32) + 0.5) / SS
    return np.broadcast_to(np.clip((yy - y) * SS + 0.5, 0, 1)[:, None], p.buf.shape[:2]).astype(np.float32)


def preview(b: Built, viseme="Ah", eyes_closed=False) -> np.ndarray:
    """Straight-alpha BGRA of a Built character, for development without writing files."""
    from live2d_sync.characters.compositor import over, premultiply, unpremultiply
    W, H = b.size
    canvas = np.zeros((H, W, 4), np.float32)
    for name, img, closed in b.layers:
        if img is None:
            m = draw_mouth(b.mouth_style, viseme)
            over(canvas, premultiply(m), b.mouth_anchor[0] - m.shape[1] // 2, b.mouth_anchor[1] - m.shape[0] // 2)
        else:
            over(canvas, premultiply(closed if eyes_closed and closed is not None else img), 0, 0)
    return unpremultiply(canvas)


def _file_name(viseme: str) -> str:
    return viseme.lower().replace("-", "_") + ".png"


def write_character(b: Built, out_dir: Path) -> Path:
    """Write layers, mouths, character.toml and sheet.png for ``b`` into ``out_dir``."""
    from live2d_sync.characters.character import load_character
    from live2d_sync.characters.plot import contact_sheet
    from live2d_sync.engine.visemes import CANONICAL

    out_dir.mkdir(parents=True, exist_ok=True)
    for old in list(out_dir.glob("layers/*.png")) + list(out_dir.glob("mouths/*.png")):
        old.unlink()  # a renamed layer must not leave its old file behind
    lines = [
        "# Drawn by `live2d-sync character draw` (live2d_sync/characters/art); edit that code, not the PNGs.",
        f'name = "{b.name}"',
        f'display_name = "{b.display_name}"',
        f'description = "{b.description}"',
        'author = "live2d-sync"',
        'license = "CC0-1.0"',
        "",
        "[canvas]",
        f"width = {b.size[0]}",
        f"height = {b.size[1]}",
        "",
        "[mouth]",
        "# Canvas pixel the centre of every mouth sprite sits on.",
        f"anchor = [{b.mouth_anchor[0]}, {b.mouth_anchor[1]}]",
        "",
        "[blink]",
        *(f"{k} = {v}" for k, v in b.blink.items()),
        "",
        "# Back to front.",
    ]
    for name, img, closed in b.layers:
        lines.append("[[layers]]")
        lines.append(f'name = "{name}"')
        if img is None:
            lines += ["mouth = true", ""]
            continue
        # Crop open and closed images to the same box so the blink swaps in place.
        union = img.copy()
        if closed is not None:
            union[..., 3] = np.maximum(img[..., 3], closed[..., 3])
        box, (x, y) = crop(union)
        bh, bw = box.shape[:2]
        write_png(out_dir / "layers" / f"{name}.png", img[y:y + bh, x:x + bw])
        lines.append(f'file = "layers/{name}.png"')
        if closed is not None:
            write_png(out_dir / "layers" / f"{name}_closed.png", closed[y:y + bh, x:x + bw])
            lines.append(f'closed_file = "layers/{name}_closed.png"')
        lines += [f"offset = [{x}, {y}]", ""]
    lines.append("[mouths]")
    for v in CANONICAL:
        write_png(out_dir / "mouths" / _file_name(v), draw_mouth(b.mouth_style, v))
        key = f'"{v}"' if "-" in v else v
        lines.append(f'{key} = "mouths/{_file_name(v)}"')
    (out_dir / "character.toml").write_text("\n".join(lines) + "\n")
    contact_sheet(load_character(out_dir), out_dir / "sheet.png")
    return out_dir
