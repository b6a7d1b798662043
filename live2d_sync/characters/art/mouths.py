"""The twelve mouth sprites, drawn from one :class:`MouthStyle` per character."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from .paint import Painter, Pts, bezier, ellipse, offset_y, path, superellipse


MOUTH_SPRITE = (144, 120)  # (width, height) of every mouth sprite, centred on the anchor


@dataclass(frozen=True)
class MouthStyle:
    """Colours ((b, g, r) 0..1) and drawing choices shared by a character's mouths.

    ``lips``: the flat style draws filled lips around the opening; the chibi style draws an
    inked outline instead.
    """
    ink: tuple
    inside_top: tuple
    inside_bottom: tuple
    teeth: tuple
    teeth_shade: tuple
    tongue: tuple
    tongue_shade: tuple
    lips: tuple | None = None
    lip_light: tuple | None = None
    lip_dark: tuple | None = None
    ink_width: float = 3.2
    scale: float = 1.0


@dataclass(frozen=True)
class Opening:
    """An open mouth, in pixels from the sprite centre (before ``MouthStyle.scale``).

    w: half width; hu / hl: how far the opening reaches above / below its centre line; p_top /
    p_bot: superellipse exponents (2 round, higher boxier); smile: corner lift; dy: shift of the
    whole shape (a dropped jaw); teeth: band thickness of upper / lower teeth; tongue: (x, y, rx,
    ry) of the visible tongue, clipped by the opening.
    """
    w: float
    hu: float
    hl: float
    p_top: float = 2.2
    p_bot: float = 2.0
    smile: float = 0.0
    dy: float = 0.0
    top_teeth: float = 0.0
    bottom_teeth: float = 0.0
    tongue: tuple | None = None
    tongue_tip: bool = False
    pucker: bool = False


# What each canonical viseme looks like (docs: Neutral closed relaxed; Ah wide open; D slightly
# open, tongue behind teeth; Ee spread, teeth close; F lower lip under upper teeth; L open, tongue
# tip up; M pressed; Oh rounded open; R slightly rounded, corners in; S teeth together, lips
# apart; Uh neutral half open; W-Oo small tight round).
OPENINGS: dict[str, Opening] = {
    "Ah": Opening(w=30, hu=14, hl=30, p_top=2.6, p_bot=2.1, smile=3, dy=6, top_teeth=6,
                  tongue=(0, 30, 20, 13)),
    "D": Opening(w=21, hu=7, hl=11, p_top=2.4, smile=2, dy=1, top_teeth=5,
                 tongue=(0, 2, 15, 9)),
    "Ee": Opening(w=32, hu=7, hl=10, p_top=2.6, p_bot=2.4, smile=7, top_teeth=5.0, bottom_teeth=4.0),
    "L": Opening(w=23, hu=11, hl=20, p_top=2.4, smile=2, dy=4, top_teeth=5.5,
                 tongue=(0, 4, 8, 20), tongue_tip=True),
    "Oh": Opening(w=17, hu=15, hl=21, p_top=2.0, p_bot=2.0, dy=5, top_teeth=4,
                  tongue=(0, 22, 12, 8)),
    "R": Opening(w=14.5, hu=9, hl=11, p_top=2.8, p_bot=2.8, dy=1, top_teeth=4.5, bottom_teeth=3.5,
                 pucker=True),
    "S": Opening(w=24, hu=6.5, hl=7, p_top=2.8, p_bot=2.6, smile=4, top_teeth=6.8, bottom_teeth=6.2),
    "Uh": Opening(w=20, hu=6, hl=15, p_top=2.6, p_bot=2.0, dy=3, top_teeth=3.5,
                  tongue=(0, 17, 15, 8)),
    "W-Oo": Opening(w=9, hu=9, hl=10, p_top=2.0, p_bot=2.0, dy=1, pucker=True),
}


def _split(o: Pts, cy: float) -> tuple[Pts, Pts]:
    """(upper boundary, lower boundary) of a superellipse around y = cy, both left to right."""
    i_left, i_right = int(np.argmin(o[:, 0])), int(np.argmax(o[:, 0]))
    ring = np.concatenate([o, o])
    # superellipse() runs from the right corner (t=0) down through the bottom, then the top.
    bottom = ring[i_right:i_left + 1 if i_left > i_right else i_left + len(o) + 1]
    top = ring[i_left:i_right + len(o) + 1 if i_right < i_left else i_right + 1]
    return top, bottom[::-1]


def draw_open_mouth(p: Painter, st: MouthStyle, o: Opening, cx: float, cy: float) -> None:
    s = st.scale
    cy = cy + o.dy * s
    w, hu, hl = o.w * s, o.hu * s, o.hl * s
    lift = o.smile * s

    def bend(pts: Pts) -> Pts:
        return offset_y(pts, lambda x: -lift * ((x - cx) / w) ** 2)

    ring = bend(superellipse(cx, cy, w, hu, hl, o.p_top, 200, o.p_bot))
    top, bottom = _split(ring, cy)
    if st.lips is not None:
        # Lips: the opening grown outwards, the upper lip with a cupid's bow, the lower fuller.
        lw = w + 5 * s + (3 * s if o.pucker else 0)
        lu, ll = hu + 7 * s + (2 * s if o.pucker else 0), hl + 9 * s + (2 * s if o.pucker else 0)
        outer = bend(superellipse(cx, cy, lw, lu, ll, max(2.0, o.p_top - 0.2), 200, 2.0))
        bow = 3.0 * s * np.exp(-(((outer[:, 0] - cx) / (0.22 * lw)) ** 2)) * (outer[:, 1] < cy)
        outer[:, 1] += bow
        lipm = p.mask(outer)
        p.fill(lipm, st.lips)
        lower = p.mask(offset_y(superellipse(cx, cy + hl + 3.5 * s, lw * 0.45, 3.2 * s, 3 * s), lambda x: 0 * x))
        p.fill(p.soften(lower * lipm, 1.2), st.lip_light, 0.9)
        up = p.mask(superellipse(cx, cy - hu - 3.5 * s, lw * 0.6, 3 * s, 2.5 * s))
        p.fill(up * lipm, st.lip_dark, 0.6)
    om = p.mask(ring)
    p.fill(om, p.gradient(cy - hu, cy + hl, st.inside_top, st.inside_bottom))
    if o.tongue is not None:
        tx, ty, trx, try_ = o.tongue
        if o.tongue_tip:
            # Tongue raised to the teeth: a rounded column from the floor of the mouth up.
            tp = path(bezier((cx - trx * s * 1.9, cy + hl + 2 * s), (cx - trx * s * 1.1, cy + ty * s),
                             (cx - trx * s, cy - hu + 1 * s), (cx, cy - hu + 2 * s)),
                      bezier((cx, cy - hu + 2 * s), (cx + trx * s, cy - hu + 1 * s),
                             (cx + trx * s * 1.1, cy + ty * s), (cx + trx * s * 1.9, cy + hl + 2 * s)))
            tm = p.mask(tp) * om
            p.fill(tm, st.tongue)
            p.fill(p.mask(ellipse(cx, cy + ty * s + 6 * s, trx * 0.16 * s, try_ * 0.45 * s)) * tm,
                   st.tongue_shade, 0.7)
        else:
            tm = p.mask(ellipse(cx + tx * s, cy + ty * s, trx * s, try_ * s)) * om
            p.fill(tm, st.tongue)
            # The tongue's centre groove, so it reads as a tongue and not a blob.
            p.fill(p.mask(ellipse(cx + tx * s, cy + ty * s - try_ * 0.35 * s, trx * 0.12 * s,
                                  try_ * 0.45 * s)) * tm, st.tongue_shade, 0.6)
    if o.top_teeth:
        band = np.concatenate([top, (top + [0, o.top_teeth * s])[::-1]])
        tm = p.mask(band) * om
        p.fill(tm, st.teeth)
        p.fill(p.mask(np.concatenate([top + [0, o.top_teeth * s * 0.72], (top + [0, o.top_teeth * s])[::-1]])) * tm,
               st.teeth_shade, 0.8)
    if o.bottom_teeth:
        band = np.concatenate([bottom, (bottom - [0, o.bottom_teeth * s])[::-1]])
        tm = p.mask(band) * om
        p.fill(tm, st.teeth)
        p.fill(p.mask(np.concatenate([bottom - [0, o.bottom_teeth * s * 0.25], bottom[::-1]])) * tm,
               st.teeth_shade, 0.8)
    if st.lips is None:
        p.ring(ring, st.ink_width * s, st.ink)
        if o.pucker:
            for sign in (-1, 1):
                x0 = cx + sign * (w + 4.5 * s)
                p.line(bezier((x0, cy - 4 * s), (x0 + sign * 1.6 * s, cy), (x0, cy + 4 * s), n=12),
                       1.8 * s, st.ink, taper=0.7, alpha=0.75)


def draw_closed_mouth(p: Painter, st: MouthStyle, name: str, cx: float, cy: float) -> None:
    s = st.scale
    if st.lips is None:
        if name == "Neutral":
            p.line(bezier((cx - 17 * s, cy - 3 * s), (cx - 6 * s, cy + 5 * s), (cx + 6 * s, cy + 5 * s),
                          (cx + 17 * s, cy - 3 * s)), st.ink_width * 1.1 * s, st.ink, taper=0.75)
        elif name == "M":
            # Pressed: a flat, firm line; the lower lip rolled in shows as a short fold below.
            p.line(bezier((cx - 20 * s, cy + 0.5 * s), (cx - 6 * s, cy - 1.2 * s), (cx + 6 * s, cy - 1.2 * s),
                          (cx + 20 * s, cy + 0.5 * s)), st.ink_width * 1.35 * s, st.ink, taper=0.45)
            p.line(bezier((cx - 8 * s, cy + 7 * s), (cx, cy + 10 * s), (cx + 8 * s, cy + 7 * s), n=20),
                   2.0 * s, st.ink, taper=0.8, alpha=0.55)
            for sign in (-1, 1):
                x0 = cx + sign * 22 * s
                p.line(bezier((x0, cy - 3 * s), (x0 + sign * 1.5 * s, cy + 0.5 * s), (x0, cy + 3 * s), n=10),
                       1.8 * s, st.ink, taper=0.6, alpha=0.7)
        elif name == "F":
            # Upper teeth resting on the lower lip: a white band under the upper lip line.
            top = bezier((cx - 19 * s, cy - 1 * s), (cx - 7 * s, cy - 9 * s), (cx + 7 * s, cy - 9 * s),
                         (cx + 19 * s, cy - 1 * s))
            low = bezier((cx + 19 * s, cy - 1 * s), (cx + 9 * s, cy + 5 * s), (cx - 9 * s, cy + 5 * s),
                         (cx - 19 * s, cy - 1 * s))
            ring = path(top, low)
            m = p.mask(ring)
            p.fill(m, st.teeth)
            p.fill(p.mask(path(low, (low - [0, 2.2 * s])[::-1])) * m, st.teeth_shade, 0.9)
            p.line(np.array([[cx, cy - 6.5 * s], [cx, cy + 3.0 * s]]), 1.3 * s, st.teeth_shade)
            p.ring(ring, st.ink_width * s, st.ink)
            # The lower lip, pushed out under the teeth.
            p.line(bezier((cx - 14 * s, cy + 8 * s), (cx - 5 * s, cy + 13 * s), (cx + 5 * s, cy + 13 * s),
                          (cx + 14 * s, cy + 8 * s), n=24), 2.6 * s, st.ink, taper=0.8, alpha=0.7)
        return
    # Flat style: filled lips meeting along a parting line.
    if name == "Neutral":
        w, hu, hl, smile, part = 23, 6.5, 7.5, 2.5, 2.0
    elif name == "M":
        w, hu, hl, smile, part = 25, 4.0, 4.0, 0.0, 2.6
    else:  # F
        w, hu, hl, smile, part = 22, 6.5, 5.0, 1.0, 0.0
    w, hu, hl, lift = w * s, hu * s, hl * s, smile * s

    def bend(pts):
        return offset_y(pts, lambda x: -lift * ((x - cx) / w) ** 2)

    outer = bend(superellipse(cx, cy, w, hu, hl, 2.2, 200, 2.0))
    bow = 2.5 * s * np.exp(-(((outer[:, 0] - cx) / (0.22 * w)) ** 2)) * (outer[:, 1] < cy)
    outer[:, 1] += bow
    lm = p.mask(outer)
    if name != "F":
        p.fill(lm, st.lips if name != "M" else st.lip_dark)
    if name == "F":
        # Drawn bottom up: the lower lip tucked under, the upper teeth on it, the upper lip over.
        p.fill(p.mask(outer), st.lips)
        lower = bend(superellipse(cx, cy + 3 * s, w * 0.78, 2 * s, hl + 2.5 * s, 2.0, 160))
        p.fill(p.mask(lower), st.lip_light)
        teeth = superellipse(cx, cy + 0.5 * s, 15 * s, 3 * s, 4.8 * s, 3.0, 120, 2.4)
        tm = p.mask(teeth)
        p.fill(tm, st.teeth)
        p.fill(p.mask(superellipse(cx, cy + 4.3 * s, 15 * s, 0.8 * s, 1.2 * s, 3.0, 120)) * tm, st.teeth_shade, 0.9)
        p.line(np.array([[cx, cy - 1.5 * s], [cx, cy + 5.0 * s]]), 1.1 * s, st.teeth_shade)
        upper = bend(superellipse(cx, cy - 1.0 * s, w, hu - 1.0 * s, 2.5 * s, 2.2, 200, 2.4))
        upper[:, 1] += 2.5 * s * np.exp(-(((upper[:, 0] - cx) / (0.22 * w)) ** 2)) * (upper[:, 1] < cy - 1.0 * s)
        p.fill(p.mask(upper), st.lips)
        return
    p.fill(p.soften(p.mask(superellipse(cx, cy + hl * 0.5, w * 0.45, 2.2 * s, 2.0 * s)) * lm, 1.0),
           st.lip_light, 0.8)
    p.line(bend(bezier((cx - w * 0.92, cy), (cx - w * 0.3, cy + part * s * 0.8),
                       (cx + w * 0.3, cy + part * s * 0.8), (cx + w * 0.92, cy))),
           1.8 * s if name == "Neutral" else 2.2 * s, st.ink, taper=0.7)
    if name == "M":
        # Pressing bunches the skin under the lower lip.
        p.line(bezier((cx - 9 * s, cy + hl + 5 * s), (cx, cy + hl + 7.5 * s), (cx + 9 * s, cy + hl + 5 * s), n=20),
               2.2 * s, st.lip_dark, taper=0.8, alpha=0.55)


def draw_mouth(st: MouthStyle, name: str) -> np.ndarray:
    """One canonical viseme as a MOUTH_SPRITE-sized BGRA sprite centred on the anchor."""
    w, h = MOUTH_SPRITE
    p = Painter(w, h)
    if name in OPENINGS:
        draw_open_mouth(p, st, OPENINGS[name], w / 2, h / 2 - 6)
    else:
        draw_closed_mouth(p, st, name, w / 2, h / 2 - 6)
    return p.image()


def montage(images: Sequence[np.ndarray], cols: int, bg=(235, 225, 255)) -> np.ndarray:
    """Quick look for development: images over a flat colour in a grid (BGR)."""
    h = max(i.shape[0] for i in images)
    w = max(i.shape[1] for i in images)
    rows = (len(images) + cols - 1) // cols
    out = np.empty((rows * h, cols * w, 3), np.uint8)
    out[:] = bg
    for k, im in enumerate(images):
        r, c = divmod(k, cols)
        a = im[..., 3:4] / 255.0
        tile = out[r * h:r * h + im.shape[0], c * w:c * w + im.shape[1]]
        tile[:] = (im[..., :3] * a + tile * (1 - a)).astype(np.uint8)
    return out
