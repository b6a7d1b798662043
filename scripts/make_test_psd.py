#!/usr/bin/env python3
"""Write tests/data/puppet.psd: Mochi at half size as an Adobe Character Animator puppet.

    python scripts/make_test_psd.py [-o tests/data/puppet.psd]

The layout follows Character Animator's naming convention, with the cases an importer has to
get right: a root puppet group; a +Head group; a Mouth group with one hidden layer per viseme
(only Neutral visible) plus a Smile that is not a viseme; eye groups whose Blink layers are
hidden inside them; a hidden sketch layer that must be skipped.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SCALE = 0.5


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--out", default=str(ROOT / "tests" / "data" / "puppet.psd"))
    args = ap.parse_args(argv)

    import cv2
    from psd_tools import PSDImage
    from psd_tools.api.layers import Group, PixelLayer

    from live2d_sync.characters.character import load_character
    from live2d_sync.characters.compositor import over, premultiply, unpremultiply
    from live2d_sync.engine.visemes import CANONICAL

    ch = load_character("mochi")
    W, H = (round(v * SCALE) for v in ch.canvas_size)

    def small(img: np.ndarray, x: int, y: int) -> np.ndarray:
        """A sprite placed at (x, y) on the full canvas, shrunk to the PSD's canvas (BGRA)."""
        full = np.zeros((ch.canvas_size[1], ch.canvas_size[0], 4), np.float32)
        over(full, premultiply(img), x, y)
        return unpremultiply(cv2.resize(full, (W, H), interpolation=cv2.INTER_AREA))

    def add(parent, name: str, bgra: np.ndarray, visible: bool = True):
        ys, xs = np.nonzero(bgra[..., 3])
        x0, y0, x1, y1 = xs.min(), ys.min(), xs.max() + 1, ys.max() + 1
        rgba = np.ascontiguousarray(bgra[y0:y1, x0:x1][..., [2, 1, 0, 3]])
        layer = PixelLayer.fromarray(rgba, parent, name=name, top=int(y0), left=int(x0))
        layer.visible = visible
        return layer

    layers = {l.name: l for l in ch.layers}

    def layer_img(name: str, closed: bool = False) -> np.ndarray:
        l = layers[name]
        return small(l.closed_image if closed else l.image, *l.offset)

    def mouth_img(viseme: str) -> np.ndarray:
        sp = ch.resolve(viseme)
        h, w = sp.image.shape[:2]
        return small(sp.image, round(ch.mouth_anchor[0] - w / 2), round(ch.mouth_anchor[1] - h / 2))

    psd = PSDImage.new("RGBA", (W, H))
    puppet = Group.new(psd, name="Mochi")
    add(puppet, "Hair Back", layer_img("hair_back"))
    add(puppet, "Body", layer_img("body"))
    head = Group.new(puppet, name="+Head")
    add(head, "Face", layer_img("head"))
    add(head, "Blush", layer_img("blush"))
    add(head, "Nose", layer_img("nose"))
    mouth = Group.new(head, name="Mouth")
    for v in CANONICAL:
        add(mouth, v, mouth_img(v), visible=(v == "Neutral"))
    # Not a viseme: the importer must skip it and say so.
    add(mouth, "Smile", mouth_img("Ee"), visible=False)
    eyes_open, eyes_shut = layer_img("eyes"), layer_img("eyes", closed=True)
    for side, sl in (("Left", slice(0, W // 2)), ("Right", slice(W // 2, W))):
        g = Group.new(head, name=f"+{side} Eye")
        o, c = np.zeros_like(eyes_open), np.zeros_like(eyes_shut)
        o[:, sl], c[:, sl] = eyes_open[:, sl], eyes_shut[:, sl]
        add(g, f"{side} Eyeball", o)
        add(g, f"{side} Blink", c, visible=False)
    add(head, "Eyebrows", layer_img("brows"))
    add(head, "Hair Front", layer_img("hair_front"))
    sketch = np.zeros((H, W, 4), np.uint8)
    cv2.circle(sketch, (W // 2, H // 2), W // 3, (40, 40, 200, 255), 2)
    add(puppet, "Sketch", sketch, visible=False)

    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    # The merged preview defaults to raw pixels, most of the file; RLE keeps the fixture small.
    from psd_tools.constants import Compression
    psd._record.image_data.compression = Compression.RLE
    psd.save(str(out))
    print(f"wrote {out} ({out.stat().st_size / 1024:.0f} KB, {W}x{H})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
