"""Compositing (alpha correctness, caching, blinks) and rendering tracks to video and PNGs."""
from __future__ import annotations

import sys
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
import soundfile as sf

from live2d_sync.characters.character import load_character
from live2d_sync.characters.compositor import Compositor, RenderError, render_track

ROOT = Path(__file__).resolve().parents[1]


def _write(path: Path, img: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), img)


@pytest.fixture
def glass(tmp_path) -> Path:
    """Canvas 40x20: left half an opaque blue square under a half-transparent red band, right
    half nothing but the same band; the top rows are fully transparent everywhere."""
    d = tmp_path / "glass"
    blue = np.zeros((12, 20, 4), np.uint8)
    blue[:] = (255, 0, 0, 255)
    red = np.zeros((12, 40, 4), np.uint8)
    red[:] = (0, 0, 255, 128)
    mouth = np.zeros((4, 4, 4), np.uint8)
    mouth[1:3, 1:3] = (0, 255, 0, 255)
    _write(d / "blue.png", blue)
    _write(d / "red.png", red)
    _write(d / "m.png", mouth)
    closed = mouth.copy()
    closed[1:3, 1:3] = (0, 128, 0, 255)
    _write(d / "m2.png", closed)
    (d / "character.toml").write_text("""
[canvas]
width = 40
height = 20
[mouth]
anchor = [30, 4]
[[layers]]
name = "blue"
file = "blue.png"
offset = [0, 8]
[[layers]]
name = "red"
file = "red.png"
offset = [0, 8]
[[layers]]
name = "mouth"
mouth = true
[mouths]
Neutral = "m.png"
Ah = "m2.png"
""")
    return d


def test_transparent_stays_transparent_and_half_alpha_blends_by_alpha(glass):
    img = Compositor(load_character(glass)).compose("Neutral")
    assert img.shape == (20, 40, 4) and img.dtype == np.uint8
    # Nothing drawn: fully transparent, colour zero (no stray colour to fringe when scaled).
    assert (img[0:4, 0:20] == 0).all()
    # Half-transparent red over opaque blue: opaque, half of each.
    b, g, r, a = (int(v) for v in img[12, 5])
    assert a == 255 and abs(r - 128) <= 1 and abs(b - 127) <= 1 and g == 0
    # Half-transparent red over nothing: stays half transparent, and stays pure red (straight alpha).
    b, g, r, a = (int(v) for v in img[12, 30])
    assert a == 128 and (b, g, r) == (0, 0, 255)


def test_scaled_output_keeps_edges_clean(glass):
    toml = glass / "character.toml"
    toml.write_text(toml.read_text().replace("height = 20", "height = 20\nscale = 0.8"))
    comp = Compositor(load_character(glass))
    assert comp.size == (32, 16)
    img = comp.compose("Neutral")
    assert img.shape == (16, 32, 4)
    assert (img[0:2, 0:16] == 0).all()
    # The right half (red band over nothing) keeps pure red wherever it has any alpha: resampling
    # straight colours would pull in the black of the transparent pixels above it.
    right = img[5:, 17:]
    has = right[..., 3] > 0
    assert has.any() and (right[has][:, 2] == 255).all() and (right[has][:, :2] == 0).all()


@pytest.mark.parametrize("name", ["mochi", "nova"])
def test_compose_equals_stacking_every_layer_in_order(name):
    """Composing only the mouth's rectangle over cached stacks must give the full stack."""
    from live2d_sync.characters.compositor import over, premultiply, unpremultiply
    c = load_character(name)
    comp = Compositor(c)
    for v, closed in (("Ah", False), ("W-Oo", True), ("M", False)):
        acc = np.zeros((c.canvas_size[1], c.canvas_size[0], 4), np.float32)
        for layer in c.layers:
            if layer.is_mouth:
                sp = c.resolve(v)
                h, w = sp.image.shape[:2]
                over(acc, premultiply(sp.image), round(c.mouth_anchor[0] - w / 2), round(c.mouth_anchor[1] - h / 2))
            else:
                img = layer.closed_image if closed and layer.closed_image is not None else layer.image
                over(acc, premultiply(img, layer.opacity), *layer.offset)
        diff = np.abs(unpremultiply(acc).astype(int) - comp.compose(v, closed).astype(int))
        assert diff.max() <= 1, (v, closed, diff.max())


def test_states_are_cached_and_names_of_every_set_share_a_state():
    comp = Compositor(load_character("mochi"))
    a = comp.compose("Ah")
    assert comp.compose("Ah") is a
    assert comp.compose("AI") is a                 # Preston Blair name, same sprite
    assert comp.compose("D", mouth_set="rhubarb") is a   # Rhubarb D is the wide open mouth
    assert comp.compose("D") is not a              # canonical D is not
    assert comp.compose("Ah", eyes_closed=True) is not a
    with pytest.raises(ValueError):
        a[0, 0, 0] = 1                             # cached images are read-only
    png = comp.compose_png("Ah")
    assert comp.compose_png("AI") is png
    decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert decoded.shape == a.shape and (decoded == a).all()


def test_every_viseme_of_every_set_composes_to_a_distinct_enough_image():
    for name in ("mochi", "nova"):
        comp = Compositor(load_character(name))
        imgs = {v: comp.compose(v) for v in ("Neutral", "Ah", "D", "Ee", "F", "L", "M", "Oh", "R", "S", "Uh", "W-Oo")}
        keys = list(imgs)
        for i, a in enumerate(keys):
            for b in keys[i + 1:]:
                assert not np.array_equal(imgs[a], imgs[b]), (name, a, b)
        for s, names in (("rhubarb", "XABCDEFGH"), ("preston-blair", ["rest", "MBP", "FV", "L", "WQ", "O", "U", "E", "AI", "etc"])):
            for n in names:
                assert comp.compose(n, mouth_set=s).shape == (512, 512, 4)


def test_blinks_are_deterministic_brief_and_regular():
    c = load_character("mochi")
    a, b = Compositor(c), Compositor(load_character("mochi"))
    t = np.arange(0, 120000, 10.0)
    closed = np.array([a.eyes_closed_at(x) for x in t])
    assert (closed == np.array([b.eyes_closed_at(x) for x in t])).all()
    assert not closed[t < 500].any()                      # never blinks the moment a video starts
    edges = np.diff(np.concatenate([[0], closed.astype(int), [0]]))
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    runs_ms = (ends - starts) * 10
    assert 20 <= len(starts) <= 60                        # ~one blink per 3.8 s, some doubled
    assert runs_ms.max() <= c.blink.duration_ms + 10
    assert closed.mean() < 0.1
    # Other characters blink on their own schedule.
    n = Compositor(load_character("nova"))
    assert (closed != np.array([n.eyes_closed_at(x) for x in t])).any()


def _tone(path: Path, seconds: float, sr: int = 16000) -> Path:
    t = np.arange(int(seconds * sr)) / sr
    x = 0.3 * np.sin(2 * np.pi * 220 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 3 * t))
    sf.write(str(path), x.astype(np.float32), sr)
    return path


SEQ = ["Neutral", "M", "Ah", "Ah", "Oh", "W-Oo", "Ee", "S", "F", "L", "D", "R", "Uh", "Neutral"] * 3  # 42 frames


def _probe(path: Path) -> dict:
    with av.open(str(path)) as c:
        v = c.streams.video[0]
        info = {"codec": v.codec_context.name, "audio": [s.codec_context.name for s in c.streams.audio],
                "size": (v.width, v.height), "rate": float(v.average_rate), "meta": dict(v.metadata)}
        info["frames"] = sum(1 for _ in c.decode(video=0))
    return info


def test_mp4_has_every_frame_and_the_audio(tmp_path):
    wav = _tone(tmp_path / "a.wav", len(SEQ) / 24)
    res = render_track(SEQ, load_character("mochi"), tmp_path / "out.mp4", fps=24, audio=wav)
    info = _probe(res.path)
    assert info["codec"] == "h264" and info["audio"] == ["aac"]
    assert info["frames"] == len(SEQ) and info["rate"] == 24 and info["size"] == (512, 512)
    assert res.has_audio and res.n_frames == len(SEQ)
    comp = Compositor(load_character("mochi"))
    states = {(v, comp.eyes_closed_at((k + 0.5) * 1000 / 24)) for k, v in enumerate(SEQ)}
    assert res.n_states == len(states)          # each distinct state composited once


def test_mp4_frames_show_the_visemes_in_order(tmp_path):
    seq = ["M"] * 6 + ["Ah"] * 6 + ["M"] * 6
    res = render_track(seq, load_character("nova"), tmp_path / "o.mp4", fps=12, background="#ffffff")
    comp = Compositor(load_character("nova"))
    with av.open(str(res.path)) as c:
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
    assert len(frames) == 18

    def dist(frame, v):
        ref = comp.compose(v).astype(np.float32)
        a = ref[..., 3:] / 255
        flat = ref[..., :3] * a + 255 * (1 - a)
        return np.abs(frame.astype(np.float32) - flat).mean()
    for k, v in enumerate(seq):
        other = "Ah" if v == "M" else "M"
        assert dist(frames[k], v) < dist(frames[k], other), k


def test_webm_keeps_transparency_and_has_audio(tmp_path):
    wav = _tone(tmp_path / "a.wav", 1.0)
    res = render_track(["Ah"] * 12 + ["M"] * 12, load_character("mochi"), tmp_path / "o.webm", fps=24, audio=wav)
    info = _probe(res.path)
    assert info["codec"] == "vp9" and info["audio"] == ["opus"] and info["frames"] == 24
    assert info["meta"].get("alpha_mode") == "1"
    # FFmpeg's native VP9 decoder drops alpha; libvpx reads the alpha side data.
    with av.open(str(res.path)) as c:
        dec = av.codec.CodecContext.create("libvpx-vp9", "r")
        frame = next(f for p in c.demux(c.streams.video[0]) for f in dec.decode(p))
        bgra = frame.to_ndarray(format="bgra")
    assert bgra[0, 0, 3] == 0 and bgra[256, 256, 3] == 255


def test_png_sequence_has_one_transparent_png_per_frame(tmp_path):
    out = tmp_path / "frames"
    out.mkdir()
    (out / "frame_000099.png").write_bytes(b"stale")
    res = render_track(SEQ[:10], load_character("mochi"), str(out) + "/", fps=30)
    files = sorted(out.glob("frame_*.png"))
    assert len(files) == 10 and res.n_frames == 10
    comp = Compositor(load_character("mochi"))
    for k, f in enumerate(files):
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        assert img.shape == (512, 512, 4) and img[0, 0, 3] == 0
        expected = comp.compose(SEQ[k], comp.eyes_closed_at((k + 0.5) * 1000 / 30))
        assert (img == expected).all()


def test_bad_outputs_and_tracks_are_clear_errors(tmp_path):
    c = load_character("mochi")
    with pytest.raises(RenderError, match="unknown output type"):
        render_track(["Ah"], c, tmp_path / "o.avi2", fps=24)
    with pytest.raises(RenderError, match="no such audio"):
        render_track(["Ah"], c, tmp_path / "o.mp4", fps=24, audio=tmp_path / "missing.wav")
    with pytest.raises(ValueError, match="unknown viseme 'Zz'"):
        render_track(["Ah", "Zz"], c, tmp_path / "o.mp4", fps=24)
    assert not (tmp_path / "o.mp4").exists()


def test_cli_render_json_track_and_errors(tmp_path, capsys):
    import argparse

    from live2d_sync.characters import cli as cli_art
    wav = _tone(tmp_path / "speech.wav", 1.0)
    (tmp_path / "speech.json").write_text(
        '{"metadata": {"soundFile": "speech.wav", "duration": 1.00}, "mouthCues": ['
        '{"start": 0.0, "end": 0.3, "value": "X"}, {"start": 0.3, "end": 0.7, "value": "D"},'
        '{"start": 0.7, "end": 1.0, "value": "A"}]}')
    p = argparse.ArgumentParser()
    cli_art.add_commands(p.add_subparsers())
    args = p.parse_args(["render", str(tmp_path / "speech.json"), "-o", str(tmp_path / "s.mp4"), "-q"])
    assert args.func(args) == 0
    info = _probe(tmp_path / "s.mp4")
    assert info["frames"] == 24 and info["audio"] == ["aac"]
    args = p.parse_args(["render", str(wav), "-o", str(tmp_path / "s.mp4"), "--character", "nobody"])
    assert args.func(args) == 2
    err = capsys.readouterr().err
    assert "unknown character 'nobody'" in err and "Traceback" not in err


def test_art_commands_register_without_importing_heavy_modules():
    import subprocess
    code = ("import argparse, sys; from live2d_sync.characters import cli as cli_art; p = argparse.ArgumentParser(); "
            "cli_art.add_commands(p.add_subparsers()); "
            "print(sorted(m for m in ('cv2', 'av', 'matplotlib', 'psd_tools') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "[]"


def _model_available() -> bool:
    try:
        from live2d_sync.engine.lipsync import track_file  # noqa: F401
        from live2d_sync.engine.model import load_model
        load_model()
        return True
    except Exception:
        return False


@pytest.mark.skipif(not _model_available(), reason="engine or shipped model not available")
def test_render_through_track_file_has_one_frame_per_track_frame(tmp_path):
    from live2d_sync.engine.lipsync import track_file
    wav = _tone(tmp_path / "voice.wav", 1.3)
    track = track_file(wav, fps=24)
    res = render_track(track, load_character("nova"), tmp_path / "v.mp4")
    info = _probe(res.path)
    assert info["frames"] == len(track.frames) == res.n_frames
    assert info["audio"] == ["aac"] and info["rate"] == 24
