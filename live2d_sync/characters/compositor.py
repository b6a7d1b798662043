"""Compositing characters, and rendering viseme tracks to video or PNG sequences.

This is the one compositor: the live server and the offline renderer both draw through
:class:`Compositor`, so what a streamer previews offline is what viewers see live.

Images are HxWx4 uint8 BGRA with straight alpha at the boundary; inside, layers are blended
premultiplied in float32, the only way "over" stays correct at half-transparent edges (blending
straight colours darkens or tints anti-aliased rims).
"""
from __future__ import annotations

import math
import os
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from live2d_sync.characters.character import Character, Sprite

VIDEO_ALPHA_SUFFIXES = {".webm", ".mov"}
VIDEO_SUFFIXES = {".mp4", ".mkv", ".m4v"} | VIDEO_ALPHA_SUFFIXES
# Broadcast chroma-key green: what a streamer keys out when the video has no alpha.
DEFAULT_BACKGROUND = "#00b140"
# Renders shorter than this finish before a progress bar would tell anyone anything.
PROGRESS_MIN_FRAMES = 240


class RenderError(ValueError):
    """A render that cannot be done; the message names the file and the problem."""


# --- alpha compositing --------------------------------------------------------------------

def premultiply(bgra: np.ndarray, opacity: float = 1.0) -> np.ndarray:
    """HxWx4 uint8 straight -> HxWx4 float32 premultiplied, 0..1."""
    f = bgra.astype(np.float32) * (1.0 / 255.0)
    a = f[..., 3:4] * opacity
    return np.concatenate([f[..., :3] * a, a], axis=2)


def unpremultiply(p: np.ndarray) -> np.ndarray:
    """HxWx4 float32 premultiplied -> HxWx4 uint8 straight; fully transparent pixels are 0."""
    a = p[..., 3:4]
    rgb = np.divide(p[..., :3], a, out=np.zeros_like(p[..., :3]), where=a > 1e-6)
    out = np.concatenate([np.clip(rgb, 0.0, 1.0), np.clip(a, 0.0, 1.0)], axis=2)
    return (out * 255.0 + 0.5).astype(np.uint8)


def over(dst: np.ndarray, src: np.ndarray, x: int, y: int) -> None:
    """Blend premultiplied ``src`` over premultiplied ``dst`` in place, top-left at (x, y).

    Parts of ``src`` outside ``dst`` are clipped.
    """
    H, W = dst.shape[:2]
    h, w = src.shape[:2]
    x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + w, W), min(y + h, H)
    if x0 >= x1 or y0 >= y1:
        return
    s = src[y0 - y:y1 - y, x0 - x:x1 - x]
    d = dst[y0:y1, x0:x1]
    d *= 1.0 - s[..., 3:4]
    d += s


def resize_premultiplied(p: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """Resize a premultiplied image to (width, height): area when shrinking, cubic growing.

    Resampling premultiplied values keeps transparent pixels' colour out of the edges.
    """
    import cv2
    if (p.shape[1], p.shape[0]) == size:
        return p
    shrink = size[0] < p.shape[1]
    out = cv2.resize(p, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
    # Cubic overshoots; a premultiplied pixel must keep colour <= alpha <= 1.
    np.clip(out, 0.0, 1.0, out=out)
    np.minimum(out[..., :3], out[..., 3:4], out=out[..., :3])
    return out


def parse_color(text: str) -> tuple[int, int, int]:
    """'#rrggbb', 'rrggbb' or a few names -> (b, g, r)."""
    names = {"green": DEFAULT_BACKGROUND, "white": "#ffffff", "black": "#000000",
             "blue": "#0047bb", "magenta": "#ff00ff", "gray": "#808080", "grey": "#808080"}
    t = names.get(text.strip().lower(), text.strip()).lstrip("#")
    if len(t) == 3:
        t = "".join(c * 2 for c in t)
    if len(t) != 6 or any(c not in "0123456789abcdefABCDEF" for c in t):
        raise RenderError(f"bad colour {text!r}: use #rrggbb or one of {', '.join(names)}")
    r, g, b = (int(t[i:i + 2], 16) for i in (0, 2, 4))
    return b, g, r


def flatten(bgra: np.ndarray, background_bgr: tuple[int, int, int]) -> np.ndarray:
    """HxWx4 BGRA straight over an opaque colour -> HxWx3 uint8 BGR."""
    a = bgra[..., 3:4].astype(np.float32) * (1.0 / 255.0)
    bg = np.asarray(background_bgr, np.float32)
    return (bgra[..., :3].astype(np.float32) * a + bg * (1.0 - a) + 0.5).astype(np.uint8)


# --- blink schedule -----------------------------------------------------------------------

def _unit_hash(seed: int, i: int, salt: int) -> float:
    """Deterministic uniform [0, 1) from integers (splitmix64), random access in O(1)."""
    z = (seed * 0x9E3779B97F4A7C15 + i * 0xBF58476D1CE4E5B9 + salt * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & 0xFFFFFFFFFFFFFFFF
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & 0xFFFFFFFFFFFFFFFF
    z ^= z >> 31
    return (z >> 11) / float(1 << 53)


def blink_intervals_ms(blink, slot: int) -> list[tuple[float, float]]:
    """[(start_ms, end_ms)] of the blink (and double blink) of one schedule slot."""
    if blink.interval_ms <= 0:
        return []
    # One blink per slot, near the middle: never at t=0, and slots never overlap.
    start = (slot + 0.5) * blink.interval_ms + (_unit_hash(blink.seed, slot, 1) - 0.5) * blink.jitter_ms
    out = [(start, start + blink.duration_ms)]
    if _unit_hash(blink.seed, slot, 2) < blink.double_chance:
        second = start + 2.0 * blink.duration_ms
        out.append((second, second + blink.duration_ms * 0.8))
    return out


# --- the compositor -----------------------------------------------------------------------

class Compositor:
    """Draws a character in any mouth state; each distinct state is composited once.

    ``mouth_set`` says how bare viseme names are read (names like D and F mean different shapes
    in the canonical and Rhubarb sets); None reads canonical first, then Rhubarb, then Preston
    Blair. Pass the track's mouth set, or a qualified name like ``"rhubarb:D"``.
    """

    def __init__(self, character: Character, mouth_set: str | None = None):
        self.character = character
        self.mouth_set = mouth_set
        cw, ch = character.canvas_size
        self.size: tuple[int, int] = (max(1, round(cw * character.scale)), max(1, round(ch * character.scale)))
        self._layers = [(l, premultiply(l.image, l.opacity) if l.image is not None else None,
                         premultiply(l.closed_image, l.opacity) if l.closed_image is not None else None)
                        for l in character.layers]
        self._mouths: dict[tuple, tuple[np.ndarray, int, int]] = {}
        self._rgba: dict[tuple, np.ndarray] = {}
        self._png: dict[tuple, bytes] = {}
        self._stack_cache: dict[bool, tuple] = {}

    # -- states --

    def sprite(self, viseme: str, mouth_set: str | None = None) -> Sprite:
        return self.character.resolve(viseme, mouth_set if mouth_set is not None else self.mouth_set)

    def state(self, viseme: str, eyes_closed: bool = False, mouth_set: str | None = None) -> tuple:
        """The cache key of a frame: (mouth sprite key, eyes closed). Equal keys, equal images."""
        eyes = bool(eyes_closed) and self.character.has_blink
        return self.sprite(viseme, mouth_set).key, eyes

    def compose(self, viseme: str, eyes_closed: bool = False, mouth_set: str | None = None) -> np.ndarray:
        """HxWx4 uint8 BGRA straight alpha, H, W = size[1], size[0]. Read-only (it is cached)."""
        key = self.state(viseme, eyes_closed, mouth_set)
        img = self._rgba.get(key)
        if img is None:
            img = self._draw(self.sprite(viseme, mouth_set), key[1])
            img.flags.writeable = False
            self._rgba[key] = img
        return img

    def compose_png(self, viseme: str, eyes_closed: bool = False, mouth_set: str | None = None) -> bytes:
        """PNG (with alpha) of :meth:`compose`, encoded once per state."""
        key = self.state(viseme, eyes_closed, mouth_set)
        data = self._png.get(key)
        if data is None:
            import cv2
            ok, buf = cv2.imencode(".png", self.compose(viseme, eyes_closed, mouth_set),
                                   [cv2.IMWRITE_PNG_COMPRESSION, 6])
            if not ok:
                raise RenderError("PNG encoding failed")
            data = buf.tobytes()
            self._png[key] = data
        return data

    def eyes_closed_at(self, t_ms: float) -> bool:
        """Whether the eyes are shut at ``t_ms`` under the character's blink schedule.

        Pure function of time and the character, so every viewer, and every re-render, blinks
        at the same moments.
        """
        b = self.character.blink
        if b.interval_ms <= 0 or not self.character.has_blink:
            return False
        slot = math.floor(t_ms / b.interval_ms)
        for s in (slot - 1, slot, slot + 1):
            for start, end in blink_intervals_ms(b, s):
                if start <= t_ms < end:
                    return True
        return False

    def mouth_thumbnail(self, viseme: str, size_px: int = 96, mouth_set: str | None = None,
                        margin: float = 1.6) -> np.ndarray:
        """size_px x size_px x 4 BGRA crop of the composed face around the mouth."""
        img = self.compose(viseme, False, mouth_set)
        x, y, half = self.mouth_box(margin)
        H, W = img.shape[:2]
        # Pad with transparency so a mouth near the canvas edge still gets a centred square.
        pad = np.zeros((H + 2 * half, W + 2 * half, 4), np.uint8)
        pad[half:half + H, half:half + W] = img
        crop = pad[y:y + 2 * half, x:x + 2 * half]
        p = resize_premultiplied(premultiply(crop), (size_px, size_px))
        return unpremultiply(p)

    def mouth_box(self, margin: float = 1.6) -> tuple[int, int, int]:
        """(centre x, centre y, half side) in output pixels of a square framing every mouth.

        Sized from the sprites' visible pixels, not their canvases, which are often padded.
        """
        c = self.character
        ax, ay = c.mouth_anchor
        reach = 4.0
        for sp in c.mouths.values():
            ys, xs = np.nonzero(sp.image[..., 3] > 8)
            if len(xs) == 0:
                continue
            h, w = sp.image.shape[:2]
            dx = np.array([xs.min(), xs.max() + 1]) - w / 2
            dy = np.array([ys.min(), ys.max() + 1]) - h / 2
            reach = max(reach, float(np.abs(dx * c.mouth_scale + sp.offset[0]).max()),
                        float(np.abs(dy * c.mouth_scale + sp.offset[1]).max()))
        s = c.scale
        return round(ax * s), round(ay * s), max(4, int(math.ceil(reach * margin * s)))

    # -- drawing --

    def _mouth(self, sp: Sprite) -> tuple[np.ndarray, int, int]:
        """(premultiplied sprite at canvas scale, x, y of its top-left on the canvas)."""
        hit = self._mouths.get(sp.key)
        if hit is None:
            c = self.character
            p = premultiply(sp.image)
            if c.mouth_scale != 1.0:
                h, w = sp.image.shape[:2]
                p = resize_premultiplied(p, (max(1, round(w * c.mouth_scale)), max(1, round(h * c.mouth_scale))))
            x = round(c.mouth_anchor[0] + sp.offset[0] - p.shape[1] / 2)
            y = round(c.mouth_anchor[1] + sp.offset[1] - p.shape[0] / 2)
            hit = self._mouths[sp.key] = (p, x, y)
        return hit

    def _stacks(self, eyes_closed: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(below mouth, above mouth, both premultiplied, both as straight uint8) for one eye state.

        Every state of one eye state differs only where the mouth is, so these are built once
        and each new mouth is blended inside its own rectangle only.
        """
        hit = self._stack_cache.get(eyes_closed)
        if hit is None:
            cw, ch = self.character.canvas_size
            below = np.zeros((ch, cw, 4), np.float32)
            above = np.zeros((ch, cw, 4), np.float32)
            dst = below
            for layer, img, closed in self._layers:
                if layer.is_mouth:
                    dst = above
                    continue
                src = closed if eyes_closed and closed is not None else img
                over(dst, src, layer.offset[0], layer.offset[1])
            both = below * (1.0 - above[..., 3:4]) + above
            hit = self._stack_cache[eyes_closed] = (below, above, both, unpremultiply(both))
        return hit

    def _draw(self, sp: Sprite, eyes_closed: bool) -> np.ndarray:
        below, above, both, both_u8 = self._stacks(eyes_closed)
        m, x, y = self._mouth(sp)
        H, W = below.shape[:2]
        x0, y0, x1, y1 = max(x, 0), max(y, 0), min(x + m.shape[1], W), min(y + m.shape[0], H)
        if self.size != (W, H):
            canvas = both.copy()
            if x0 < x1 and y0 < y1:
                region = below[y0:y1, x0:x1].copy()
                over(region, m, x - x0, y - y0)
                a = above[y0:y1, x0:x1]
                canvas[y0:y1, x0:x1] = region * (1.0 - a[..., 3:4]) + a
            return unpremultiply(resize_premultiplied(canvas, self.size))
        out = both_u8.copy()
        if x0 < x1 and y0 < y1:
            region = below[y0:y1, x0:x1].copy()
            over(region, m, x - x0, y - y0)
            a = above[y0:y1, x0:x1]
            out[y0:y1, x0:x1] = unpremultiply(region * (1.0 - a[..., 3:4]) + a)
        return out


# --- rendering tracks ---------------------------------------------------------------------

@dataclass(frozen=True)
class RenderResult:
    path: Path
    n_frames: int
    fps: float
    has_audio: bool
    n_states: int           # distinct images composited


def _frames_of(track: Any) -> tuple[list[str], list[float] | None]:
    """(viseme names, frame centre times in ms or None) from a Track or a list of names."""
    frames = list(getattr(track, "frames", track))
    if all(isinstance(f, str) for f in frames):
        return frames, None
    return [f.viseme for f in frames], [float(f.t_ms) for f in frames]


def output_kind(out: str | Path) -> str:
    """'png' (a folder), 'video' or 'video-alpha', from the output path."""
    p = Path(out)
    s = str(out)
    if s.endswith(("/", os.sep)) or p.is_dir() or p.suffix == "":
        return "png"
    suffix = p.suffix.lower()
    if suffix in VIDEO_ALPHA_SUFFIXES:
        return "video-alpha"
    if suffix in VIDEO_SUFFIXES:
        return "video"
    raise RenderError(f"{out}: unknown output type {p.suffix!r} (use .mp4 or .mkv for video, "
                      f".webm or .mov for video with transparency, or a folder for PNG frames)")


def render_track(track: Any, character: Character, out: str | Path, *, fps: float | None = None,
                 audio: str | Path | None = None, mouth_set: str | None = None,
                 background: str | None = None, progress: bool | None = None,
                 blink: bool = True) -> RenderResult:
    """Render a viseme track with ``character`` to ``out``.

    ``track`` is an engine Track (``.frames`` with ``.viseme``/``.t_ms``, ``.fps``,
    ``.mouth_set``, ``.sound_file``) or a list of viseme names, one per frame (then ``fps`` is
    required). ``out``: ``.mp4``/``.mkv`` (H.264 + AAC, flattened onto ``background``),
    ``.webm`` (VP9 with alpha + Opus), ``.mov`` (ProRes 4444 with alpha + AAC), or a folder
    (``frame_000000.png`` ...). Audio (``audio``, else the track's sound file) is muxed into
    videos; frame k shows the viseme of frame k over [k/fps, (k+1)/fps).
    """
    names, times = _frames_of(track)
    fps = fps if fps is not None else getattr(track, "fps", None)
    if not fps or fps <= 0:
        raise RenderError("fps is required (and must be positive) to render a list of visemes")
    if mouth_set is None:
        mouth_set = getattr(track, "mouth_set", None)
    if audio is None:
        audio = getattr(track, "sound_file", None) or None
    if times is None:
        times = [(k + 0.5) * 1000.0 / fps for k in range(len(names))]
    if not names:
        raise RenderError("the track has no frames")
    comp = Compositor(character, mouth_set=mouth_set)
    # Resolve names up front so a bad viseme fails before any file is written.
    states = [comp.state(n, blink and comp.eyes_closed_at(t)) for n, t in zip(names, times)]
    kind = output_kind(out)
    out = Path(out)
    if progress is None:
        progress = len(names) >= PROGRESS_MIN_FRAMES and sys.stderr.isatty()
    from tqdm import tqdm
    bar = tqdm(total=len(names), unit="frame", desc=f"render {out.name}", disable=not progress,
               file=sys.stderr, leave=False)
    by_state = {st: (n, t) for st, n, t in zip(states, names, times)}
    try:
        if kind == "png":
            _write_pngs(comp, out, states, by_state, bar)
            has_audio = False
        else:
            has_audio = _write_video(comp, out, states, by_state, fps, audio, kind == "video-alpha",
                                     parse_color(background or DEFAULT_BACKGROUND), bar)
    finally:
        bar.close()
    return RenderResult(out, len(names), fps, has_audio, len(set(states)))


def _state_image(comp: Compositor, st, by_state) -> np.ndarray:
    n, _ = by_state[st]
    return comp.compose(n, st[1])


def _write_pngs(comp, out: Path, states, by_state, bar) -> None:
    out.mkdir(parents=True, exist_ok=True)
    for old in out.glob("frame_*.png"):
        # A shorter re-render must not leave the previous render's tail frames behind.
        old.unlink()
    for k, st in enumerate(states):
        n, _ = by_state[st]
        (out / f"frame_{k:06d}.png").write_bytes(comp.compose_png(n, st[1]))
        bar.update(1)


def _even(n: int) -> int:
    return n + (n & 1)


def _write_video(comp, out: Path, states, by_state, fps, audio, alpha, bg, bar) -> bool:
    import av
    from fractions import Fraction
    if audio is not None and not Path(audio).is_file():
        raise RenderError(f"{audio}: no such audio file")
    out.parent.mkdir(parents=True, exist_ok=True)
    suffix = out.suffix.lower()
    w, h = comp.size
    # 4:2:0 chroma needs even sides; pad with transparent (or background) pixels.
    W, H = _even(w), _even(h)
    rate = Fraction(fps).limit_denominator(1001)
    container = av.open(str(out), mode="w")
    try:
        if suffix == ".webm":
            vs = container.add_stream("libvpx-vp9", rate=rate)
            vs.pix_fmt = "yuva420p"
            vs.options = {"crf": "30", "b": "0", "deadline": "good", "cpu-used": "4", "row-mt": "1"}
            audio_codec = "libopus"
        elif suffix == ".mov":
            vs = container.add_stream("prores_ks", rate=rate)
            vs.pix_fmt = "yuva444p10le"
            vs.options = {"profile": "4444"}
            audio_codec = "aac"
        else:
            vs = container.add_stream("libx264", rate=rate)
            vs.pix_fmt = "yuv420p"
            vs.options = {"crf": "20", "preset": "medium", "tune": "animation"}
            audio_codec = "aac"
        vs.width, vs.height = W, H
        vs.time_base = Fraction(1, 1) / rate
        audio_packets = _encode_audio(container, audio, audio_codec) if audio is not None else None
        frames: dict = {}
        ai = 0
        for k, st in enumerate(states):
            img = frames.get(st)
            if img is None:
                src = _state_image(comp, st, by_state)
                if alpha:
                    img = np.zeros((H, W, 4), np.uint8)
                    img[:h, :w] = src
                else:
                    img = np.empty((H, W, 3), np.uint8)
                    img[:] = bg
                    img[:h, :w] = flatten(src, bg)
                frames[st] = img
            vf = av.VideoFrame.from_ndarray(img, format="bgra" if alpha else "bgr24")
            vf.pts = k
            for p in vs.encode(vf):
                container.mux(p)
            # Interleave audio as video advances, so the muxer never buffers a whole stream.
            if audio_packets is not None:
                t_s = (k + 1) / fps
                while ai < len(audio_packets) and audio_packets[ai][0] <= t_s:
                    container.mux(audio_packets[ai][1])
                    ai += 1
            bar.update(1)
        for p in vs.encode():
            container.mux(p)
        if audio_packets is not None:
            for _, p in audio_packets[ai:]:
                container.mux(p)
    except av.FFmpegError as e:
        raise RenderError(f"{out}: encoding failed ({e})") from None
    finally:
        container.close()
    return audio_packets is not None


def _encode_audio(container, audio: str | Path, codec: str) -> list:
    """Decode ``audio`` (any format FFmpeg reads) and encode it for ``container``.

    Returns [(time_s, packet)] in order; speech audio is small next to the video, so holding
    its packets lets the video loop interleave them. PyAV's encoder resamples and re-chunks
    decoded frames to what the codec wants.
    """
    import av
    try:
        src = av.open(str(audio))
    except (av.FFmpegError, OSError) as e:
        raise RenderError(f"{audio}: not readable audio ({e})") from None
    packets = []
    try:
        if not src.streams.audio:
            raise RenderError(f"{audio}: has no audio stream")
        ins = src.streams.audio[0]
        in_rate = ins.codec_context.sample_rate or 48000
        # Opus only runs at 48 kHz; AAC keeps common rates as they are.
        rate = in_rate if codec == "aac" and in_rate in (16000, 22050, 24000, 32000, 44100, 48000) else 48000
        stream = container.add_stream(codec, rate=rate)
        stream.layout = "stereo" if (ins.codec_context.channels or 1) >= 2 else "mono"
        stream.bit_rate = 128000 if stream.layout.name == "stereo" else 96000
        for frame in src.decode(ins):
            frame.pts = None
            packets.extend(stream.encode(frame))
        packets.extend(stream.encode(None))
    except av.FFmpegError as e:
        raise RenderError(f"{audio}: audio could not be encoded ({e})") from None
    finally:
        src.close()
    return [(float(p.pts * p.time_base) if p.pts is not None else 0.0, p) for p in packets]
