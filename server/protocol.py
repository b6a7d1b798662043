"""The streaming protocol without I/O: limits, message parsing and validation, PCM decoding,
rooms, error codes. The asyncio drivers in ``server.app`` only move bytes in and out of this.

Everything here is synchronous and deterministic so it can be tested without sockets; the
version and every message are described in ``docs/protocol.md``.
"""
from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from typing import Any, Iterable, Protocol, Sequence

import numpy as np

from live2d_sync.engine.audio import PCM16_TO_FLOAT
from live2d_sync.engine.lipsync import SUPPORTED_FPS
from live2d_sync.engine.visemes import MOUTH_SETS

PROTOCOL_VERSION = 1

# Mouth sets and frame rates are the engine's own lists, so a bad hello is refused before the
# engine is touched, with the same choices the engine would give.
FORMATS = {"pcm16": 2, "f32": 4}

# WebSocket close codes (RFC 6455 section 7.4.1); the JSON error before the close names the
# problem precisely, the close code only tells a generic client which class it was.
CLOSE_NORMAL = 1000
CLOSE_GOING_AWAY = 1001
CLOSE_UNSUPPORTED_DATA = 1003
CLOSE_POLICY = 1008
CLOSE_TOO_BIG = 1009
CLOSE_INTERNAL = 1011
CLOSE_TRY_AGAIN = 1013

# code -> (close code, HTTP status when the same problem is met on a plain HTTP request)
ERRORS: dict[str, tuple[int, int]] = {
    "bad_json": (CLOSE_UNSUPPORTED_DATA, 400),
    "bad_hello": (CLOSE_POLICY, 400),
    "no_hello": (CLOSE_POLICY, 400),
    "hello_timeout": (CLOSE_POLICY, 408),
    "unsupported_rate": (CLOSE_POLICY, 400),
    "unsupported_format": (CLOSE_POLICY, 400),
    "unsupported_channels": (CLOSE_POLICY, 400),
    "unsupported_mouth_set": (CLOSE_POLICY, 400),
    "unsupported_fps": (CLOSE_POLICY, 400),
    "bad_message": (CLOSE_UNSUPPORTED_DATA, 400),
    "bad_audio": (CLOSE_UNSUPPORTED_DATA, 400),
    "too_large": (CLOSE_TOO_BIG, 413),
    "bad_room": (CLOSE_POLICY, 400),
    "bad_character": (CLOSE_POLICY, 400),
    "unknown_character": (CLOSE_POLICY, 404),
    "unknown_model": (CLOSE_POLICY, 404),
    "bad_model": (CLOSE_POLICY, 400),
    "recordings_off": (CLOSE_POLICY, 403),
    "bad_name": (CLOSE_POLICY, 400),
    "bad_format": (CLOSE_POLICY, 400),
    "room_busy": (CLOSE_TRY_AGAIN, 409),
    "too_many_rooms": (CLOSE_TRY_AGAIN, 503),
    "too_many_watchers": (CLOSE_TRY_AGAIN, 503),
    "too_many_connections": (CLOSE_TRY_AGAIN, 503),
    "unauthorized": (CLOSE_POLICY, 401),
    "bad_origin": (CLOSE_POLICY, 403),
    "bad_host": (CLOSE_POLICY, 403),
    "not_found": (CLOSE_POLICY, 404),
    "internal_error": (CLOSE_INTERNAL, 500),
}


class ProtocolError(Exception):
    """A problem with what a client sent; ``code`` is one of ``ERRORS``."""

    def __init__(self, code: str, message: str):
        if code not in ERRORS:
            raise ValueError(f"unknown error code {code!r}")
        super().__init__(message)
        self.code = code
        self.message = message

    @property
    def close_code(self) -> int:
        return ERRORS[self.code][0]

    @property
    def http_status(self) -> int:
        return ERRORS[self.code][1]

    def to_message(self) -> dict[str, Any]:
        return {"type": "error", "code": self.code, "message": self.message}


@dataclass(frozen=True)
class Limits:
    """What one client may ask of the server. Defaults suit one streamer with a few hundred
    viewers on a small machine; every one is a ``serve`` option."""

    min_sample_rate: int = 8000
    max_sample_rate: int = 96000
    max_channels: int = 8
    max_hello_bytes: int = 4096
    # 512 KiB holds more than a second of 96 kHz f32 mono; a real-time client sends 20 ms.
    max_message_bytes: int = 512 * 1024
    max_rooms: int = 1000
    max_watchers_per_room: int = 500
    max_connections: int = 2000
    hello_timeout_s: float = 10.0
    # A watcher that falls this many events behind loses the oldest (it is told how many).
    watcher_queue_events: int = 256
    # A publisher may send audio faster than real time (a TTS pipe) but not without bound,
    # so one client cannot take the engine from everyone else.
    max_speed: float = 8.0
    burst_ms: float = 5000.0
    max_upload_bytes: int = 64 * 1024 * 1024

    @property
    def hard_message_bytes(self) -> int:
        """Frame size at which the websocket layer itself drops the connection. Kept above
        ``max_message_bytes`` so most oversized messages still get a JSON ``too_large``."""
        return 4 * max(self.max_message_bytes, self.max_hello_bytes)


_NAME = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def validate_name(kind: str, value: Any) -> str:
    """Room and character names: 1-64 of [A-Za-z0-9_-], so never a path, never a dot-dot."""
    code = "bad_room" if kind == "room" else "bad_character"
    if value is None or value == "":
        raise ProtocolError(code, f"{kind} is required (1-64 characters of A-Z a-z 0-9 _ -)")
    if not isinstance(value, str) or not _NAME.match(value):
        shown = repr(value)[:80]
        raise ProtocolError(code, f"{kind} name {shown} is invalid: use 1-64 characters of A-Z a-z 0-9 _ -")
    return value


def validate_room(value: Any) -> str:
    return validate_name("room", value)


def validate_character(value: Any) -> str:
    return validate_name("character", value)


@dataclass(frozen=True)
class Hello:
    """A publisher's stream description."""

    sample_rate: int
    format: str = "pcm16"
    channels: int = 1
    mouth_set: str = "canonical"
    fps: float = 24.0
    model: str | None = None       # one of the server's named models (serve --extra-model); None: its default

    @property
    def bytes_per_frame(self) -> int:
        """Bytes of one sample of all channels."""
        return FORMATS[self.format] * self.channels


_HELLO_KEYS = {"type", "sample_rate", "format", "channels", "mouth_set", "fps", "client", "model"}


def _is_int(v: Any) -> bool:
    # bool is an int in Python; {"channels": true} must not pass as 1.
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return (_is_int(v) or isinstance(v, float)) and math.isfinite(v)


def parse_json_text(text: str | bytes, max_bytes: int) -> dict[str, Any]:
    """A text message as a JSON object, or the ProtocolError naming what is wrong with it."""
    size = len(text.encode("utf-8") if isinstance(text, str) else text)
    if size > max_bytes:
        raise ProtocolError("too_large", f"text message of {size} bytes is over the limit of {max_bytes}")
    try:
        obj = json.loads(text)
    except (ValueError, UnicodeDecodeError) as e:
        raise ProtocolError("bad_json", f"text message is not JSON: {e}") from None
    if not isinstance(obj, dict):
        raise ProtocolError("bad_json", f"text message must be a JSON object, not {type(obj).__name__}")
    return obj


def parse_hello(text: str | bytes, limits: Limits = Limits()) -> Hello:
    """Validate the first message of a publisher."""
    size = len(text.encode("utf-8") if isinstance(text, str) else text)
    if size > limits.max_hello_bytes:
        raise ProtocolError("too_large", f"hello of {size} bytes is over the limit of {limits.max_hello_bytes}")
    obj = parse_json_text(text, limits.max_hello_bytes)
    if obj.get("type") != "hello":
        raise ProtocolError("bad_hello", f'first message must be {{"type": "hello", ...}}, got type {obj.get("type")!r}')
    unknown = sorted(set(obj) - _HELLO_KEYS)
    if unknown:
        raise ProtocolError("bad_hello", f"hello has unknown field(s) {', '.join(unknown)}")
    if "sample_rate" not in obj:
        raise ProtocolError("bad_hello", "hello needs sample_rate (an integer, Hz)")
    rate = obj["sample_rate"]
    if isinstance(rate, float) and rate.is_integer():
        rate = int(rate)
    if not _is_int(rate):
        raise ProtocolError("bad_hello", f"sample_rate must be an integer number of Hz, got {rate!r}")
    if not limits.min_sample_rate <= rate <= limits.max_sample_rate:
        raise ProtocolError("unsupported_rate", f"sample_rate {rate} Hz is not supported: "
                            f"use {limits.min_sample_rate}..{limits.max_sample_rate} Hz")
    fmt = obj.get("format", "pcm16")
    if not isinstance(fmt, str):
        raise ProtocolError("bad_hello", f"format must be a string, got {fmt!r}")
    if fmt not in FORMATS:
        raise ProtocolError("unsupported_format", f"format {fmt!r} is not supported: use one of {', '.join(FORMATS)}")
    ch = obj.get("channels", 1)
    if not _is_int(ch):
        raise ProtocolError("bad_hello", f"channels must be an integer, got {ch!r}")
    if not 1 <= ch <= limits.max_channels:
        raise ProtocolError("unsupported_channels", f"channels {ch} is not supported: use 1..{limits.max_channels} "
                            "(more than one are mixed down to mono)")
    ms = obj.get("mouth_set", "canonical")
    if not isinstance(ms, str):
        raise ProtocolError("bad_hello", f"mouth_set must be a string, got {ms!r}")
    if ms not in MOUTH_SETS:
        raise ProtocolError("unsupported_mouth_set", f"mouth_set {ms!r} is not supported: use one of {', '.join(MOUTH_SETS)}")
    fps = obj.get("fps", 24)
    if not _is_number(fps):
        raise ProtocolError("bad_hello", f"fps must be a number, got {fps!r}")
    if fps not in SUPPORTED_FPS:
        raise ProtocolError("unsupported_fps", f"fps {fps} is not supported: use one of "
                            f"{', '.join(map(str, SUPPORTED_FPS))}")
    client = obj.get("client")
    if client is not None and not isinstance(client, str):
        raise ProtocolError("bad_hello", f"client must be a string, got {client!r}")
    model = obj.get("model")
    if model is not None and (not isinstance(model, str) or not _NAME.match(model)):
        # Whether the server has it is the server's to say (unknown_model); this is the shape.
        raise ProtocolError("bad_model", f"model must be a model name (1-64 characters of A-Z a-z 0-9 _ -), "
                            f"got {repr(model)[:80]}")
    return Hello(sample_rate=rate, format=fmt, channels=ch, mouth_set=ms, fps=float(fps), model=model)


def parse_control(text: str | bytes, limits: Limits = Limits()) -> dict[str, Any]:
    """A text message after the hello: only ``end`` is defined in version 1."""
    obj = parse_json_text(text, limits.max_hello_bytes)
    t = obj.get("type")
    if t == "end":
        return obj
    if t == "hello":
        raise ProtocolError("bad_message", 'a stream is already open: send {"type": "end"} before a new hello')
    raise ProtocolError("bad_message", f'unknown message type {t!r} during a stream (expected binary audio or {{"type": "end"}})')


def pcm16_samples(blocks: list[bytes]) -> list[np.ndarray]:
    """Blocks of 16-bit little-endian mono samples -> their float32 samples in [-1, 1). Blocks
    of one length are decoded as one (blocks, samples) array (an engine round's streams), with
    the same values as one at a time."""
    out: list = [None] * len(blocks)
    by_len: dict[int, list[int]] = {}
    for i, b in enumerate(blocks):
        by_len.setdefault(len(b), []).append(i)
    for n, idx in by_len.items():
        raw = np.frombuffer(blocks[idx[0]] if len(idx) == 1 else b"".join([blocks[i] for i in idx]), "<i2")
        rows = (raw.astype(np.float32) * PCM16_TO_FLOAT).reshape(len(idx), n // 2)
        for i, row in zip(idx, rows):
            out[i] = row
    return out


class PcmDecoder:
    """Little-endian interleaved samples -> float32 mono.

    Messages may be any length: a sample split across two messages is carried over, since a
    client's buffers need not be aligned to sample boundaries."""

    def __init__(self, hello: Hello):
        self.hello = hello
        self._dtype = np.dtype("<i2") if hello.format == "pcm16" else np.dtype("<f4")
        self._carry = b""
        self.samples = 0  # mono samples decoded so far: the stream's audio clock

    @property
    def pending_bytes(self) -> int:
        return len(self._carry)

    def _whole_frames(self, data: bytes) -> bytes:
        """The message's whole sample frames, after the partial one carried from the last; a
        partial one at its end is carried to the next."""
        if self._carry:
            data = self._carry + data
        elif type(data) is not bytes:
            data = bytes(data)
        usable = len(data) - len(data) % self.hello.bytes_per_frame
        if usable == len(data):
            self._carry = b""
            return data
        self._carry = data[usable:]
        return data[:usable]

    def feed(self, data: bytes) -> np.ndarray:
        data = self._whole_frames(data)
        if not data:
            return np.zeros(0, np.float32)
        raw = np.frombuffer(data, dtype=self._dtype)
        if self.hello.format == "pcm16":
            x = raw.astype(np.float32) * PCM16_TO_FLOAT
        else:
            if not np.isfinite(raw).all():
                raise ProtocolError("bad_audio", "f32 audio contains NaN or infinity")
            # Float sources overshoot 1.0 slightly; the engine's contract is [-1, 1].
            x = np.clip(raw, -1.0, 1.0).astype(np.float32, copy=False)
        if self.hello.channels > 1:
            x = x.reshape(-1, self.hello.channels).mean(axis=1, dtype=np.float32)
        self.samples += len(x)
        return x

    def feed_block(self, data: bytes) -> np.ndarray | bytes:
        """:meth:`feed`, except that 16-bit mono audio comes back as the bytes of its whole
        samples, decoded where the engine runs (:func:`pcm16_samples`, a round's streams at
        once) instead of on the event loop, message by message."""
        if self.hello.format != "pcm16" or self.hello.channels != 1:
            return self.feed(data)
        data = self._whole_frames(data)
        self.samples += len(data) >> 1
        return data


class RateGovernor:
    """How long to wait before processing more audio, so a stream runs at most ``max_speed``
    times real time after a burst of ``burst_ms`` (a real-time client never waits)."""

    def __init__(self, sample_rate: int, max_speed: float, burst_ms: float, start_s: float):
        self.sample_rate = sample_rate
        self.max_speed = max_speed
        self.burst_ms = burst_ms
        self.start_s = start_s

    def wait_s(self, samples_so_far: int, now_s: float) -> float:
        audio_ms = 1000.0 * samples_so_far / self.sample_rate
        allowed_ms = self.burst_ms + self.max_speed * 1000.0 * (now_s - self.start_s)
        return max(0.0, (audio_ms - allowed_ms) / (1000.0 * self.max_speed))


# --- messages the server sends --------------------------------------------------------------

def dumps(obj: Any) -> str:
    """Every JSON message is encoded once and shared by all its recipients."""
    return json.dumps(obj, separators=(",", ":"), allow_nan=False)


def ready_message(hello: Hello, lookahead_ms: float, visemes: Iterable[str], room: str) -> dict[str, Any]:
    return {
        "type": "ready", "protocol": PROTOCOL_VERSION, "room": room,
        "sample_rate": hello.sample_rate, "format": hello.format, "channels": hello.channels,
        "fps": int(hello.fps) if float(hello.fps).is_integer() else hello.fps,
        "mouth_set": hello.mouth_set, "visemes": list(visemes),
        "lookahead_ms": float(lookahead_ms),
        **({"model": hello.model} if hello.model else {}),
    }


def viseme_message(frame: Any) -> dict[str, Any]:
    """An engine Frame as a ``viseme`` event: the ``export --format frames`` entry with ``t``
    (seconds) replaced by ``t_ms``, plus the canonical viseme."""
    d = dict(frame.to_dict())
    d.pop("t", None)
    out: dict[str, Any] = {"type": "viseme", "frame": d.pop("frame"), "t_ms": float(frame.t_ms)}
    out.update(d)
    out.setdefault("canonical", frame.canonical)
    return out


class VisemeEncoder:
    """Engine frame blocks -> ``viseme`` event texts, byte for byte ``dumps(viseme_message(f))``
    of each frame, from a precomputed template and tables of spelled numbers (as the frames
    export does), so no Frame, dict or JSON encoder is made per frame."""

    def __init__(self, fps: float, mouth_set: str):
        from live2d_sync.engine.visemes import CANONICAL
        self.fps = fps
        self.mouth_set = mouth_set
        self.canonical_names = list(CANONICAL)
        self.names = list(MOUTH_SETS[mouth_set])
        self._names_json = [json.dumps(n) for n in self.names]
        self._canon_json = [json.dumps(n) for n in CANONICAL]
        # "%" in a viseme name would break the template: escape it as the frames format does.
        self._template = ('{"type":"viseme","frame":%d,"t_ms":%r,"viseme":%s,"probabilities":{'
                          + ",".join(json.dumps(c).replace("%", "%%") + ":%s" for c in CANONICAL)
                          + '},"intensity":%s,"canonical":%s}')

    def t_ms(self, k: int) -> float:
        return (k + 0.5) * 1000.0 / self.fps

    def texts(self, block: Any) -> list[str]:
        """One event text per frame of ``block`` (a FrameBlock: start, viseme, probabilities,
        intensity), in order."""
        return viseme_texts_many([(self, block)])[0]

    def _format(self, block: Any, probs: list[str], intensity: list[str]) -> tuple[list[str], list[int]]:
        """The block's event texts, and its mouths as indices into ``names``."""
        per = len(self.canonical_names)
        viseme = np.asarray(block.viseme).tolist()
        names = [self._names_json[v] for v in viseme]
        if self.mouth_set == "canonical":
            canon = names
        else:
            canon = [self._canon_json[c] for c in np.asarray(block.probabilities).argmax(axis=1).tolist()]
        start, fps, template = int(block.start), self.fps, self._template
        if len(viseme) == 1:   # most live pushes: one frame, no slices of the spelled numbers
            return [template % (start, (start + 0.5) * 1000.0 / fps, names[0], *probs, intensity[0], canon[0])], viseme
        return [template % (start + i, (start + i + 0.5) * 1000.0 / fps, names[i],
                            *probs[i * per:(i + 1) * per], intensity[i], canon[i])
                for i in range(len(viseme))], viseme

    def events_of(self, start: int, names: list[str]) -> list[dict[str, Any]]:
        """Small event dicts for in-process subscribers (stages, the bus) beside the texts."""
        fps = self.fps
        return [{"type": "viseme", "frame": start + i, "t_ms": (start + i + 0.5) * 1000.0 / fps, "viseme": v}
                for i, v in enumerate(names)]


def viseme_texts_many(pairs: list[tuple[VisemeEncoder, Any]]) -> list[list[str]]:
    """[(encoder, frame block)] -> each block's event texts (:meth:`VisemeEncoder.texts`): the
    numbers of every block (a round's streams) are spelled in one pass."""
    return viseme_events_many(pairs)[0]


def viseme_events_many(pairs: list[tuple[VisemeEncoder, Any]]) -> tuple[list[list[str]], list[list[str]]]:
    """:func:`viseme_texts_many`, and each block's mouth names beside its texts."""
    from live2d_sync.engine.formats.frames import _spelled
    sizes = [len(b.viseme) for _, b in pairs]
    full = [b for (_, b), n in zip(pairs, sizes) if n]
    texts_of: list[list[str]] = [[] for _ in pairs]
    names_of: list[list[str]] = [[] for _ in pairs]
    if not full:
        return texts_of, names_of
    # round(float(v), 4) and round(float(v), 3), written as repr: what viseme_message's JSON
    # holds (a table lookup when every value is in [0, 1], else one by one).
    probs = _spelled(np.concatenate([b.probabilities for b in full]) if len(full) > 1 else full[0].probabilities,
                     4, True, True)
    intensity = _spelled(np.concatenate([b.intensity for b in full]) if len(full) > 1 else full[0].intensity,
                         3, True, True)
    a = 0
    for j, ((enc, b), n) in enumerate(zip(pairs, sizes)):
        if n:
            per = len(enc.canonical_names)
            texts_of[j], viseme = enc._format(b, probs[a * per:(a + n) * per], intensity[a:a + n])
            names_of[j] = [enc.names[v] for v in viseme]
            a += n
    return texts_of, names_of


def _ws_text_header(n: int) -> bytes:
    """The header of an unmasked, final websocket text frame of ``n`` bytes (RFC 6455 5.2)."""
    if n < 126:
        return bytes((0x81, n))
    if n < 65536:
        return bytes((0x81, 126)) + n.to_bytes(2, "big")
    return bytes((0x81, 127)) + n.to_bytes(8, "big")


def ws_text_frames(texts: Sequence[str]) -> bytes:
    """Texts as consecutive unmasked, uncompressed websocket text frames (RFC 6455 5.2), the
    bytes a server writes for each: a server's frames are the same for every recipient, so one
    event is framed once and written to the publisher and every watcher as it is."""
    if len(texts) == 1:   # most live pushes: one frame, no list to join
        data = texts[0].encode("utf-8")
        return _ws_text_header(len(data)) + data
    out = []
    for text in texts:
        data = text.encode("utf-8")
        out += (_ws_text_header(len(data)), data)
    return b"".join(out)


def end_message(frames: int, duration_ms: float, reason: str = "end") -> dict[str, Any]:
    return {"type": "end", "reason": reason, "frames": frames, "duration_ms": duration_ms}


# --- rooms ------------------------------------------------------------------------------------

class Subscriber(Protocol):
    def deliver(self, text: str, event: dict[str, Any]) -> None:
        """Take one encoded event without blocking (queue it, or drop as its policy says)."""


@dataclass(eq=False)
class Room:
    name: str
    publisher: Any = None
    subscribers: set = field(default_factory=set)
    # The open stream's ``ready``, for subscribers that join mid-stream.
    ready: dict[str, Any] | None = None
    events: int = 0

    @property
    def empty(self) -> bool:
        return self.publisher is None and not self.subscribers

    def broadcast(self, text: str, event: dict[str, Any]) -> None:
        self.events += 1
        for sub in tuple(self.subscribers):
            sub.deliver(text, event)

    def broadcast_many(self, texts: list[str], frames: bytes, events) -> None:
        """Several events at once: ``frames`` is ``ws_text_frames(texts)``, for subscribers
        that write it as it is (``deliver_many``); ``events()`` makes the event dicts for the
        others, only when there are any."""
        self.events += len(texts)
        evs = None
        for sub in tuple(self.subscribers):
            many = getattr(sub, "deliver_many", None)
            if many is not None:
                many(texts, frames)
                continue
            if evs is None:
                evs = events()
            for text, ev in zip(texts, evs):
                sub.deliver(text, ev)


class Hub:
    """All rooms. A room exists while anyone is in it; it has at most one publisher."""

    def __init__(self, limits: Limits = Limits()):
        self.limits = limits
        self.rooms: dict[str, Room] = {}

    def _room(self, name: str) -> Room:
        room = self.rooms.get(name)
        if room is None:
            if len(self.rooms) >= self.limits.max_rooms:
                raise ProtocolError("too_many_rooms", f"the server has its limit of {self.limits.max_rooms} rooms open")
            room = self.rooms[name] = Room(name)
        return room

    def join_publisher(self, name: str, publisher: Any) -> Room:
        name = validate_room(name)
        existing = self.rooms.get(name)
        if existing is not None and existing.publisher is not None:
            raise ProtocolError("room_busy", f"room {name!r} already has a publisher")
        room = self._room(name)
        room.publisher = publisher
        return room

    def leave_publisher(self, room: Room, publisher: Any) -> None:
        if room.publisher is publisher:
            room.publisher = None
            room.ready = None
        self._gc(room)

    def join_subscriber(self, name: str, sub: Subscriber, count_as_watcher: bool = True) -> Room:
        name = validate_room(name)
        existing = self.rooms.get(name)
        if count_as_watcher and existing is not None and \
                sum(1 for s in existing.subscribers if getattr(s, "counts", True)) >= self.limits.max_watchers_per_room:
            raise ProtocolError("too_many_watchers", f"room {name!r} has its limit of {self.limits.max_watchers_per_room} watchers")
        room = self._room(name)
        room.subscribers.add(sub)
        return room

    def leave_subscriber(self, room: Room, sub: Subscriber) -> None:
        room.subscribers.discard(sub)
        self._gc(room)

    def _gc(self, room: Room) -> None:
        if room.empty and self.rooms.get(room.name) is room:
            del self.rooms[room.name]


class EventQueue:
    """A watcher's outgoing events: bounded; when full the oldest go and are counted, so a slow
    viewer costs a fixed amount of memory and learns how many events it missed."""

    def __init__(self, maxlen: int):
        from collections import deque
        self.maxlen = maxlen
        self.items: "deque[str]" = deque()
        self.dropped = 0

    def put(self, text: str) -> None:
        if len(self.items) >= self.maxlen:
            self.items.popleft()
            self.dropped += 1
        self.items.append(text)

    def take(self) -> list[str]:
        """Everything queued, preceded by a ``lagged`` notice if events were dropped."""
        out = []
        if self.dropped:
            out.append(dumps({"type": "lagged", "dropped": self.dropped}))
            self.dropped = 0
        out.extend(self.items)
        self.items.clear()
        return out

    def __len__(self) -> int:
        return len(self.items)
