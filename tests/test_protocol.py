"""The protocol core without I/O: hello validation, PCM decoding, rooms, limits."""
import json
import struct
from dataclasses import dataclass

import numpy as np
import pytest

from server.protocol import (
    ERRORS, EventQueue, Hello, Hub, Limits, PcmDecoder, ProtocolError, RateGovernor, dumps, parse_control,
    parse_hello, validate_character, validate_room, viseme_message,
)


def hello(**kw):
    d = {"type": "hello", "sample_rate": 48000, "format": "pcm16", "channels": 1}
    d.update(kw)
    return json.dumps({k: v for k, v in d.items() if v is not ...})


def code_of(fn, *args):
    with pytest.raises(ProtocolError) as e:
        fn(*args)
    return e.value.code


def test_hello_defaults():
    """A minimal hello gets pcm16 mono, the canonical set at 24 fps."""
    h = parse_hello('{"type": "hello", "sample_rate": 16000}')
    assert h == Hello(sample_rate=16000, format="pcm16", channels=1, mouth_set="canonical", fps=24.0)


def test_hello_options():
    """mouth_set and fps are taken from the hello."""
    h = parse_hello(hello(format="f32", mouth_set="rhubarb", fps=30))
    assert (h.format, h.mouth_set, h.fps) == ("f32", "rhubarb", 30.0)


@pytest.mark.parametrize("text,code", [
    ("not json", "bad_json"),
    ("[1, 2]", "bad_json"),
    ('{"type": "end"}', "bad_hello"),
    ('{"sample_rate": 48000}', "bad_hello"),
    ('{"type": "hello"}', "bad_hello"),
    (hello(sample_rate="48000"), "bad_hello"),
    (hello(sample_rate=True), "bad_hello"),
    (hello(sample_rate=44100.5), "bad_hello"),
    (hello(sample_rate=4000), "unsupported_rate"),
    (hello(sample_rate=192000), "unsupported_rate"),
    (hello(sample_rate=0), "unsupported_rate"),
    (hello(sample_rate=-48000), "unsupported_rate"),
    (hello(format="mp3"), "unsupported_format"),
    (hello(format=16), "bad_hello"),
    (hello(channels=0), "unsupported_channels"),
    (hello(channels=True), "bad_hello"),
    (hello(channels="1"), "bad_hello"),
    (hello(mouth_set="disney"), "unsupported_mouth_set"),
    (hello(mouth_set=["canonical"]), "bad_hello"),
    (hello(fps=0), "unsupported_fps"),
    (hello(fps="24"), "bad_hello"),
    (hello(extra=1), "bad_hello"),
])
def test_bad_hello_codes(text, code):
    """Each malformed or unsupported hello gets its own error code."""
    assert code_of(parse_hello, text) == code


def test_error_messages_name_the_problem():
    """An error message names the field and the value that was wrong."""
    with pytest.raises(ProtocolError) as e:
        parse_hello(hello(sample_rate=4000))
    assert "4000" in e.value.message and "sample_rate" in e.value.message
    with pytest.raises(ProtocolError) as e:
        parse_hello(hello(format="mp3"))
    assert "mp3" in e.value.message and "pcm16" in e.value.message


def test_float_integral_rate_accepted():
    """48000.0 is a valid rate (JSON has one number type)."""
    assert parse_hello(hello(sample_rate=48000.0)).sample_rate == 48000


def test_oversized_hello():
    """A hello over the size limit is too_large, before it is parsed."""
    big = '{"type": "hello", "sample_rate": 48000, "client": "' + "x" * 5000 + '"}'
    assert code_of(parse_hello, big) == "too_large"


def test_control_messages():
    """After the hello, only end is a valid text message."""
    assert parse_control('{"type": "end"}')["type"] == "end"
    assert code_of(parse_control, hello()) == "bad_message"
    assert code_of(parse_control, '{"type": "pause"}') == "bad_message"
    assert code_of(parse_control, "{") == "bad_json"


def test_every_error_code_has_close_and_status():
    """Each code maps to a websocket close code and an HTTP status."""
    for code, (close, status) in ERRORS.items():
        assert 1000 <= close < 5000 and 400 <= status < 600
        err = ProtocolError(code, "x")
        assert err.to_message() == {"type": "error", "code": code, "message": "x"}


@pytest.mark.parametrize("name", ["main", "room-1", "A_b", "x" * 64])
def test_valid_names(name):
    """Room and character names of [A-Za-z0-9_-] are accepted."""
    assert validate_room(name) == name and validate_character(name) == name


@pytest.mark.parametrize("name", ["", None, "../etc", "a/b", "a.b", "..", "x" * 65, "a b", "é", 5, "a\x00"])
def test_invalid_names(name):
    """Names that could be paths, or are empty, too long or not strings, are refused."""
    assert code_of(validate_room, name) == "bad_room"
    assert code_of(validate_character, name) == "bad_character"


def test_pcm16_decoding():
    """pcm16 little-endian decodes to float32 in [-1, 1)."""
    d = PcmDecoder(Hello(16000))
    x = d.feed(struct.pack("<4h", 0, 16384, -32768, 32767))
    assert x.dtype == np.float32
    assert np.allclose(x, [0, 0.5, -1, 32767 / 32768])
    assert d.samples == 4


def test_odd_length_pcm_carried_over():
    """A sample split across two messages decodes the same as whole messages."""
    rng = np.random.default_rng(0)
    data = (rng.integers(-32768, 32767, 1000, dtype=np.int16)).astype("<i2").tobytes()
    whole = PcmDecoder(Hello(16000)).feed(data)
    d = PcmDecoder(Hello(16000))
    parts = [d.feed(data[i:i + 7]) for i in range(0, len(data), 7)]
    assert np.array_equal(np.concatenate(parts), whole)
    assert d.pending_bytes == 0


def test_trailing_partial_sample_is_pending():
    """A lone byte is held, not decoded."""
    d = PcmDecoder(Hello(16000))
    assert len(d.feed(b"\x01")) == 0 and d.pending_bytes == 1
    assert len(d.feed(b"\x00")) == 1 and d.pending_bytes == 0


def test_f32_and_stereo_downmix():
    """f32 stereo is mixed down to mono and clipped to [-1, 1]."""
    d = PcmDecoder(Hello(48000, format="f32", channels=2))
    x = d.feed(np.array([1.0, 0.0, 0.5, 0.5, 3.0, 3.0], "<f4").tobytes())
    assert np.allclose(x, [0.5, 0.5, 1.0]) and d.samples == 3


def test_f32_nan_refused():
    """NaN samples are bad_audio, not passed to the engine."""
    d = PcmDecoder(Hello(48000, format="f32"))
    assert code_of(d.feed, np.array([0.0, np.nan], "<f4").tobytes()) == "bad_audio"


def test_rate_governor():
    """Real-time audio never waits; audio far ahead of the clock waits at max_speed."""
    g = RateGovernor(1000, max_speed=2.0, burst_ms=1000, start_s=0.0)
    assert g.wait_s(1000, 0.0) == 0.0          # within the burst
    assert g.wait_s(500, 0.5) == 0.0           # real time
    assert g.wait_s(3000, 0.0) == pytest.approx(1.0)  # 2 s beyond the burst at 2x


class Sub:
    counts = True

    def __init__(self):
        self.got = []

    def deliver(self, text, event):
        self.got.append(text)


def test_rooms_one_publisher():
    """A room takes one publisher at a time; any number of subscribers."""
    hub = Hub()
    a, b = object(), object()
    room = hub.join_publisher("r", a)
    assert code_of(hub.join_publisher, "r", b) == "room_busy"
    subs = [Sub() for _ in range(5)]
    for s in subs:
        hub.join_subscriber("r", s)
    room.broadcast("x", {})
    assert all(s.got == ["x"] for s in subs)
    hub.leave_publisher(room, a)
    assert hub.join_publisher("r", b) is room


def test_subscriber_before_publisher():
    """A subscriber can join an empty room and gets the events of a later publisher."""
    hub = Hub()
    s = Sub()
    room = hub.join_subscriber("later", s)
    assert hub.join_publisher("later", object()) is room
    room.broadcast("e", {})
    assert s.got == ["e"]


def test_rooms_removed_when_empty():
    """A room is forgotten when its last member leaves."""
    hub = Hub()
    s = Sub()
    room = hub.join_subscriber("r", s)
    hub.leave_subscriber(room, s)
    assert hub.rooms == {}


def test_room_limits():
    """The room count and the watchers per room are bounded."""
    hub = Hub(Limits(max_rooms=2, max_watchers_per_room=2))
    hub.join_subscriber("a", Sub())
    hub.join_subscriber("b", Sub())
    assert code_of(hub.join_subscriber, "c", Sub()) == "too_many_rooms"
    assert code_of(hub.join_publisher, "c", object()) == "too_many_rooms"
    hub.join_subscriber("a", Sub())
    assert code_of(hub.join_subscriber, "a", Sub()) == "too_many_watchers"
    assert code_of(hub.join_subscriber, "../x", Sub()) == "bad_room"


def test_event_queue_bounded():
    """A slow watcher's queue keeps the newest events and reports how many it dropped."""
    q = EventQueue(3)
    for i in range(10):
        q.put(str(i))
    out = q.take()
    assert json.loads(out[0]) == {"type": "lagged", "dropped": 7}
    assert out[1:] == ["7", "8", "9"]
    assert q.take() == []


@dataclass(frozen=True)
class _FrameLike:
    # Only the attributes viseme_message reads: this mirrors the engine's Frame contract.
    frame: int
    t_ms: float
    viseme: str
    canonical: str
    probabilities: dict
    intensity: float

    def to_dict(self):
        return {"frame": self.frame, "t": self.t_ms / 1000, "viseme": self.viseme,
                "probabilities": self.probabilities, "intensity": self.intensity}


def test_viseme_message_is_export_entry_with_t_ms():
    """A viseme event is the export entry with t (s) replaced by t_ms, plus type and canonical."""
    f = _FrameLike(3, 125.0, "Ah", "Ah", {"Ah": 0.9, "Neutral": 0.1}, 0.7)
    m = viseme_message(f)
    assert m == {"type": "viseme", "frame": 3, "t_ms": 125.0, "viseme": "Ah", "canonical": "Ah",
                 "probabilities": {"Ah": 0.9, "Neutral": 0.1}, "intensity": 0.7}
    assert json.loads(dumps(m)) == m


@pytest.mark.parametrize("fps,mouth_set", [(24, "canonical"), (30, "rhubarb"), (12, "preston-blair"), (60, "canonical")])
def test_encoded_viseme_events_are_byte_for_byte_the_json_of_viseme_message(fps, mouth_set):
    """The server's templated events (VisemeEncoder, one round's blocks spelled at once) are the
    exact text dumps(viseme_message(frame)) gives, including values a table cannot spell."""
    from live2d_sync.engine.lipsync import FrameBlock, frames_of
    from server.protocol import VisemeEncoder, viseme_texts_many
    rng = np.random.default_rng(fps)
    enc = VisemeEncoder(fps, mouth_set)
    n_names = len(enc.names)
    blocks = []
    for start, n in [(0, 3), (3, 0), (3, 1), (4, 7)]:
        p = rng.dirichlet(np.ones(12), size=n).astype(np.float32)
        p[:, 0] = np.round(p[:, 0], 4)  # ties and exact values
        inten = rng.random(n).astype(np.float32)
        if n:
            inten[0] = 0.0005  # a half-way value: rounds to even
        blocks.append(FrameBlock(start, rng.integers(0, n_names, n), p, inten))
    # A value out of [0, 1] (and a negative zero) sends a block the one-by-one way.
    odd = FrameBlock(11, np.array([1, 2]), np.abs(rng.normal(size=(2, 12))).astype(np.float32),
                     np.array([-0.0, 1.0], np.float32))
    blocks.append(odd)
    want = [[dumps(viseme_message(f)) for f in frames_of(b, fps, mouth_set)] for b in blocks]
    assert viseme_texts_many([(enc, b) for b in blocks]) == want
    assert [enc.texts(b) for b in blocks] == want


def test_ws_text_frames_are_rfc6455_text_frames():
    from server.protocol import ws_text_frames

    def parse(data):
        got, i = [], 0
        while i < len(data):
            assert data[i] == 0x81  # FIN, text, no mask
            n = data[i + 1]
            i += 2
            if n == 126:
                n = int.from_bytes(data[i:i + 2], "big")
                i += 2
            elif n == 127:
                n = int.from_bytes(data[i:i + 8], "big")
                i += 8
            got.append(data[i:i + n].decode("utf-8"))
            i += n
        return got

    texts = ["a", "é" * 70, "x" * 70000]
    assert parse(ws_text_frames(texts)) == texts
    # One text (a live push's one frame) of each length class, at the classes' edges too.
    for text in ["", "a", "x" * 125, "x" * 126, "é" * 70, "x" * 65535, "x" * 65536]:
        assert parse(ws_text_frames([text])) == [text]
    assert ws_text_frames([]) == b""


def test_pcm16_blocks_decode_where_the_engine_runs_to_the_same_samples():
    """16-bit mono comes off the socket as the bytes of its whole samples (a split sample
    carried over), and a round decodes many streams' blocks at once to exactly what decoding
    each message would give; other formats are decoded at once, as before."""
    from server.protocol import pcm16_samples
    rng = np.random.default_rng(3)
    data = rng.integers(-32768, 32767, 2000, dtype=np.int16).astype("<i2").tobytes()
    d = PcmDecoder(Hello(16000))
    blocks = [d.feed_block(data[i:i + 641]) for i in range(0, len(data), 641)]
    assert all(type(b) is bytes and len(b) % 2 == 0 for b in blocks) and d.pending_bytes == 0
    assert d.samples == 2000 and b"".join(blocks) == data
    whole = PcmDecoder(Hello(16000)).feed(data)
    assert np.array_equal(np.concatenate(pcm16_samples(blocks)), whole)
    # Streams of one round, several of one length: each gets its own samples.
    rounds = [data[:640], data[640:1280], data[1280:1600], data[1600:2240]]
    got = pcm16_samples(rounds)
    assert [len(g) for g in got] == [320, 320, 160, 320]
    assert all(np.array_equal(g, PcmDecoder(Hello(16000)).feed(r)) for g, r in zip(got, rounds))
    f32 = PcmDecoder(Hello(16000, format="f32")).feed_block(np.zeros(4, "<f4").tobytes())
    assert isinstance(f32, np.ndarray) and f32.dtype == np.float32
