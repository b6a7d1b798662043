"""A Python publisher: stream a microphone or a file (paced in real time) to a room.

Used by ``live2d-sync stream`` and by the benchmarks; it records when each chunk was sent so
the latency of every viseme event can be measured against the audio it describes.
"""
from __future__ import annotations

import asyncio
import bisect
import io
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, AsyncIterator, Callable
from urllib.parse import urlencode

import numpy as np

MIN_RATE, MAX_RATE = 8000, 96000


class StreamError(Exception):
    """The server refused the stream; ``code`` is the protocol's error code."""

    def __init__(self, code: str, message: str):
        super().__init__(f"{code}: {message}")
        self.code = code


@dataclass
class Audio:
    """Interleaved samples ready to send: int16 (pcm16) or float32 (f32)."""

    samples: np.ndarray  # (n, channels)
    sample_rate: int

    @property
    def format(self) -> str:
        return "pcm16" if self.samples.dtype == np.int16 else "f32"

    @property
    def channels(self) -> int:
        return self.samples.shape[1]

    @property
    def duration_ms(self) -> float:
        return 1000.0 * len(self.samples) / self.sample_rate


def load_audio(path: str | Path | bytes) -> Audio:
    """A file as it is stored where possible (16-bit files stay 16-bit, the rate is kept), so a
    stream of it gets exactly the frames ``export`` gives for the same file."""
    import soundfile as sf

    from live2d_sync.engine.audio import decode_audio_bytes, open_error
    if not isinstance(path, bytes) and not Path(path).is_file():
        raise open_error(Path(path), FileNotFoundError("not a file"))  # missing or a folder, as export says it
    src = io.BytesIO(path) if isinstance(path, bytes) else str(path)
    try:
        info = sf.info(src)
        if isinstance(src, io.BytesIO):
            src.seek(0)
        dtype = "int16" if info.subtype in ("PCM_16", "PCM_U8", "PCM_S8") else "float32"
        x, rate = sf.read(src, dtype=dtype, always_2d=True)
    except Exception:
        # Formats libsndfile does not read (mp3, m4a, ...) go through the engine's decoder.
        data = path if isinstance(path, bytes) else Path(path).read_bytes()
        rate = 48000
        name = "standard input" if isinstance(path, bytes) else str(path)
        x = decode_audio_bytes(data, sample_rate=rate, name=name).astype(np.float32)[:, None]
    if not MIN_RATE <= rate <= MAX_RATE:
        import soxr
        x = soxr.resample(x.astype(np.float32) / (32768.0 if x.dtype == np.int16 else 1.0), rate, 48000)
        x, rate = np.asarray(x, np.float32).reshape(len(x), -1), 48000
    return Audio(np.ascontiguousarray(x), int(rate))


@dataclass
class StreamResult:
    ready: dict[str, Any] | None = None
    events: list[dict[str, Any]] = field(default_factory=list)
    arrivals_s: list[float] = field(default_factory=list)  # perf_counter at each viseme event
    end: dict[str, Any] | None = None
    # (mono samples sent so far, perf_counter when that chunk went out)
    sent: list[tuple[int, float]] = field(default_factory=list)
    sample_rate: int = 0

    @property
    def frames(self) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("type") == "viseme"]

    def latencies_ms(self) -> np.ndarray:
        """For each viseme event whose audio was sent before ``end``: arrival time minus the
        send time of the chunk that held the sample at the frame's t_ms."""
        ends = [n for n, _ in self.sent]
        out = []
        frames = self.frames
        for e, arrived in zip(frames, self.arrivals_s[:len(frames)]):
            sample = int(e["t_ms"] * self.sample_rate / 1000.0)
            i = bisect.bisect_right(ends, sample)
            if i >= len(ends):
                continue  # produced by the final flush, not by real-time audio
            out.append(1000.0 * (arrived - self.sent[i][1]))
        return np.asarray(out)


def ws_url(base: str, path: str, room: str, token: str | None = None, **params) -> str:
    q = {"room": room, **{k: v for k, v in params.items() if v is not None}}
    if token:
        q["token"] = token
    return f"{base.rstrip('/')}{path}?{urlencode(q)}"


async def _chunks_of(audio: Audio, chunk_ms: float, realtime: bool) -> AsyncIterator[bytes]:
    step = max(1, int(round(audio.sample_rate * chunk_ms / 1000.0)))
    t0 = time.perf_counter()
    for i, start in enumerate(range(0, len(audio.samples), step)):
        piece = audio.samples[start:start + step]
        if realtime:
            # A chunk is sent once its last sample would have been captured.
            due = t0 + (start + len(piece)) / audio.sample_rate
            delay = due - time.perf_counter()
            if delay > 0:
                await asyncio.sleep(delay)
        yield piece.astype("<i2" if piece.dtype == np.int16 else "<f4").tobytes()


async def publish(url: str, chunks: AsyncIterator[bytes], sample_rate: int, fmt: str = "pcm16",
                  channels: int = 1, *, mouth_set: str | None = None, fps: float | None = None,
                  on_event: Callable[[dict[str, Any]], None] | None = None, session=None,
                  timeout_s: float = 30.0) -> StreamResult:
    """Send a hello, the chunks, then end; collect every event until the server's end."""
    import aiohttp
    hello: dict[str, Any] = {"type": "hello", "sample_rate": sample_rate, "format": fmt, "channels": channels,
                             "client": "live2d-sync-python"}
    if mouth_set:
        hello["mouth_set"] = mouth_set
    if fps:
        hello["fps"] = fps
    result = StreamResult(sample_rate=sample_rate)
    bytes_per_sample = (2 if fmt == "pcm16" else 4) * channels
    own = session is None
    session = session or aiohttp.ClientSession()
    try:
        async with session.ws_connect(url, max_msg_size=0, autoping=True, heartbeat=20.0) as ws:
            await ws.send_str(json.dumps(hello))
            first = await ws.receive(timeout=timeout_s)
            _check(first, result)
            result.ready = json.loads(first.data)

            async def receive():
                async for msg in ws:
                    now = time.perf_counter()
                    _check(msg, result)
                    ev = json.loads(msg.data)
                    if ev.get("type") == "viseme":
                        result.arrivals_s.append(now)
                    result.events.append(ev)
                    if on_event:
                        on_event(ev)
                    if ev.get("type") == "end":
                        result.end = ev
                        return
                raise StreamError("closed", f"the server closed the connection ({ws.close_code})")

            receiver = asyncio.ensure_future(receive())
            try:
                sent = 0
                async for data in chunks:
                    if receiver.done():
                        break
                    await ws.send_bytes(data)
                    sent += len(data) // bytes_per_sample
                    result.sent.append((sent, time.perf_counter()))
                if not receiver.done():
                    await ws.send_str(json.dumps({"type": "end"}))
                await asyncio.wait_for(receiver, timeout_s)
            finally:
                receiver.cancel()
    finally:
        if own:
            await session.close()
    return result


def _check(msg, result: StreamResult) -> None:
    import aiohttp
    if msg.type == aiohttp.WSMsgType.TEXT:
        ev = json.loads(msg.data)
        if ev.get("type") == "error":
            raise StreamError(ev.get("code", "error"), ev.get("message", ""))
        return
    if msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.CLOSING):
        raise StreamError("closed", f"the server closed the connection ({msg.data})")
    if msg.type == aiohttp.WSMsgType.ERROR:
        raise StreamError("closed", f"connection error: {msg.data}")
    raise StreamError("bad_message", f"unexpected {msg.type.name} message from the server")


async def stream_file(base_url: str, room: str, path: str | Path | bytes, *, token: str | None = None,
                      chunk_ms: float = 20.0, realtime: bool = True, **kw) -> StreamResult:
    """Stream a file to a room, paced in real time unless ``realtime`` is False."""
    audio = load_audio(path)
    url = ws_url(base_url, "/v1/stream", room, token)
    return await publish(url, _chunks_of(audio, chunk_ms, realtime), audio.sample_rate, audio.format,
                         audio.channels, **kw)


async def _stdin_chunks(chunk_bytes: int) -> AsyncIterator[bytes]:
    # Raw PCM from a pipe (a TTS engine): sent as it arrives, which paces it.
    loop = asyncio.get_running_loop()
    reader = sys.stdin.buffer
    while True:
        data = await loop.run_in_executor(None, reader.read1 if hasattr(reader, "read1") else reader.read, chunk_bytes)
        if not data:
            return
        yield data


async def stream_stdin_raw(base_url: str, room: str, sample_rate: int, *, token: str | None = None, **kw) -> StreamResult:
    url = ws_url(base_url, "/v1/stream", room, token)
    return await publish(url, _stdin_chunks(max(2, int(sample_rate * 0.02) * 2)), sample_rate, "pcm16", 1, **kw)


async def _mic_chunks(sample_rate: int, chunk_ms: float, device, stop: asyncio.Event) -> AsyncIterator[bytes]:
    import sounddevice as sd
    loop = asyncio.get_running_loop()
    q: asyncio.Queue[bytes] = asyncio.Queue(maxsize=500)

    def callback(indata, frames, time_info, status):  # audio thread
        def put():
            if not q.full():
                q.put_nowait(bytes(indata))
        loop.call_soon_threadsafe(put)

    block = max(1, int(sample_rate * chunk_ms / 1000))
    with sd.InputStream(samplerate=sample_rate, channels=1, dtype="int16", blocksize=block, latency="low",
                        device=device, callback=callback):
        while not stop.is_set():
            getter = asyncio.ensure_future(q.get())
            stopper = asyncio.ensure_future(stop.wait())
            done, _ = await asyncio.wait({getter, stopper}, return_when=asyncio.FIRST_COMPLETED)
            stopper.cancel()
            if getter in done:
                yield getter.result()
            else:
                getter.cancel()
                return


def open_microphone(device=None, sample_rate: int | None = None) -> tuple[dict, int]:
    """The input device's info and the rate to record at: 16 kHz, the engine's own rate (no
    resampling, which holds back 6-20 ms), where the device allows it. LookupError, with a
    message that ends ready for "or ...", when there is no such device."""
    import sounddevice as sd
    try:
        info = sd.query_devices(device, "input")
    except (sd.PortAudioError, ValueError) as e:
        raise LookupError(f"no microphone to record from ({e}); pick one with --device "
                          "(`python -m sounddevice` lists them)") from None
    if sample_rate is None:
        try:
            sd.check_input_settings(device, channels=1, dtype="int16", samplerate=16000)
            sample_rate = 16000
        except Exception:
            sample_rate = int(info["default_samplerate"])
    return info, sample_rate


async def stream_mic(base_url: str, room: str, *, token: str | None = None, sample_rate: int | None = None,
                     device=None, chunk_ms: float = 20.0, stop: asyncio.Event | None = None, **kw) -> StreamResult:
    """Stream the default (or given) input device until ``stop`` is set."""
    try:
        _, sample_rate = open_microphone(device, sample_rate)
    except LookupError as e:
        raise StreamError("no_microphone", f"{e} or stream a file with --file") from None
    stop = stop or asyncio.Event()
    url = ws_url(base_url, "/v1/stream", room, token)
    return await publish(url, _mic_chunks(sample_rate, chunk_ms, device, stop), sample_rate, "pcm16", 1, **kw)
