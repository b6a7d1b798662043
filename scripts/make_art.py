#!/usr/bin/env python3
"""Draw the default characters into art/<name>/: layer PNGs, mouth sprites, character.toml, sheet.

    python scripts/make_art.py            # every character
    python scripts/make_art.py mochi      # one

Every shape is a polygon filled with OpenCV at SS times the final resolution (anti-aliased,
sub-pixel coordinates) into a premultiplied float canvas, then shrunk with area interpolation:
edges come out smooth and half-transparent rims keep their colour. The output is deterministic,
so re-running reproduces the committed PNGs.
"""
from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from skimage.filters import gaussian

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SS = 4                 # supersampling factor
SHIFT = 4              # fixed-point bits for OpenCV polygon coordinates (1/16 px at SS scale)
MOUTH_SPRITE = (144, 120)  # (width, height) of every mouth sprite, centred on the anchor


def rgb(hexcode: str) -> tuple[float, float, float]:
    """'#rrggbb' -> (b, g, r) in 0..1, OpenCV's channel order."""
    h = hexcode.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))
    return b, g, r


# --- geometry ------------------------------------------------------------------------------

Pts = np.ndarray  # (n, 2) float, x right, y down, in output pixels


def superellipse(cx, cy, rx, ry_top, ry_bottom=None, p=2.0, n=160, p_bottom=None) -> Pts:
    """Closed curve |x/rx|^p + |y/ry|^p = 1 with separate top/bottom radii and exponents."""
    ry_bottom = ry_top if ry_bottom is None else ry_bottom
    p_bottom = p if p_bottom is None else p_bottom
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    c, s = np.cos(t), np.sin(t)
    pe = np.where(s > 0, p_bottom, p)
    x = rx * np.sign(c) * np.abs(c) ** (2 / pe)
    y = np.where(s > 0, ry_bottom, ry_top) * np.sign(s) * np.abs(s) ** (2 / pe)
    return np.stack([cx + x, cy + y], 1)


def ellipse(cx, cy, rx, ry, angle_deg=0.0, n=128) -> Pts:
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    x, y = rx * np.cos(t), ry * np.sin(t)
    a = math.radians(angle_deg)
    return np.stack([cx + x * math.cos(a) - y * math.sin(a), cy + x * math.sin(a) + y * math.cos(a)], 1)


def bezier(*ctrl, n: int = 48) -> Pts:
    """Points along a Bezier curve of any degree through control points (x, y)."""
    t = np.linspace(0, 1, n)
    pts = np.repeat(np.asarray(ctrl, float)[None], n, 0)  # (n, k, 2), de Casteljau
    while pts.shape[1] > 1:
        pts = pts[:, :-1] * (1 - t)[:, None, None] + pts[:, 1:] * t[:, None, None]
    return pts[:, 0]


def path(*segments: Pts) -> Pts:
    """Join curves end to end (dropping the duplicated joint points)."""
    out = [segments[0]]
    for s in segments[1:]:
        out.append(s[1:] if np.allclose(s[0], out[-1][-1]) else s)
    return np.concatenate(out)


def stroke_outline(pts: Pts, width: float | np.ndarray, taper: float = 0.0) -> Pts:
    """Polygon of a round-capped stroke along an open polyline.

    ``taper`` (0..1) thins both ends: tapered strokes read as ink lines, where OpenCV's own thick
    lines have constant width.
    """
    pts = np.asarray(pts, float)
    d = np.gradient(pts, axis=0)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-9
    nrm = np.stack([-d[:, 1], d[:, 0]], 1)
    u = np.linspace(0, 1, len(pts))
    w = np.broadcast_to(np.asarray(width, float), u.shape).copy()
    if taper > 0:
        w *= (1 - taper) + taper * np.sqrt(np.clip(np.sin(np.pi * u), 0, 1))
    half = (w / 2)[:, None]
    th = np.linspace(0, np.pi, 10)[:, None]
    end_cap = pts[-1] + half[-1] * (np.cos(th) * nrm[-1] + np.sin(th) * d[-1])
    start_cap = pts[0] + half[0] * (-np.cos(th) * nrm[0] - np.sin(th) * d[0])
    return np.concatenate([pts + nrm * half, end_cap, (pts - nrm * half)[::-1], start_cap])


def offset_y(pts: Pts, f: Callable[[np.ndarray], np.ndarray]) -> Pts:
    out = pts.copy()
    out[:, 1] += f(out[:, 0])
    return out


# --- painting -----------------------------------------------------------------------------

class Painter:
    """A premultiplied BGRA float canvas drawn at SS x resolution; ``image()`` shrinks it."""

    def __init__(self, w: int, h: int):
        self.w, self.h = w, h
        self.buf = np.zeros((h * SS, w * SS, 4), np.float32)

    def _fixed(self, pts: Pts) -> np.ndarray:
        return np.round(np.asarray(pts) * SS * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)

    def mask(self, *polys: Pts) -> np.ndarray:
        """Coverage (H*SS, W*SS) float 0..1 of the union of polygons."""
        m = np.zeros(self.buf.shape[:2], np.uint8)
        cv2.fillPoly(m, [self._fixed(p) for p in polys], 255, cv2.LINE_AA, shift=SHIFT)
        return m.astype(np.float32) * (1 / 255)

    def line_mask(self, pts: Pts, width: float, taper: float = 0.0) -> np.ndarray:
        return self.mask(stroke_outline(pts, width, taper))

    def ring_mask(self, pts: Pts, width: float) -> np.ndarray:
        """Coverage of a constant-width outline along a closed curve."""
        m = np.zeros(self.buf.shape[:2], np.uint8)
        cv2.polylines(m, [self._fixed(pts)], True, 255, max(1, round(width * SS)), cv2.LINE_AA, shift=SHIFT)
        return m.astype(np.float32) * (1 / 255)

    def ring(self, pts: Pts, width: float, color, alpha: float = 1.0) -> None:
        self.fill(self.ring_mask(pts, width), color, alpha)

    def outline_mask(self, mask: np.ndarray, width: float) -> np.ndarray:
        """Coverage of an outline along the edge of an arbitrary mask (a union of shapes)."""
        binary = (mask > 0.5).astype(np.uint8)
        contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        m = np.zeros(self.buf.shape[:2], np.uint8)
        for cnt in contours:
            pts = cnt[:, 0, :].astype(np.float32)
            if len(pts) > 8:
                # Pixel-stepped contours wobble; a small circular smoothing makes them ink lines.
                k = 2 * SS + 1
                pad = np.concatenate([pts[-k:], pts, pts[:k]])
                ker = np.ones(k, np.float32) / k
                pts = np.stack([np.convolve(pad[:, 0], ker, "same"), np.convolve(pad[:, 1], ker, "same")], 1)[k:-k]
            fixed = np.round((pts + 0.5) * (1 << SHIFT)).astype(np.int32).reshape(-1, 1, 2)
            cv2.polylines(m, [fixed], True, 255, max(1, round(width * SS)), cv2.LINE_AA, shift=SHIFT)
        return m.astype(np.float32) * (1 / 255)

    def fill(self, mask: np.ndarray, color, alpha: float = 1.0) -> None:
        """Paint ``color`` ((b, g, r) 0..1, or an (H, W, 3) array) over the canvas through ``mask``."""
        a = (mask * alpha)[..., None]
        col = np.asarray(color, np.float32)
        src_rgb = a * col
        self.buf[..., :3] *= 1 - a
        self.buf[..., :3] += src_rgb
        self.buf[..., 3:] *= 1 - a
        self.buf[..., 3:] += a

    def shape(self, pts: Pts, color, outline=None, width: float = 0.0, alpha: float = 1.0) -> np.ndarray:
        m = self.mask(pts)
        self.fill(m, color, alpha)
        if outline is not None and width > 0:
            self.ring(pts, width, outline)
        return m

    def line(self, pts: Pts, width: float, color, taper: float = 0.0, alpha: float = 1.0) -> None:
        self.fill(self.line_mask(pts, width, taper), color, alpha)

    def gradient(self, y0: float, y1: float, c0, c1) -> np.ndarray:
        """(H*SS, W*SS, 3) vertical gradient from c0 at y0 to c1 at y1 (output pixels)."""
        y = (np.arange(self.buf.shape[0], dtype=np.float32) + 0.5) / SS
        t = np.clip((y - y0) / max(1e-6, y1 - y0), 0, 1)[:, None, None]
        g = np.asarray(c0, np.float32) * (1 - t) + np.asarray(c1, np.float32) * t
        return np.broadcast_to(g, (self.buf.shape[0], self.buf.shape[1], 3))

    @staticmethod
    def soften(mask: np.ndarray, sigma_px: float) -> np.ndarray:
        """Gaussian-blurred mask (sigma in output pixels): for blush and soft shading."""
        return gaussian(mask, sigma=sigma_px * SS, preserve_range=True).astype(np.float32)

    def image(self) -> np.ndarray:
        """HxWx4 uint8 BGRA, straight alpha."""
        small = cv2.resize(self.buf, (self.w, self.h), interpolation=cv2.INTER_AREA)
        a = small[..., 3:4]
        col = np.divide(small[..., :3], a, out=np.zeros_like(small[..., :3]), where=a > 1e-6)
        out = np.concatenate([np.clip(col, 0, 1), np.clip(a, 0, 1)], 2)
        return (out * 255 + 0.5).astype(np.uint8)


def crop(img: np.ndarray, pad: int = 2) -> tuple[np.ndarray, tuple[int, int]]:
    """(image cropped to its non-transparent pixels plus ``pad``, (x, y) offset of the crop)."""
    ys, xs = np.nonzero(img[..., 3])
    if len(xs) == 0:
        return img[:1, :1], (0, 0)
    x0, y0 = max(0, xs.min() - pad), max(0, ys.min() - pad)
    x1, y1 = min(img.shape[1], xs.max() + 1 + pad), min(img.shape[0], ys.max() + 1 + pad)
    return img[y0:y1, x0:x1], (int(x0), int(y0))


def write_png(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".png", img, [cv2.IMWRITE_PNG_COMPRESSION, 9])
    assert ok
    path.write_bytes(buf.tobytes())


# --- mouths -------------------------------------------------------------------------------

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


# --- characters ---------------------------------------------------------------------------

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


def _shift_mask(m: np.ndarray, dx: float, dy: float) -> np.ndarray:
    """A coverage mask moved by (dx, dy) output pixels (sub-pixel exact at SS scale)."""
    M = np.float32([[1, 0, dx * SS], [0, 1, dy * SS]])
    return cv2.warpAffine(m, M, (m.shape[1], m.shape[0]), flags=cv2.INTER_LINEAR, borderValue=0)


def _y_below(p: Painter, y: float) -> np.ndarray:
    """Coverage of the half-plane below y (output pixels)."""
    yy = (np.arange(p.buf.shape[0], dtype=np.float32) + 0.5) / SS
    return np.broadcast_to(np.clip((yy - y) * SS + 0.5, 0, 1)[:, None], p.buf.shape[:2]).astype(np.float32)


# Mochi: round-faced chibi, inked outlines, soft cel shading.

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
    back = back * (1 - _y_below(p, 440))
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
    p.fill(p.soften(_shift_mask(bangs_m, 0, 10), 1.5) * fm, c["skin_shade"])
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


def preview(b: Built, viseme="Ah", eyes_closed=False) -> np.ndarray:
    """Straight-alpha BGRA of a Built character, for development without writing files."""
    from live2d_sync.render import over, premultiply, unpremultiply
    W, H = b.size
    canvas = np.zeros((H, W, 4), np.float32)
    for name, img, closed in b.layers:
        if img is None:
            m = draw_mouth(b.mouth_style, viseme)
            over(canvas, premultiply(m), b.mouth_anchor[0] - m.shape[1] // 2, b.mouth_anchor[1] - m.shape[0] // 2)
        else:
            over(canvas, premultiply(closed if eyes_closed and closed is not None else img), 0, 0)
    return unpremultiply(canvas)


# Nova: flat vector, no outlines, geometric shapes and hard-edged shadows; headset streamer.

NOVA = dict(
    skin="#8d5a3c", skin_shade="#754529", skin_light="#a46c4b", cheek="#b5604f",
    hair="#2b3566", hair_light="#41508f", brow="#1c2140",
    eye_white="#fff8f0", iris="#1d1b2c", iris_ring="#5b3b2a",
    phones="#ff6b5b", phones_dark="#2b2d42", phones_shade="#e24f42", cushion="#3b3e58",
    hoodie="#f4b942", hoodie_shade="#d99a2b", hoodie_dark="#b97e1f", string="#fff3d9", tee="#2b2d42",
)
NOVA_HEAD = (256, 226)


def build_nova() -> Built:
    c = {k: rgb(v) for k, v in NOVA.items()}
    W = H = 512
    cx, cy = NOVA_HEAD
    face = superellipse(cx, cy, 112, 128, 140, 2.2, 240, 3.0)

    # Back hair: a blunt bob, longer at the front.
    p = Painter(W, H)
    bob = superellipse(cx, cy - 6, 140, 146, 150, 2.5, 240, 2.8)
    cut = np.array([[cx - 200, 0], [cx + 200, 0], [cx + 200, 338], [cx, 322], [cx - 200, 338]], float)
    p.fill(p.mask(bob) * p.mask(cut), c["hair"])
    hair_back = p.image()

    # Body: hoodie, hood folded behind the neck, a dark tee in the neckline.
    p = Painter(W, H)
    body = path(bezier((70, 530), (72, 430), (120, 398), (256, 392)),
                bezier((256, 392), (392, 398), (440, 430), (442, 530)))
    bm = p.mask(body)
    p.fill(bm, c["hoodie"])
    # Flat shading: one hard-edged shadow shape down the right side.
    p.fill(p.mask(path(bezier((330, 398), (420, 420), (446, 470), (446, 530)),
                       np.array([[300, 530], [300, 398]], float))) * bm, c["hoodie_shade"])
    hood = superellipse(cx, 398, 104, 26, 34, 2.4, 160)
    p.fill(p.mask(hood), c["hoodie_dark"])
    neck = np.array([[cx - 34, 320], [cx + 34, 320], [cx + 36, 404], [cx - 36, 404]], float)
    p.fill(p.mask(superellipse(cx, 408, 46, 20, 26, 2.2)), c["tee"])
    p.fill(p.mask(neck), c["skin"])
    p.fill(p.mask(neck) * p.mask(offset_y(face, lambda x: 16 + 0 * x)), c["skin_shade"])
    p.fill(p.mask(neck) * p.mask(np.array([[cx + 8, 320], [cx + 34, 320], [cx + 36, 404], [cx + 14, 404]], float)),
           c["skin_shade"])
    for sign in (-1, 1):
        s0 = (cx + sign * 30, 418)
        string = bezier(s0, (cx + sign * 34, 450), (cx + sign * 28, 480), n=20)
        p.line(string, 5.0, c["string"])
        p.fill(p.mask(superellipse(cx + sign * 28, 488, 5.5, 8, 8, 4.0, 40)), c["phones_dark"])
    body_img = p.image()

    # Head: face, ears (mostly under the headphone cups), jaw shadow.
    p = Painter(W, H)
    for sign in (-1, 1):
        p.fill(p.mask(ellipse(cx + sign * 110, 258, 18, 24)), c["skin_shade"])
    fm = p.mask(face)
    p.fill(fm, c["skin"])
    # Flat style's one light plane: the forehead catches light under the fringe.
    p.fill(p.mask(superellipse(cx - 40, 208, 52, 22, 14, 2.4)) * fm, c["skin_light"], 0.6)
    head = p.image()

    p = Painter(W, H)
    for sign in (-1, 1):
        p.fill(p.mask(ellipse(cx + sign * 70, 312, 20, 11)), c["cheek"], 0.45)
    cheeks = p.image()

    p = Painter(W, H)
    nose = path(bezier((cx - 1, 268), (cx - 3, 282), (cx - 13, 292), (cx - 10, 297)),
                bezier((cx - 10, 297), (cx, 302), (cx + 12, 299), (cx + 13, 293)),
                np.array([[cx + 13, 293], [cx - 1, 268]], float))
    p.fill(p.mask(nose), c["skin_shade"])
    p.fill(p.mask(ellipse(cx - 5, 295, 3.0, 2.0)), c["hair"], 0.55)
    p.fill(p.mask(ellipse(cx + 8, 295, 3.0, 2.0)), c["hair"], 0.55)
    nose_img = p.image()

    # Eyes: almond whites, big dark irises with one hard highlight.
    def eye(p: Painter, ex, ey, sign):
        almond = path(bezier((ex - 24, ey + 2), (ex - 14, ey - 16), (ex + 14, ey - 16), (ex + 24, ey + 0)),
                      bezier((ex + 24, ey + 0), (ex + 12, ey + 14), (ex - 12, ey + 14), (ex - 24, ey + 2)))
        if sign > 0:
            almond = almond.copy()
        am = p.mask(almond)
        p.fill(am, c["eye_white"])
        im = p.mask(ellipse(ex + sign * 2, ey, 13, 14)) * am
        p.fill(im, c["iris_ring"])
        p.fill(p.mask(ellipse(ex + sign * 2, ey, 9.5, 10.5)) * am, c["iris"])
        p.fill(p.mask(ellipse(ex + sign * 2 - 4, ey - 4, 3.6, 3.6)), c["eye_white"])
        lid = bezier((ex - 26, ey + 3), (ex - 14, ey - 18), (ex + 14, ey - 18), (ex + 27, ey + 0), n=50)
        p.line(lid, 4.0, c["brow"], taper=0.4)
        p.line(bezier((ex + sign * 24, ey - 1), (ex + sign * 30, ey - 4), (ex + sign * 33, ey - 10), n=10),
               3.6, c["brow"], taper=0.5)

    def shut(p: Painter, ex, ey, sign):
        lid = bezier((ex - 25, ey + 1), (ex - 12, ey + 12), (ex + 12, ey + 12), (ex + 26, ey + 0), n=50)
        p.line(lid, 4.6, c["brow"], taper=0.4)
        p.line(bezier((ex + sign * 24, ey + 1), (ex + sign * 30, ey - 2), (ex + sign * 33, ey - 8), n=10),
               3.6, c["brow"], taper=0.5)

    eo, es = Painter(W, H), Painter(W, H)
    for sign, ex in ((-1, cx - 50), (1, cx + 50)):
        eye(eo, ex, 256, sign)
        shut(es, ex, 256, sign)
    eyes_img, eyes_closed = eo.image(), es.image()

    p = Painter(W, H)
    for sign in (-1, 1):
        brow = bezier((cx + sign * 26, 224), (cx + sign * 48, 212), (cx + sign * 74, 218), n=24)
        p.line(brow, np.linspace(9, 5, 24), c["brow"])
    brows = p.image()

    # Front hair: a side-swept fringe with a flat highlight band.
    p = Painter(W, H)
    top = superellipse(cx, cy - 4, 122, 140, 140, 2.4, 240)
    top = top[top[:, 1] <= cy]
    top = top[np.argsort(top[:, 0])]
    fringe_edge = path(bezier((cx + 122, cy), (cx + 112, 180), (cx + 70, 150), (cx + 10, 170)),
                       bezier((cx + 10, 170), (cx - 50, 188), (cx - 100, 196), (cx - 112, 250)),
                       np.array([[cx - 112, 250], [cx - 122, cy]], float))
    fringe = np.concatenate([top, fringe_edge])
    hm = p.mask(fringe)
    p.fill(hm, c["hair"])
    band = path(bezier((cx - 96, 140), (cx - 40, 100), (cx + 40, 100), (cx + 96, 132)),
                bezier((cx + 96, 132), (cx + 40, 118), (cx - 40, 120), (cx - 96, 156)))
    p.fill(p.mask(band) * hm, c["hair_light"])
    p.fill(p.mask(np.array([[cx - 40, 176], [cx - 6, 166], [cx - 70, 200], [cx - 96, 210]], float)) * hm,
           c["hair_light"])
    hair_front = p.image()

    # Headset: band over the head, cups over the ears, a boom mic towards the mouth.
    p = Painter(W, H)
    ang = np.linspace(np.radians(192), np.radians(348), 80)
    arc = np.stack([cx + 142 * np.cos(ang), cy + 20 + 150 * np.sin(ang)], 1)
    p.line(arc, 16, c["phones_dark"])
    p.line(arc[6:-6], 6, c["phones"])
    for sign in (-1, 1):
        x = cx + sign * 128
        p.fill(p.mask(superellipse(x + sign * 4, 256, 24, 46, 46, 3.2)), c["phones_dark"])
        p.fill(p.mask(superellipse(x + sign * 12, 256, 20, 40, 40, 3.2)), c["phones"])
        p.fill(p.mask(superellipse(x + sign * 20, 256, 10, 28, 28, 3.2)), c["phones_shade"])
    boom = bezier((cx - 136, 290), (cx - 122, 342), (cx - 90, 350), (cx - 60, 344), n=40)
    p.line(boom, 7, c["phones_dark"])
    p.fill(p.mask(superellipse(cx - 54, 343, 12, 9, 9, 2.6)), c["phones_dark"])
    p.fill(p.mask(superellipse(cx - 52, 343, 7, 5, 5, 2.6)), c["phones"])
    headset = p.image()

    style = MouthStyle(ink=rgb("#3a1518"), inside_top=rgb("#2e0f14"), inside_bottom=rgb("#5a1f26"),
                       teeth=rgb("#fff8f0"), teeth_shade=rgb("#e8d9cc"), tongue=rgb("#d9616b"),
                       tongue_shade=rgb("#b84955"), lips=rgb("#6e3630"), lip_light=rgb("#8a4a42"),
                       lip_dark=rgb("#552522"), scale=0.9)
    return Built(
        name="nova", display_name="Nova",
        description="Flat vector streamer with a blunt bob and a boom-mic headset; no outlines, hard shadows.",
        size=(W, H),
        layers=[("hair_back", hair_back, None), ("body", body_img, None), ("head", head, None),
                ("cheeks", cheeks, None), ("nose", nose_img, None), ("mouth", None, None),
                ("eyes", eyes_img, eyes_closed), ("brows", brows, None), ("hair_front", hair_front, None),
                ("headset", headset, None)],
        mouth_style=style, mouth_anchor=(cx, 324), blink=dict(interval_ms=4200, jitter_ms=2400, duration_ms=130))


# --- writing ------------------------------------------------------------------------------

def _file_name(viseme: str) -> str:
    return viseme.lower().replace("-", "_") + ".png"


def write_character(b: Built, out_dir: Path) -> Path:
    """Write layers, mouths, character.toml and sheet.png for ``b`` into ``out_dir``."""
    from live2d_sync.character import load_character
    from live2d_sync.plot import contact_sheet
    from live2d_sync.visemes import CANONICAL

    out_dir.mkdir(parents=True, exist_ok=True)
    for old in list(out_dir.glob("layers/*.png")) + list(out_dir.glob("mouths/*.png")):
        old.unlink()  # a renamed layer must not leave its old file behind
    lines = [
        "# Drawn by scripts/make_art.py; edit that script rather than the PNGs.",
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


BUILDERS = {"mochi": build_mochi, "nova": build_nova}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("names", nargs="*",
                    help=f"characters to draw (default all: {', '.join(BUILDERS)})")
    ap.add_argument("-o", "--out", default=str(ROOT / "art"), help="art folder (default: the repo's art/)")
    args = ap.parse_args(argv)
    for n in args.names or list(BUILDERS):
        if n not in BUILDERS:
            ap.error(f"unknown character {n!r} (choose from {', '.join(BUILDERS)})")
        d = write_character(BUILDERS[n](), Path(args.out) / n)
        size_kb = sum(f.stat().st_size for f in d.rglob("*.png")) / 1024
        print(f"wrote {d} ({size_kb:.0f} KB of PNG)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
