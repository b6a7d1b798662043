"""A real browser: Chromium's fake microphone plays a real recording into the mic page
(getUserMedia -> AudioWorklet -> websocket -> engine), and the OBS page shows the frames."""
import base64
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from server.app import ServerConfig
from server.testing import ServerThread

pytestmark = pytest.mark.slow

CHROMIUM = "/usr/bin/chromium"
CLIP = Path(__file__).parent / "data" / "real" / "LJ001-0002.wav"
LEAD_S = 2.5   # silence before the speech: the page starts capturing a while after the device opens
TAIL_S = 0.8
TIMEOUT_MS = 60_000

if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
    pytest.skip("Debian's chromium is not installed (scripts/setup-test-deps.sh installs it)",
                allow_module_level=True)


def chromium_args(fake_wav=None):
    args = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--autoplay-policy=no-user-gesture-required"]
    if fake_wav is not None:
        # %noloop: play the file once, then silence, so the clip's place in the stream is unique.
        args += ["--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                 f"--use-file-for-fake-audio-capture={fake_wav}%noloop"]
    return args


@pytest.fixture(scope="module")
def fake_wav(tmp_path_factory):
    x, rate = sf.read(str(CLIP), dtype="int16")
    pad = lambda s: np.zeros(int(rate * s), np.int16)  # noqa: E731
    path = tmp_path_factory.mktemp("fake") / "clip.wav"
    sf.write(str(path), np.concatenate([pad(LEAD_S), x, pad(TAIL_S)]), rate, subtype="PCM_16")
    return path


@pytest.fixture(scope="module")
def srv():
    with ServerThread(ServerConfig(port=0)) as s:
        yield s


@pytest.fixture(scope="module")
def browser(fake_wav):
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=chromium_args(fake_wav))
        yield b
        b.close()


def wait(page, expr, what):
    """page.wait_for_function, failing with what the page showed and logged."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout
    try:
        page.wait_for_function(expr, timeout=TIMEOUT_MS)
    except PlaywrightTimeout:
        status = page.evaluate("(document.getElementById('status') || {}).textContent || ''")
        raise AssertionError(f"timed out waiting for {what}; page status {status!r}; "
                             f"console: {getattr(page, 'log', [])[-20:]}") from None


def new_page(browser, **kw):
    page = browser.new_page(**kw)
    page.log = []
    page.on("console", lambda m: page.log.append(f"{m.type}: {m.text}"))
    page.on("pageerror", lambda e: page.log.append(f"error: {e}"))
    return page


def best_offset(recorded, reference):
    """Sample offset of reference inside recorded, by cross-correlation of envelopes then samples."""
    from scipy.signal import fftconvolve
    c = fftconvolve(recorded, reference[::-1], mode="valid")
    return int(np.argmax(c))


def piecewise_correlation(recorded, reference, offset, rate, piece_ms=250, slack_ms=50):
    """Median over the reference's pieces of their normalised correlation with the recording,
    each at its best place within ``slack_ms`` of ``offset``.

    A capture block the browser drops or repeats on a loaded machine shifts everything after
    it by a few milliseconds: one correlation over the whole clip then falls (0.77 in one CI
    run) though the page sent the clip. Pieces realigned locally still match; audio that is
    not the clip does not.
    """
    piece, slack = rate * piece_ms // 1000, rate * slack_ms // 1000
    out = []
    for a in range(0, len(reference) - piece + 1, piece):
        ref = reference[a:a + piece]
        if np.linalg.norm(ref) < 1e-3:   # silence between words says nothing
            continue
        lo = max(0, offset + a - slack)
        seg = recorded[lo:offset + a + piece + slack]
        if len(seg) < piece:
            out.append(0.0)
            continue
        dots = np.correlate(seg, ref, mode="valid")
        energy = np.sqrt(np.convolve(seg * seg, np.ones(piece), mode="valid"))
        out.append(float(np.max(dots / (energy * np.linalg.norm(ref) + 1e-9))))
    return float(np.median(out)) if out else 0.0


def test_mic_page_to_obs_page(srv, browser, tmp_path):
    """Speech through the mic page moves the OBS page's mouth, on transparency, matching the offline track."""
    import cv2
    import soxr
    from live2d_sync.engine.lipsync import track_file, track_samples

    room = "browser"
    obs = new_page(browser, viewport={"width": 900, "height": 900})
    obs.goto(f"{srv.http_url}/obs?room={room}")
    wait(obs, "window.obs && window.obs.state.connected && window.obs.state.frames > 0", "the OBS page's first frame")
    stage = obs.evaluate("window.obs.state.stage")

    mic = new_page(browser)
    mic.goto(f"{srv.http_url}/mic?room={room}&record=1")
    wait(mic, "window.L2D !== undefined && window.view !== undefined", "the mic page's scripts")
    mic.click("#start")
    wait(mic, "window.mic.ready !== null", "the stream's ready")
    rate = mic.evaluate("window.mic.ready.sample_rate")

    # Sample the OBS canvas while the clip plays.
    snapshots = set()
    deadline = time.monotonic() + LEAD_S + sf.info(str(CLIP)).duration + TAIL_S + 1.0
    while time.monotonic() < deadline:
        snapshots.add(obs.evaluate("document.getElementById('stage').toDataURL('image/png')"))
        time.sleep(0.05)
    mic.evaluate("window.mic.stop()")
    wait(mic, "window.mic.end !== null", "the stream's end")

    events = mic.evaluate("window.mic.events")
    frames = [e for e in events if e["type"] == "viseme"]
    recorded = np.frombuffer(base64.b64decode(mic.evaluate("window.mic.recordedBase64()")), "<i2")
    shown = obs.evaluate("window.obs.state.shown")

    # 1. The OBS page showed different mouth pictures over the clip.
    mouths = {s["mouth"] for s in shown if s.get("frame") is not None}
    assert len(mouths) >= 2, mouths
    assert len(snapshots) >= 2

    # 2. Its background is transparent and the page fits the character without scroll bars.
    png = obs.screenshot(omit_background=True)
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert img.shape[2] == 4
    assert img[-1, -1, 3] == 0 and img[0, -1, 3] == 0, "page background is transparent"
    assert img[..., 3].max() == 255, "the character is drawn"
    layout = obs.evaluate("""() => ({bg: getComputedStyle(document.body).backgroundColor,
        htmlBg: getComputedStyle(document.documentElement).backgroundColor,
        sw: document.documentElement.scrollWidth, sh: document.documentElement.scrollHeight,
        iw: innerWidth, ih: innerHeight, cw: document.getElementById('stage').width,
        ch: document.getElementById('stage').height})""")
    assert layout["bg"] == "rgba(0, 0, 0, 0)" and layout["htmlBg"] == "rgba(0, 0, 0, 0)"
    assert layout["sw"] <= layout["iw"] and layout["sh"] <= layout["ih"], layout
    assert (layout["cw"], layout["ch"]) == (stage["width"], stage["height"])

    # 3. The events are exactly the offline track of the audio the page sent ...
    assert len(recorded) > rate * 2
    offline = track_samples(recorded.astype(np.float32) / 32768, rate)
    want = [f.to_dict() for f in offline.frames]
    got = [{"frame": e["frame"], "t": round(e["t_ms"] / 1000, 6), "viseme": e["viseme"],
            "probabilities": e["probabilities"], "intensity": e["intensity"]} for e in frames]
    assert got == want

    # ... and that audio is the clip (through Chromium's resampler), so the mouths follow the
    # clip's offline track where the clip plays.
    x, clip_rate = sf.read(str(CLIP), dtype="float32")
    ref = x if clip_rate == rate else soxr.resample(x, clip_rate, rate).astype(np.float32)
    rec = recorded.astype(np.float32) / 32768
    off = best_offset(rec, ref)
    corr = piecewise_correlation(rec, ref, off, rate)
    assert corr > 0.9, f"the page sent the clip (correlation {corr:.2f} at {off / rate:.2f} s)"
    # The clip placed where it plays in the stream, so both tracks share one frame grid.
    placed = np.zeros(len(rec), np.float32)
    n = min(len(ref), len(rec) - off)
    placed[off:off + n] = ref[:n]
    clip_frames = track_samples(placed, rate).frames
    fps = offline.fps
    first, last = int(off / rate * fps), int((off + n) / rate * fps)
    pairs = [(frames[k]["viseme"], clip_frames[k].viseme) for k in range(first, min(last, len(frames)))]
    agree = sum(a == b for a, b in pairs)
    assert len(pairs) >= 0.9 * len(track_file(CLIP).frames)
    assert agree / len(pairs) >= 0.85, f"{agree}/{len(pairs)} frames agree with the offline track of the clip"

    mic.close()
    obs.close()


def test_obs_page_reconnects_after_restart(browser):
    """The OBS page reconnects by itself when the server restarts on the same port."""
    first = ServerThread(ServerConfig(port=0))
    first.start()
    port = first.port
    page = new_page(browser)
    try:
        page.goto(f"{first.http_url}/obs?room=restart")
        wait(page, "window.obs && window.obs.state.frames > 0", "the first frame")
        first.stop()
        wait(page, "!window.obs.state.connected", "the disconnect")
        with ServerThread(ServerConfig(port=port)):
            wait(page, "window.obs.state.connected && window.obs.state.reconnects >= 1", "the reconnect")
            wait(page, "window.obs.state.frames >= 2", "a frame from the new server")
    finally:
        page.close()
        first.stop()
