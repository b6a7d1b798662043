"""Mochi: round-faced chibi, inked outlines, soft cel shading."""
from __future__ import annotations

import numpy as np

from .paint import Painter, Pts, bezier, ellipse, path, rgb, stroke_outline, superellipse
from .mouths import MouthStyle
from .build import Built, shift_mask, y_below


MOCHI = dict(
    ink="#4a2d3f", skin="#ffeadf", skin_shade="#f9cdbd", blush="#ff8fa6",
    hair="#8f7bd6", hair_shade="#6f5ab8", hair_light="#c0b1f5", hair_ink="#3d2a63",
    iris_top="#3a2370", iris_bottom="#a779f0", pupil="#24154a", white="#ffffff",
    hoodie="#a8e6d3", hoodie_shade="#82cbb6", hoodie_ink="#2f5a52", string="#fff7ee", star="#ffd166",
)
MOCHI_HEAD = (256, 234)


def _mochi_face(cx=MOCHI_HEAD[0], cy=MOCHI_HEAD[1]) -> Pts:
    return superellipse(cx, cy, 144, 134, 134, 2.3, 240, 2.7)


def _lock(root, ctrl, tip, width: float) -> Pts:
    """A lock of hair: a curved stroke tapering from ``width`` at the root to a point."""
    spine = bezier(root, ctrl, tip, n=40)
    u = np.linspace(0, 1, len(spine))
    return stroke_outline(spine, width * (1 - u) ** 0.9 + 1.0)


def _mochi_bangs_mask(p: Painter) -> np.ndarray:
    cx, cy = MOCHI_HEAD
    cap = superellipse(cx, cy + 4, 158, 162, 162, 2.2, 240)
    # The cap reaches lower at the temples than mid-forehead, so no skin shows beside the locks.
    xs = np.linspace(cx - 180, cx + 180, 60)
    clip = np.concatenate([np.stack([xs, 176 + 0.0036 * (xs - cx) ** 2], 1), [[cx + 180, 0], [cx - 180, 0]]])
    capm = p.mask(cap) * p.mask(clip)
    locks = []
    # (root x, root y, control dx, tip x, tip y, width): the fringe, centre locks short and
    # parted, side locks long, each curling outwards.
    for rx, ry, cdx, tx, ty, w in (
            (cx - 8, 130, -12, cx - 24, 214, 64), (cx + 22, 130, 14, cx + 38, 208, 60),
            (cx - 62, 136, -14, cx - 80, 218, 62), (cx + 76, 138, 16, cx + 94, 220, 60),
            (cx - 110, 160, -12, cx - 124, 256, 56), (cx + 118, 160, 14, cx + 128, 260, 56),
            (cx - 138, 210, -12, cx - 144, 336, 40), (cx + 140, 210, 14, cx + 148, 340, 40)):
        locks.append(_lock((rx, ry), (rx + cdx, (ry + ty) / 2), (tx, ty), w))
    return np.maximum(capm, p.mask(*locks))


def build_mochi() -> Built:
    c = {k: rgb(v) for k, v in MOCHI.items()}
    W = H = 512
    cx, cy = MOCHI_HEAD
    ink_w = 4.0

    # Back hair and buns.
    p = Painter(W, H)
    back = np.maximum(p.mask(superellipse(cx, cy + 4, 170, 170, 150, 2.3, 240)),
                      p.mask(superellipse(cx, cy + 100, 176, 90, 96, 3.0, 200)))
    back = back * (1 - y_below(p, 440))
    p.fill(back, c["hair_shade"])
    p.fill(p.outline_mask(back, ink_w), c["hair_ink"])
    for bx in (cx - 130, cx + 130):
        bun = ellipse(bx, 108, 56, 54)
        bm = p.mask(bun)
        p.fill(bm, c["hair"])
        p.fill(p.soften(p.mask(ellipse(bx, 140, 50, 26)), 6) * bm, c["hair_shade"], 0.6)
        p.fill(p.mask(ellipse(bx - 14, 88, 20, 12, -25)) * bm, c["hair_light"], 0.8)
        p.ring(bun, ink_w, c["hair_ink"])
    hair_back = p.image()

    # Body: a hoodie with the hood bunched behind the neck.
    p = Painter(W, H)
    body = path(bezier((96, 530), (100, 440), (150, 396), (256, 388)),
                bezier((256, 388), (362, 396), (412, 440), (416, 530)))
    p.shape(body, c["hoodie"], c["hoodie_ink"], ink_w)
    bmask = p.mask(body)
    for sign in (-1, 1):
        fold = bezier((cx + sign * 120, 530), (cx + sign * 124, 470), (cx + sign * 108, 440), n=20)
        p.line(fold, 3.0, c["hoodie_ink"], taper=0.8, alpha=0.6)
    p.fill(p.mask(ellipse(cx, 530, 150, 70)) * bmask, c["hoodie_shade"], 0.55)
    hood = ellipse(cx, 392, 96, 30)
    p.shape(hood, c["hoodie_shade"], c["hoodie_ink"], ink_w)
    neck = path(bezier((cx - 40, 330), (cx - 38, 380), (cx - 30, 398)), bezier((cx - 30, 398), (cx, 406), (cx + 30, 398)),
                bezier((cx + 30, 398), (cx + 38, 380), (cx + 40, 330)))
    p.shape(neck, c["skin"], c["ink"], ink_w)
    p.fill(p.mask(ellipse(cx, 364, 44, 26)) * p.mask(neck), c["skin_shade"])
    for sign in (-1, 1):
        string = bezier((cx + sign * 26, 410), (cx + sign * 30, 440), (cx + sign * 24, 470), n=24)
        p.line(string, 5.0, c["hoodie_ink"])
        p.line(string, 2.6, c["string"])
        p.shape(superellipse(cx + sign * 24, 478, 5, 9, 9, 3.0, 40), c["string"], c["hoodie_ink"], 2.2)
    # A little star badge, for a face a streamer can brand.
    t = np.linspace(-np.pi / 2, 1.5 * np.pi, 11)[:-1]
    r = np.where(np.arange(10) % 2 == 0, 17, 7.5)
    star = np.stack([cx + 92 + r * np.cos(t), 470 + r * np.sin(t)], 1)
    p.shape(star, c["star"], c["hoodie_ink"], 3.0)
    body_img = p.image()

    # Head.
    p = Painter(W, H)
    face = _mochi_face()
    fm = p.mask(face)
    p.fill(fm, c["skin"])
    # Shadow the fringe casts on the forehead.
    bangs_m = _mochi_bangs_mask(p)
    p.fill(p.soften(shift_mask(bangs_m, 0, 10), 1.5) * fm, c["skin_shade"])
    p.ring(face, ink_w, c["ink"])
    head = p.image()

    # Cheeks: soft blush with three hatch strokes each.
    p = Painter(W, H)
    for bx in (cx - 94, cx + 94):
        p.fill(p.soften(p.mask(ellipse(bx, 318, 28, 15)), 5), c["blush"], 0.55)
        for k in (-1, 0, 1):
            x = bx + k * 10
            p.line(np.array([[x + 3, 310], [x - 3, 322]]), 2.2, c["blush"], taper=0.5, alpha=0.9)
    blush = p.image()

    p = Painter(W, H)
    p.line(bezier((cx - 3, 302), (cx, 305), (cx + 3, 302), n=10), 2.6, c["ink"], alpha=0.7)
    nose = p.image()

    # Eyes, open and shut.
    def eye(p: Painter, ex: float, ey: float, sign: int) -> None:
        white = superellipse(ex, ey, 29, 34, 33, 2.0, 160)
        wm = p.mask(white)
        p.fill(wm, c["white"])
        iris = ellipse(ex + sign * 1, ey + 4, 24, 30)
        im = p.mask(iris) * wm
        p.fill(im, p.gradient(ey - 26, ey + 30, c["iris_top"], c["iris_bottom"]))
        p.fill(p.mask(ellipse(ex + sign * 1, ey + 2, 11, 15)) * im, c["pupil"])
        p.fill(p.soften(p.mask(ellipse(ex, ey + 20, 15, 7)) * im, 2), c["hair_light"], 0.6)
        p.ring(white, 2.0, c["ink"], 0.5)
        p.fill(p.mask(ellipse(ex - sign * 9, ey - 10, 8.5, 10.5, -20)), c["white"])
        p.fill(p.mask(ellipse(ex + sign * 10, ey + 14, 4, 4)), c["white"], 0.95)
        lash = bezier((ex - sign * 32, ey - 6), (ex - sign * 20, ey - 40), (ex + sign * 22, ey - 40),
                      (ex + sign * 36, ey - 12), n=60)
        p.line(lash, 7.5, c["ink"], taper=0.55)
        p.line(bezier((ex + sign * 32, ey - 16), (ex + sign * 40, ey - 20), (ex + sign * 44, ey - 28), n=12),
               4.0, c["ink"], taper=0.6)
        p.line(bezier((ex - sign * 14, ey + 37), (ex, ey + 39.5), (ex + sign * 14, ey + 37), n=16), 2.2,
               c["ink"], taper=0.8, alpha=0.6)

    def shut(p: Painter, ex: float, ey: float, sign: int) -> None:
        lid = bezier((ex - sign * 32, ey + 4), (ex - sign * 14, ey + 22), (ex + sign * 16, ey + 22),
                     (ex + sign * 36, ey + 2), n=60)
        p.line(lid, 7.0, c["ink"], taper=0.55)
        p.line(bezier((ex + sign * 33, ey + 4), (ex + sign * 41, ey + 1), (ex + sign * 45, ey - 6), n=12),
               4.0, c["ink"], taper=0.6)
        for k in (0.25, 0.5, 0.75):
            q = lid[int(k * 59)]
            p.line(np.array([q, q + [sign * 2, 8]]), 2.4, c["ink"], taper=0.7)

    eyes_open, eyes_shut = Painter(W, H), Painter(W, H)
    for sign, ex in ((-1, cx - 64), (1, cx + 64)):
        eye(eyes_open, ex, 262, sign)
        shut(eyes_shut, ex, 262, sign)
    eyes_img, eyes_closed = eyes_open.image(), eyes_shut.image()

    p = Painter(W, H)
    for sign in (-1, 1):
        brow = bezier((cx + sign * 40, 214), (cx + sign * 62, 206), (cx + sign * 84, 212), n=20)
        p.line(brow, 4.2, c["ink"], taper=0.7, alpha=0.85)
    brows = p.image()

    # Front hair: the fringe, with strand lines and an anime shine band.
    p = Painter(W, H)
    hm = _mochi_bangs_mask(p)
    p.fill(hm, p.gradient(90, 300, c["hair"], c["hair_shade"]))
    # Shine: a band around the crown whose lower edge breaks into downward points.
    ang = np.linspace(np.radians(208), np.radians(332), 80)
    up = np.stack([cx + 146 * np.cos(ang), cy + 14 + 146 * np.sin(ang)], 1)
    za = np.linspace(np.radians(332), np.radians(208), 23)
    zr = np.where(np.arange(len(za)) % 2 == 0, 130, 114)
    zig = np.stack([cx + zr * np.cos(za), cy + 14 + zr * np.sin(za)], 1)
    p.fill(p.mask(np.concatenate([up, zig])) * hm, c["hair_light"], 0.75)
    for x0, y0, dx, y1 in ((cx - 40, 100, -6, 176), (cx + 46, 104, 8, 178), (cx - 100, 130, -8, 220),
                           (cx + 104, 132, 10, 226), (cx - 140, 210, -4, 300), (cx + 142, 214, 4, 306)):
        p.line(bezier((x0, y0), (x0 + dx, (y0 + y1) / 2), (x0 + 2 * dx, y1), n=24), 2.4, c["hair_ink"],
               taper=0.9, alpha=0.5)
    p.fill(p.outline_mask(hm, ink_w), c["hair_ink"])
    for sign in (-1, 1):
        # A ribbon tie where each bun meets the head.
        tx, ty = cx + sign * 104, 116
        for k in (-1, 1):
            p.shape(ellipse(tx + k * 14, ty + 2, 15, 9, k * 28), c["blush"], c["ink"], 3.0)
        p.shape(ellipse(tx, ty + 1, 7, 7), c["blush"], c["ink"], 3.0)
    hair_front = p.image()

    style = MouthStyle(ink=c["ink"], inside_top=rgb("#5a1f33"), inside_bottom=rgb("#93354a"),
                       teeth=c["white"], teeth_shade=rgb("#e8dcec"), tongue=rgb("#ff8ca0"),
                       tongue_shade=rgb("#e2607c"), ink_width=3.4, scale=0.96)
    return Built(
        name="mochi", display_name="Mochi",
        description="Round-faced chibi with lavender buns and a mint hoodie; inked outlines, soft shading.",
        size=(W, H),
        layers=[("hair_back", hair_back, None), ("body", body_img, None), ("head", head, None),
                ("blush", blush, None), ("nose", nose, None), ("mouth", None, None),
                ("eyes", eyes_img, eyes_closed), ("brows", brows, None), ("hair_front", hair_front, None)],
        mouth_style=style, mouth_anchor=(cx, 323), blink=dict(interval_ms=3800, jitter_ms=2200, duration_ms=140))
