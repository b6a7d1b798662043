"""Drawing primitives for the shipped art: polygons filled with OpenCV at ``SS`` times the
final resolution into a premultiplied float canvas, then shrunk with area interpolation, so
edges come out smooth and half-transparent rims keep their colour."""
from __future__ import annotations

import math
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from skimage.filters import gaussian


SS = 4                 # supersampling factor
SHIFT = 4              # fixed-point bits for OpenCV polygon coordinates (1/16 px at SS scale)


def rgb(hexcode: str) -> tuple[float, float, float]:
    """'#rrggbb' -> (b, g, r) in 0..1, OpenCV's channel order."""
    h = hexcode.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) / 255.0 for i in (0, 2, 4))
    return b, g, r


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
