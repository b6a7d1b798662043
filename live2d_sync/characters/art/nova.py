"""Nova: flat vector, no outlines, geometric shapes and hard-edged shadows; headset streamer."""
from __future__ import annotations

import numpy as np

from .paint import Painter, bezier, ellipse, offset_y, path, rgb, superellipse
from .mouths import MouthStyle
from .build import Built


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
