"""A real browser: Chromium's fake microphone plays a real recording into the mic page
(getUserMedia -> AudioWorklet -> websocket -> engine), and the OBS page shows the frames."""
import base64
import json
import shutil
import time
from pathlib import Path

import numpy as np
import pytest
import soundfile as sf

from server.app import ServerConfig
from server.testing import ServerThread, http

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


def rec_texts(page):
    return page.evaluate("""() => Object.fromEntries(['rec-prompt', 'rec-count', 'rec-total', 'rec-status',
        'rec-go'].map((id) => [id, document.getElementById(id).textContent]))""")


def test_record_prompts_saves_readings(browser, tmp_path):
    """Record prompts, as a user: the first prompt shows, Record then "Stop and save" writes the
    fake mic's speech as NAME.wav with the prompt as NAME.txt, and the page moves on; Skip
    moves on without saving; the folder is what ``live2d-sync adapt`` reads."""
    import soxr

    folder = tmp_path / "recordings"
    with ServerThread(ServerConfig(port=0, recordings_dir=str(folder))) as srv:
        status, _, body = http(srv, "/v1/prompts")
        assert status == 200
        prompts = json.loads(body)["prompts"]
        assert len(prompts) >= 3 and all(len(p) == 2 and p[1].strip() for p in prompts)
        n = len(prompts)

        page = new_page(browser, viewport={"width": 1100, "height": 1000})
        try:
            page.goto(f"{srv.http_url}/mic?room=rec")
            wait(page, "window.rec && window.rec.prompts.length > 0", "the prompts")
            assert page.is_visible("#rec-on") and not page.is_visible("#rec-off")
            shown = rec_texts(page)
            assert shown["rec-prompt"] == prompts[0][1]
            assert shown["rec-count"] == f"sentence 1 of {n}"
            assert shown["rec-total"] == "" and shown["rec-go"] == "Record"
            assert page.is_enabled("#rec-go")
            assert not folder.exists() or not any(folder.iterdir())

            # Record: the fake mic's file starts again with this capture (silence, the clip, silence).
            page.evaluate("""() => { window.meterMax = 0; const m = document.getElementById('level');
                new MutationObserver(() => { window.meterMax = Math.max(window.meterMax, parseFloat(m.style.width) || 0); })
                    .observe(m, {attributes: true}); }""")
            t_click = time.monotonic()
            page.click("#rec-go")
            wait(page, "window.rec.on", "recording to start")
            t_on = time.monotonic()   # the page keeps chunks from rec.on, between these two times
            assert page.text_content("#rec-go") == "Stop and save"
            assert "on" in page.get_attribute("#rec-go", "class").split()
            assert page.text_content("#rec-status").startswith("recording…")
            # Skip and Back do nothing while recording: the reading belongs to the prompt shown.
            page.click("#rec-skip")
            page.click("#rec-back")
            assert page.evaluate("window.rec.i") == 0 and page.text_content("#rec-prompt") == prompts[0][1]
            clip_s = sf.info(str(CLIP)).duration
            want_s = LEAD_S + clip_s + TAIL_S
            chunk_ms = 20
            wait(page, f"window.rec.chunks.length >= {int(np.ceil(want_s * 1000 / chunk_ms))}",
                 f"{want_s:.1f} s of recording")
            # While recording the page shows the seconds recorded and the mic's level.
            assert page.evaluate("window.meterMax") >= 20, "the level meter did not move while recording"
            secs = float(page.text_content("#rec-status").split()[-2])
            assert want_s - 0.5 <= secs <= want_s + 2.0, page.text_content("#rec-status")
            t_off = time.monotonic()
            page.click("#rec-go")   # "Stop and save"
            t_stopped = time.monotonic()
            wait(page, "window.rec.saved === 1", "the reading to be saved")

            # The page moved to the next prompt and says what it saved.
            assert not page.evaluate("window.rec.on")
            shown = rec_texts(page)
            assert shown["rec-prompt"] == prompts[1][1]
            assert shown["rec-count"] == f"sentence 2 of {n}"
            assert shown["rec-total"] == "(1 saved)"
            assert shown["rec-status"] == f"saved {prompts[0][0]}"
            assert shown["rec-go"] == "Record" and "on" not in (page.get_attribute("#rec-go", "class") or "").split()

            # NAME.wav and NAME.txt, the text exactly the prompt that was shown.
            name = prompts[0][0]
            assert sorted(p.name for p in folder.iterdir()) == [f"{name}.txt", f"{name}.wav"]
            assert (folder / f"{name}.txt").read_text(encoding="utf-8") == prompts[0][1] + "\n"

            # The WAV: 16-bit mono at the page's rate, as long as the recording, holding the clip.
            rate = page.evaluate("window.rec.rate")
            captured = page.evaluate("window.rec.chunks.reduce((a, c) => a + c.byteLength, 0)") // 2
            info = sf.info(str(folder / f"{name}.wav"))
            assert (info.channels, info.subtype, info.samplerate) == (1, "PCM_16", rate)
            assert rate == 16000, "the page asks for 16 kHz, the engine's rate"
            assert info.frames == captured
            dur = info.frames / rate
            assert dur >= want_s - 0.05, (dur, want_s)
            # As long as it recorded: between the shortest and longest times it can have recorded,
            # less a few chunks still in the worklet's queue at the stop.
            assert t_off - t_on - 0.1 <= dur <= t_stopped - t_click + 0.05, \
                f"{dur:.2f} s saved of {t_off - t_on:.2f}-{t_stopped - t_click:.2f} s recording"
            audio, _ = sf.read(str(folder / f"{name}.wav"), dtype="float32")
            rms = float(np.sqrt(np.mean(audio ** 2)))
            assert rms > 0.01, f"the reading is near silent (RMS {rms:.4f})"
            x, clip_rate = sf.read(str(CLIP), dtype="float32")
            ref = x if clip_rate == rate else soxr.resample(x, clip_rate, rate).astype(np.float32)
            off = best_offset(audio, ref)
            corr = piecewise_correlation(audio, ref, off, rate)
            assert corr > 0.9, f"the reading is the fake mic's clip (correlation {corr:.2f} at {off / rate:.2f} s)"
            clip_rms = float(np.sqrt(np.mean(ref ** 2)))
            got_rms = float(np.sqrt(np.mean(audio[off:off + len(ref)] ** 2)))
            assert got_rms > 0.5 * clip_rms, (got_rms, clip_rms)

            # Skip: the next prompt, nothing saved; Back returns to the unread one.
            page.click("#rec-skip")
            wait(page, "window.rec.i === 2", "the skip")
            shown = rec_texts(page)
            assert shown["rec-prompt"] == prompts[2][1] and shown["rec-count"] == f"sentence 3 of {n}"
            assert shown["rec-total"] == "(1 saved)" and page.evaluate("window.rec.saved") == 1
            page.click("#rec-back")
            wait(page, "window.rec.i === 1", "the back")
            assert page.text_content("#rec-prompt") == prompts[1][1]
            assert sorted(p.name for p in folder.iterdir()) == [f"{name}.txt", f"{name}.wav"]
            assert not page.log or not any(m.startswith("error") for m in page.log), page.log
        finally:
            page.close()

    # The folder is what live2d-sync adapt reads: the pair, and audio its loader reads at 16 kHz.
    pytest.importorskip("torch", reason="live2d_sync.training.adapt needs the 'train' extra")
    from live2d_sync.training.adapt import _load_16k, find_recordings
    pairs = find_recordings(folder)
    assert pairs == [(folder / f"{name}.wav", prompts[0][1])]
    y = _load_16k(pairs[0][0], 16000)
    assert len(y) == info.frames and np.allclose(y, audio, atol=1e-4)


def test_record_prompts_off_without_recordings(srv, browser):
    """Without --recordings the section says how to turn it on (the refused POST itself is
    tests/test_adapt.py's)."""
    page = new_page(browser)
    try:
        page.goto(f"{srv.http_url}/mic?room=recoff")
        wait(page, "!document.getElementById('rec-off').hidden", "the record-prompts section")
        assert page.is_visible("#rec-off") and not page.is_visible("#rec-on")
        assert "Start the server with --recordings DIR" in page.inner_text("#rec-off")
        assert page.evaluate("window.rec.prompts.length") == 0
    finally:
        page.close()
