"""The one place where the server calls the engine.

Every stream's audio goes through ``EngineWorker``: publishers *feed* audio without waiting,
and the worker runs *rounds*. A round takes, for every stream, all the audio that arrived
since its last round and pushes it in one call. So under light load each 20 ms message is
processed at once (lowest latency), and under heavy load rounds get longer and each push
carries more audio, which costs much less per second of audio (the engine's cost is mostly per
call): the server slows down gracefully instead of falling behind without bound.

Where a round runs is a *backend*:

- ``thread``: a worker thread of the server process. Simple; the engine's Python code then
  shares the GIL with the event loop.
- ``process``: child processes (``serve`` starts one per core), each holding a share of the
  streams' engine state; a round is one message each way over each child's socket, which the
  event loop writes and reads itself, and the children run side by side. While the server
  holds few streams (``INLINE_STREAMS``), their rounds run on the event loop itself, and the
  stream that takes the count past that moves them to the children.

Streams of a round are pushed together with the engine's ``push_many_blocks([(stream,
samples)])``, which runs their LSTM steps as one batched call per time step (falling back to
one ``push_block`` per stream where the engine has no ``push_many_blocks``). Each stream's new
frames are encoded as viseme event texts where the round ran (``encode_blocks``), so the event
loop only sends them. 16-bit mono audio, the usual, also goes there as it came, its bytes
decoded by the round for all its streams at once (``samples_in``).
"""
from __future__ import annotations

import asyncio
import itertools
import logging
import os
import pickle
import socket
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

BACKENDS = ("thread", "process")
log = logging.getLogger("live2d_sync.server.engine")


def new_stream(sample_rate: int, fps: float, mouth_set: str, model: str | None = None):
    """A fresh engine stream (imported here so the server imports without loading the model).
    ``model``: an ONNX file (None: the shipped model); each file loads once (engine.model.load_model)."""
    from live2d_sync.engine.lipsync import LipSync
    fps_arg: float | int = int(fps) if float(fps).is_integer() else fps
    return LipSync(sample_rate=sample_rate, fps=fps_arg, mouth_set=mouth_set, model=model)


def _loop_stream(sample_rate: int, fps: float, mouth_set: str, model: str | None, any_rate: bool):
    """:func:`new_stream` for the event loop, or None for a stream that would resample its input
    (unless ``any_rate``): it cannot pickle, so it could never move to an engine process, and is
    made there instead, once."""
    from live2d_sync.engine.model import load_model
    if not any_rate and load_model(model).info.features.sample_rate != sample_rate:
        return None
    return new_stream(sample_rate, fps, mouth_set, model)


def _batched_push():
    try:
        from live2d_sync.engine import lipsync
        return getattr(lipsync, "push_many_blocks", None)
    except ImportError:
        return None


_ENCODERS: dict[tuple, Any] = {}


def _encoder(stream):
    key = (stream.fps, stream.mouth_set)
    enc = _ENCODERS.get(key)
    if enc is None:
        from .protocol import VisemeEncoder
        enc = _ENCODERS[key] = VisemeEncoder(stream.fps, stream.mouth_set)
    return enc


def encode_blocks(stream, blocks) -> tuple[int, list[str], list[str], bytes]:
    """A push's frame blocks -> (first frame, the viseme event texts, the mouths, the texts as
    websocket frames), encoded where the round ran (the engine thread or process), once for all
    of the room's recipients."""
    return encode_round([(stream, blocks)])[0]


def encode_round(entries: list[tuple[Any, list]]) -> list[tuple[int, list[str], list[str], bytes]]:
    """:func:`encode_blocks` for every stream of a round, spelling all their numbers at once."""
    from live2d_sync.engine.lipsync import FrameBlock

    from .protocol import viseme_events_many, ws_text_frames
    pairs, owner = [], []
    for i, (stream, blocks) in enumerate(entries):
        # A push and a flush in one round: one block of consecutive frames.
        b = blocks[0] if len(blocks) == 1 else FrameBlock.concat(blocks)
        if len(b.viseme):
            pairs.append((_encoder(stream), b))
            owner.append(i)
    out: list = [EMPTY] * len(entries)
    if not pairs:
        return out
    texts_of, names_of = viseme_events_many(pairs)
    for i, (_, b), texts, names in zip(owner, pairs, texts_of, names_of):
        out[i] = (int(b.start), texts, names, ws_text_frames(texts))
    return out


EMPTY: tuple[int, list[str], list[str], bytes] = (0, [], [], b"")


def samples_in(x: np.ndarray | bytes) -> int:
    """Samples in a block of a stream's audio: float32 samples, or the bytes of 16-bit
    little-endian mono ones (PcmDecoder.feed_block), which the round decodes."""
    return len(x) >> 1 if type(x) is bytes else len(x)


def run_round(work: list[tuple[Any, np.ndarray | bytes | None, bool]], batched=None) -> list[tuple[Any, BaseException | None]]:
    """[(stream, audio or None, flush)] -> [((first frame, texts, mouths), None) or (None, error)],
    one per entry: the frames each stream's push (and flush) made, as encoded viseme events.

    One stream's failure is that stream's error only."""
    raw = [i for i, (_, x, _) in enumerate(work) if type(x) is bytes]
    if raw:
        from .protocol import pcm16_samples
        work = list(work)
        for i, x in zip(raw, pcm16_samples([work[i][1] for i in raw])):
            work[i] = (work[i][0], x, work[i][2])
    blocks: list[list] = [[] for _ in work]
    errors: list[BaseException | None] = [None] * len(work)
    pushes = [(i, s, x) for i, (s, x, _) in enumerate(work) if x is not None]
    if batched is not None and len(pushes) > 1:
        try:
            outs = batched([(s, x) for _, s, x in pushes])
            for (i, _, _), b in zip(pushes, outs):
                blocks[i].append(b)
        except Exception as e:
            # Streams may have advanced part-way, so none of them can be retried alone; audio
            # that passed the protocol's checks does not get here short of an engine bug.
            for i, _, _ in pushes:
                errors[i] = e
        pushes = []
    for i, s, x in pushes:
        try:
            blocks[i].append(s.push_block(x))
        except Exception as e:
            errors[i] = e
    for i, (s, _, flush) in enumerate(work):
        if flush and errors[i] is None:
            try:
                blocks[i].append(s.flush_block())
            except Exception as e:
                errors[i] = e
    ok = [i for i in range(len(work)) if errors[i] is None]
    try:
        encoded = encode_round([(work[i][0], blocks[i]) for i in ok])
    except Exception as e:  # a bug in the encoder: every stream of the round learns it
        encoded = [None] * len(ok)
        for i in ok:
            errors[i] = e
    results: list[tuple[Any, BaseException | None]] = [(None, e) for e in errors]
    for i, enc in zip(ok, encoded):
        if errors[i] is None:
            results[i] = (enc, None)
    return results


class ThreadBackend:
    """Rounds on a worker thread, streams are engine objects in this process."""

    name = "thread"
    processes = 0   # engine processes: none, the rounds run in the server's own

    def __init__(self):
        self._batched = _batched_push()
        self._executor = ThreadPoolExecutor(1, thread_name_prefix="live2d-engine")

    @property
    def batched(self) -> bool:
        return self._batched is not None

    async def new_stream(self, sample_rate: int, fps: float, mouth_set: str, model: str | None = None,
                         child: int | None = None):
        # On the worker thread: a stream's first model loads its ONNX file.
        return await asyncio.get_running_loop().run_in_executor(
            self._executor, new_stream, sample_rate, fps, mouth_set, model)

    # Where the start-up probes load every model: the worker thread.
    preload_places = (None,)

    def forget(self, drops) -> None:
        """Nothing to count: this backend places no streams."""

    def stats(self) -> dict[str, int]:
        return {}

    async def round(self, work) -> list:
        return await asyncio.get_running_loop().run_in_executor(self._executor, run_round, work, self._batched)

    async def close(self) -> None:
        self._executor.shutdown(wait=False, cancel_futures=True)


@dataclass(frozen=True)
class RemoteStream:
    """A stream of the process backend, by id: its engine state lives on the event loop or in
    an engine process, as ProcessBackend places and moves it."""

    id: int
    sample_rate: int
    lookahead_ms: float


# A stream's home when its rounds run on the event loop itself (ProcessBackend.INLINE_STREAMS).
ON_LOOP = -1


def _child_main(conn) -> None:
    """The engine process: holds streams by id, runs what the server sends, one round at a time."""
    batched = _batched_push()
    streams: dict[int, Any] = {}
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "new":
            _, sid, rate, fps, mouth_set, model = msg
            try:
                s = new_stream(rate, fps, mouth_set, model)
                streams[sid] = s
                conn.send((float(s.lookahead_ms), None))
            except Exception as e:
                conn.send((None, e))
        elif kind == "adopt":
            # Streams moved here from the event loop: each one's pickled state (LipSync pickles).
            errors = []
            for sid, blob in msg[1]:
                try:
                    streams[sid] = pickle.loads(blob)
                    errors.append(None)
                except Exception as e:
                    errors.append(e)
            conn.send(errors)
        elif kind == "round":
            _, work, drops = msg
            for sid in drops:
                streams.pop(sid, None)
            present = [(i, streams[sid], x, flush) for i, (sid, x, flush) in enumerate(work) if sid in streams]
            out: list = [(None, KeyError("the stream is gone from the engine process"))] * len(work)
            for (i, _, _, _), r in zip(present, run_round([(st, x, f) for _, st, x, f in present], batched)):
                out[i] = r
            for (sid, _, flush), (_, exc) in zip(work, out):
                if flush or exc is not None:
                    streams.pop(sid, None)
            try:
                conn.send(out)
            except Exception:  # an error that does not pickle: send its text instead
                conn.send([(f, None if e is None else RuntimeError(f"{type(e).__name__}: {e}")) for f, e in out])
        elif kind == "stop":
            return


class _Link(asyncio.Protocol):
    """The event loop's end of an engine process's socket: messages framed as
    ``multiprocessing``'s Connection frames them (a 4-byte big-endian length, or -1 and an
    8-byte one, then a pickle), each request answered in order. The loop talks to the engine
    processes itself: a thread waiting on their pipes between them took 0.34 ms of the
    server's CPU per stream-second at 40 streams (docs/performance.md, Load)."""

    def __init__(self):
        self.transport: asyncio.Transport | None = None
        self.lost: BaseException | None = None
        self._buf = bytearray()
        self._waiting: deque[asyncio.Future] = deque()

    def connection_made(self, transport) -> None:
        self.transport = transport

    def data_received(self, data: bytes) -> None:
        buf = self._buf
        buf += data
        while len(buf) >= 4:
            n, head = int.from_bytes(buf[:4], "big", signed=True), 4
            if n == -1:
                if len(buf) < 12:
                    return
                n, head = int.from_bytes(buf[4:12], "big"), 12
            if len(buf) < head + n:
                return
            payload = bytes(buf[head:head + n])
            del buf[:head + n]
            fut = self._waiting.popleft() if self._waiting else None
            if fut is not None and not fut.done():
                try:
                    fut.set_result(pickle.loads(payload))
                except Exception as e:   # an answer that does not unpickle
                    fut.set_exception(e)

    def connection_lost(self, exc) -> None:
        self.lost = exc or EOFError("the engine process closed its socket")
        while self._waiting:
            fut = self._waiting.popleft()
            if not fut.done():
                fut.set_exception(self.lost)

    def request(self, msg, answer: bool = True) -> asyncio.Future | None:
        """Send ``msg``; a future of the process's answer (None with ``answer=False``)."""
        fut = asyncio.get_running_loop().create_future() if answer else None
        if self.lost is not None or self.transport is None or self.transport.is_closing():
            if fut is not None:
                fut.set_exception(self.lost or EOFError("the engine process's socket is closed"))
            return fut
        data = pickle.dumps(msg, pickle.HIGHEST_PROTOCOL)
        head = len(data).to_bytes(4, "big", signed=True) if len(data) < 2 ** 31 - 1 \
            else (-1).to_bytes(4, "big", signed=True) + len(data).to_bytes(8, "big")
        self.transport.write(head + data)
        if fut is not None:
            self._waiting.append(fut)
        return fut


_LINK_ERRORS = (EOFError, OSError)   # a link's failures: the process on the other end is gone


class _Child:
    """One engine process and the loop's link to it; restarted when found dead."""

    def __init__(self):
        self.proc = None
        self.link: _Link | None = None
        self.streams: set[int] = set()   # ids of the streams it holds
        self.generation = 0              # how many times it has been started
        self.lost: RuntimeError | None = None   # what the streams of earlier starts learn

    @property
    def alive(self) -> bool:
        return self.proc is not None and self.proc.is_alive() and self.link is not None and self.link.lost is None

    def _spawn(self) -> int:
        """Start the process (in a thread: an interpreter takes tens of ms to start); the
        parent's end of its socket, as a file descriptor."""
        import multiprocessing as mp
        ctx = mp.get_context("spawn")  # never fork a process that runs an event loop and threads
        parent, child = ctx.Pipe()
        proc = ctx.Process(target=_child_main, args=(child,), name="live2d-engine", daemon=True)
        proc.start()
        child.close()
        fd = os.dup(parent.fileno())
        parent.close()
        self.proc = proc
        return fd

    async def ensure(self) -> None:
        if self.alive:
            return
        if self.generation and self.proc is not None:   # found dead, not yet reported (died() was not called)
            self.died("its socket closed" if self.proc.is_alive() else f"exit code {self.proc.exitcode}")
        loop = asyncio.get_running_loop()
        fd = await loop.run_in_executor(None, self._spawn)
        _, self.link = await loop.create_connection(_Link, sock=socket.socket(fileno=fd))
        self.streams.clear()             # a new process holds none of the old one's streams
        self.generation += 1

    def died(self, e) -> RuntimeError:
        """The process is gone, or its socket is (``e``: how it was found so): its streams are
        lost, and a process still running without its socket is stopped."""
        if self.proc is not None and self.proc.is_alive():
            self.proc.kill()
        self.proc = None
        self._drop_link()
        self.lost = RuntimeError(f"the engine process died ({e}); its streams are lost")
        return self.lost

    async def close(self) -> None:
        proc = self.proc
        if proc is not None and proc.is_alive():
            if self.link is not None:
                self.link.request(("stop",), answer=False)
            await asyncio.get_running_loop().run_in_executor(None, proc.join, 5)
            if proc.is_alive():
                proc.kill()
        self.proc = None
        self._drop_link()

    def _drop_link(self) -> None:
        if self.link is not None and self.link.transport is not None:
            self.link.transport.close()
        self.link = None


class ProcessBackend:
    """Rounds in ``processes`` child processes, each holding a share of the streams, and, while
    the server holds few streams, on the event loop itself. A round sends every child its
    streams' audio before running the loop's share and before waiting for any child, so the
    children run side by side on their own cores. Runs on the event loop (one request at a
    time: the worker's task); a dead child is restarted and the streams it held fail, saying so."""

    name = "process"
    # A new stream goes to the first child holding fewer than this many, else to the one holding
    # fewest: a round costs each child it wakes about a millisecond whatever its size (a child
    # woken from sleep starts cold), so light loads share one child's rounds, and heavy loads
    # are still split evenly (docs/performance.md, Load).
    FILL_STREAMS = 48
    # Up to this many streams at the model's sample rate, while no child holds any, run their
    # rounds on the event loop: no child to wake, no audio and frames across a socket (4-5 %
    # less server CPU at 40 streams, 20 % at 64, where two children would wake). The stream that
    # takes the count past it sends them all to the children (each one's state pickled, so it
    # goes on exactly), where heavy loads run: at 80-100 on the loop p99 rose by 30-40 ms.
    INLINE_STREAMS = 64

    def __init__(self, processes: int = 1, fill_streams: int | None = None, inline_streams: int | None = None):
        if processes < 1:
            raise ValueError(f"engine processes must be at least 1, not {processes}")
        self.fill_streams = self.FILL_STREAMS if fill_streams is None else fill_streams
        self.inline_streams = self.INLINE_STREAMS if inline_streams is None else inline_streams
        self._ids = itertools.count(1)
        self._children = [_Child() for _ in range(processes)]
        self._batched = _batched_push()
        self._on_loop: dict[int, Any] = {}               # id -> engine stream, of those run on the loop
        self._home: dict[int, tuple[int, int]] = {}      # id -> (child, or ON_LOOP; that child's generation)
        self._dropped: dict[int, list[int]] = {}         # child -> ids it is to forget with its next round
        self._lost: dict[int, BaseException] = {}        # id -> why it failed on its way to a child
        self.moved = 0                                   # streams moved from the loop to a child

    @property
    def processes(self) -> int:
        return len(self._children)

    @property
    def batched(self) -> bool:
        return self._batched is not None

    @property
    def preload_places(self) -> tuple[int, ...]:
        """Where the start-up probes load every model: each child, and the loop when it runs streams."""
        return (*range(len(self._children)), *((ON_LOOP,) if self.inline_streams else ()))

    def held(self) -> int:
        return len(self._on_loop) + sum(len(c.streams) for c in self._children)

    def stats(self) -> dict[str, int]:
        return {"streams_on_loop": len(self._on_loop), "streams_moved": self.moved}

    async def new_stream(self, sample_rate: int, fps: float, mouth_set: str, model: str | None = None,
                         child: int | None = None) -> RemoteStream:
        """``child``: the engine process to hold it, or ON_LOOP (None: INLINE_STREAMS and
        FILL_STREAMS choose)."""
        sid = next(self._ids)
        if child == ON_LOOP or (child is None and len(self._on_loop) < self.inline_streams
                                and not any(c.streams for c in self._children)):
            # On a worker thread: a model's first stream loads its ONNX file.
            s = await asyncio.get_running_loop().run_in_executor(None, _loop_stream, sample_rate, fps, mouth_set,
                                                                 model, child == ON_LOOP)
            if s is not None:
                self._on_loop[sid] = s
                self._home[sid] = (ON_LOOP, 0)
                return RemoteStream(sid, sample_rate, float(s.lookahead_ms))
        k = child if child is not None else self._place()
        holder = self._children[k]
        await holder.ensure()
        try:
            lookahead, exc = await holder.link.request(("new", sid, sample_rate, fps, mouth_set, model))
        except _LINK_ERRORS as e:
            raise holder.died(e) from None
        if exc is not None:
            raise exc
        holder.streams.add(sid)
        self._home[sid] = (k, holder.generation)
        return RemoteStream(sid, sample_rate, lookahead)

    def forget(self, drops) -> None:
        """Stop counting these streams as held, before the round that places this round's new
        streams (the children forget theirs with the next round)."""
        for s in drops:
            k, generation = self._home.pop(s.id, (None, 0))
            self._lost.pop(s.id, None)
            if k == ON_LOOP:
                self._on_loop.pop(s.id, None)
            elif k is not None and generation == self._children[k].generation:
                self._children[k].streams.discard(s.id)
                self._dropped.setdefault(k, []).append(s.id)

    def _place(self) -> int:
        held = [len(c.streams) for c in self._children]
        return next((k for k, n in enumerate(held) if n < self.fill_streams),
                    min(range(len(held)), key=held.__getitem__))

    async def _move_to_children(self) -> None:
        """Every stream on the loop that can move, to the children (FILL_STREAMS places them)."""
        t0 = time.perf_counter()
        try:
            for child in self._children:
                await child.ensure()
        except Exception as e:    # no process to take them: they keep running here
            log.warning("streams stay on the event loop: an engine process did not start (%s)", e)
            return
        parts: dict[int, list[tuple[int, bytes]]] = {}
        for sid, s in list(self._on_loop.items()):
            if not s.can_pickle:      # a resampling stream (a start-up probe): it stays
                continue
            k = self._place()
            parts.setdefault(k, []).append((sid, pickle.dumps(s, pickle.HIGHEST_PROTOCOL)))
            self._children[k].streams.add(sid)
            self._home[sid] = (k, self._children[k].generation)
            del self._on_loop[sid]
        sent = [(self._children[k], items, self._children[k].link.request(("adopt", items)))
                for k, items in parts.items()]
        for child, items, answer in sent:
            try:
                errors = await answer
            except _LINK_ERRORS as e:
                errors = [child.died(e)] * len(items)
            for (sid, _), e in zip(items, errors):
                if e is None:
                    self.moved += 1
                else:
                    child.streams.discard(sid)
                    self._home.pop(sid, None)
                    self._lost[sid] = e
        log.info("%d streams moved from the event loop to the engine processes in %.1f ms",
                 sum(map(len, parts.values())), 1000 * (time.perf_counter() - t0))

    async def round(self, work) -> list:
        for child in self._children:
            if child.generation and not child.alive:   # died since the last round
                await child.ensure()
        if self._on_loop and self.held() > self.inline_streams and any(s.can_pickle for s in self._on_loop.values()):
            await self._move_to_children()
        out: list = [None] * len(work)
        parts: dict[int, tuple[list, list]] = {}   # child -> (work index, items)
        local = []                                 # (work index, id, audio, flush) of streams on the loop
        for i, (s, x, f) in enumerate(work):
            k, generation = self._home.get(s.id, (None, 0))
            if k == ON_LOOP:
                local.append((i, s.id, x, f))
                continue
            if k is None:
                out[i] = (None, self._lost.pop(s.id, None) or KeyError("the stream is gone from the engine"))
                continue
            child = self._children[k]
            if generation != child.generation:           # held by a start that died
                out[i] = (None, child.lost)
                continue
            part = parts.setdefault(k, ([], []))
            part[0].append(i)
            part[1].append((s.id, x, f))
        dropped, self._dropped = self._dropped, {}
        for k in dropped:
            parts.setdefault(k, ([], []))
        # Every child gets its round before the loop's share runs and any answer is awaited.
        sent = [(self._children[k], idx, items, self._children[k].link.request(("round", items, dropped.get(k, []))))
                for k, (idx, items) in parts.items()]
        if local:
            results = run_round([(self._on_loop[sid], x, f) for _, sid, x, f in local], self._batched)
            for (i, sid, _, flush), r in zip(local, results):
                out[i] = r
                if flush or r[1] is not None:
                    self._on_loop.pop(sid, None)
                    self._home.pop(sid, None)
        for child, idx, items, answer in sent:
            try:
                got = await answer
            except _LINK_ERRORS as e:
                err = child.died(e)
                got = [(None, err)] * len(idx)
            for i, (sid, _, flush), r in zip(idx, items, got):
                out[i] = r
                if flush or r[1] is not None:
                    child.streams.discard(sid)
                    self._home.pop(sid, None)
        return out

    async def close(self) -> None:
        self._on_loop.clear()
        for child in self._children:
            await child.close()


# How recent a stream's newest message must be to wait for the next round (StreamJob.take): the
# messages' jitter at a round's edge; a wider margin holds streams that never alternate, each
# then a round behind for good (docs/performance.md, Load).
HOLD_S = 0.002
# Publishers' sockets, when read once per round, are read this long before the round is due, so
# their audio is in before the round's timer wakes the worker.
READ_LEAD_S = 0.001
# Rounds of more streams read their audio as it comes: a batch's reading delays its round (p50
# +5 ms at 140 streams uncapped), and a busy loop already reads several sockets per wake-up.
BATCHED_READS_MAX_STREAMS = 64
# Reads in a row that each brought a round's audio, after which a stream a block behind catches up.
CATCH_UP_ROUNDS = 8


class StreamJob:
    """One stream's place in the worker: its engine stream, audio waiting for a round, and
    where its frames go (``on_frames`` runs on the event loop, in order)."""

    def __init__(self, stream: Any, on_frames: Callable[[Any], None], max_round_samples: int):
        self.stream = stream
        self.on_frames = on_frames
        self.max_round_samples = max_round_samples
        self.pending: deque[np.ndarray | bytes] = deque()   # blocks as samples_in() counts them
        self.pending_samples = 0
        self.flush_future: asyncio.Future | None = None
        self.error: BaseException | None = None
        self.closed = False
        self.drained = asyncio.Event()
        self.drained.set()
        self.fed_s: deque[float] = deque()  # when each waiting block arrived (perf_counter), block by block
        self.steady_reads = 0               # batched reads in a row that brought a round's audio

    def take(self, now: float = 0.0, round_samples: int = 0, read_s: float = 0.0) -> np.ndarray | bytes | None:
        """Up to max_round_samples of waiting audio, as one block (None if there is none).

        With ``round_samples`` (a round period's audio): the newest block, if it came less than
        HOLD_S before ``now`` and the others hold at least that much, waits for the next round.
        A stream whose messages arrive just at the round's edge would otherwise push one and
        three of them by turns, each such push one the engine's array stages take alone; held,
        it pushes two every round, as a stream whose messages come just after the edge does.

        ``read_s``: the blocks were read in batches, the last one when the round was due, this
        long after the one before (the round period; 0: each block as it came). Every block is
        then just read, so the newest waits whenever the rest holds a round's audio, unless the
        stream has brought exactly a round's audio to each of its last CATCH_UP_ROUNDS reads:
        then it is on time again and pushes all it has, not a block behind for good."""
        if not self.pending:
            return None
        if read_s:
            new = sum(samples_in(x) for x, t in zip(self.pending, self.fed_s) if t > now - 0.5 * read_s)
            self.steady_reads = self.steady_reads + 1 if new == round_samples else 0
            may_hold = self.steady_reads < CATCH_UP_ROUNDS
        else:
            may_hold = self.fed_s[-1] > now - HOLD_S
        held = 1 if (round_samples and len(self.pending) > 1 and may_hold
                     and self.pending_samples - samples_in(self.pending[-1]) >= round_samples) else 0
        out, n = [], 0
        while len(self.pending) > held and n < self.max_round_samples:
            x, fed = self.pending.popleft(), self.fed_s.popleft()
            room, m = self.max_round_samples - n, samples_in(x)
            if m > room:
                cut = 2 * room if type(x) is bytes else room
                self.pending.appendleft(x[cut:])
                self.fed_s.appendleft(fed)
                x, m = x[:cut], room
            out.append(x)
            n += m
        self.pending_samples -= n
        if len(out) == 1:
            return out[0]
        return b"".join(out) if type(out[0]) is bytes else np.concatenate(out)


class RoundClock:
    """When the engine's next round is due. A round of ``full_streams`` or more streams is due
    ``period_s`` after the last one was due, not after it began, so the worker's late wake-ups
    do not add up to rounds longer than the period (in which a stream's 20 ms messages would
    go three to a round now and then, a push the engine's array stages take alone); fewer
    streams wait proportionally less. Re-anchored at a round that starts a period or more late
    (after a pause, or after rounds longer than the period)."""

    def __init__(self, period_s: float, full_streams: int):
        self.period_s = period_s
        self.full_streams = full_streams
        self._due: float | None = None        # when the next round is due (None: at once)
        self._period = 0.0                    # the wait that made it due

    def due(self) -> float | None:
        return self._due

    @property
    def period(self) -> float:
        """The wait that made the next round due, in seconds (0: none)."""
        return self._period if self._due is not None else 0.0

    def started(self, t: float, streams: int) -> None:
        """A round of ``streams`` streams began at ``t`` (perf_counter seconds)."""
        period = self.period_s * min(1.0, streams / self.full_streams)
        if not period or not streams:
            self._due = None
            return
        on_time = self._due is not None and t - self._due < self._period
        self._due = (self._due if on_time else t) + period
        self._period = period


class EngineWorker:
    # Rounds start at most every ROUND_PERIOD_MS once a round carries FULL_PACE_STREAMS streams
    # (proportionally less for fewer, so a lone stream waits ~2 ms): the engine's cost is
    # mostly per push, so under load each push carries this much audio at least, for a bounded
    # wait (docs/performance.md, Load; 30 ms trims p95 by about 10 ms for 15 % more CPU).
    ROUND_PERIOD_MS = 40.0
    FULL_PACE_STREAMS = 16

    def __init__(self, backend: str = "thread", history: int = 4096, round_period_ms: float | None = None,
                 processes: int = 1, fill_streams: int | None = None, inline_streams: int | None = None):
        self.round_period_s = (self.ROUND_PERIOD_MS if round_period_ms is None else round_period_ms) / 1000.0
        self._clock = RoundClock(self.round_period_s, self.FULL_PACE_STREAMS)
        if backend not in BACKENDS:
            raise ValueError(f"engine backend {backend!r} is not one of {', '.join(BACKENDS)}")
        self.backend = (ProcessBackend(processes, fill_streams, inline_streams) if backend == "process"
                        else ThreadBackend())
        self._jobs: set[StreamJob] = set()      # jobs with audio or a flush waiting
        self._calls: list[tuple[tuple, asyncio.Future]] = []
        self._drops: list[Any] = []             # streams to forget in the next round
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._defer_reads_until: Callable[[float | None], None] | None = None
        self._reads_batched = False             # this round's audio was read in one batch, just before it
        # For /v1/stats and the benchmarks.
        self.rounds = 0
        self.rounds_read_batched = 0            # rounds whose audio was read in one batch (RoundLoop)
        self.pushes = 0
        self.busy_s = 0.0
        self.round_ms: deque[float] = deque(maxlen=history)
        self.round_size: deque[int] = deque(maxlen=history)
        self.push_ms_audio: deque[float] = deque(maxlen=history)
        self.wait_ms: deque[float] = deque(maxlen=history)

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._task = self._loop.create_task(self._run(), name="engine-worker")
        # On a RoundLoop (server/eventloop.py) publishers' sockets are read when the next round
        # is due, so every block a round takes has just arrived.
        self._defer_reads_until = getattr(self._loop, "defer_reads_until", None)

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        for job in self._jobs:
            if job.flush_future and not job.flush_future.done():
                job.flush_future.set_exception(RuntimeError("engine worker closed"))
        for _, fut in self._calls:
            if not fut.done():
                fut.set_exception(RuntimeError("engine worker closed"))
        await self.backend.close()

    # --- the API the drivers use ---------------------------------------------------------------
    async def new_stream(self, sample_rate: int, fps: float, mouth_set: str, model: str | None = None,
                         child: int | None = None):
        """A new engine stream (``.lookahead_ms``, ``.sample_rate``); ValueError if refused.
        ``model``: an ONNX file (None: the shipped model); ``child``: the engine process to
        hold it (None: the backend chooses)."""
        fut = self._loop.create_future()
        self._calls.append(((sample_rate, fps, mouth_set, model, child), fut))
        self._wake.set()
        return await fut

    def job(self, stream: Any, on_frames: Callable[[Any], None], sample_rate: int,
            max_round_ms: float = 250.0) -> StreamJob:
        return StreamJob(stream, on_frames, max(1, int(sample_rate * max_round_ms / 1000)))

    def feed(self, job: StreamJob, samples: np.ndarray | bytes) -> None:
        """Queue audio for the stream's next round (float32 samples, or the bytes of 16-bit
        mono ones: see samples_in); never blocks."""
        if job.error is not None:
            raise job.error
        if job.closed or not len(samples):
            return
        job.pending.append(samples)
        job.pending_samples += samples_in(samples)
        job.fed_s.append(time.perf_counter())
        job.drained.clear()
        self._jobs.add(job)
        self._wake.set()

    async def flush(self, job: StreamJob) -> None:
        """Process the remaining audio, then end the stream; its frames have all gone to
        ``on_frames`` when this returns."""
        if job.error is not None:
            raise job.error
        job.flush_future = self._loop.create_future()
        self._jobs.add(job)
        self._wake.set()
        await job.flush_future

    def close_job(self, job: StreamJob) -> None:
        """The stream is over or gone: drop its audio, deliver nothing more, free its state."""
        if not job.closed:
            job.closed = True
            self._drops.append(job.stream)
            if self._wake is not None:
                self._wake.set()       # free its state now, not at the next stream's audio
        job.pending.clear()
        job.fed_s.clear()
        job.pending_samples = 0
        self._jobs.discard(job)
        job.drained.set()

    # --- rounds ---------------------------------------------------------------------------------
    async def _backend_round(self, calls, work, drops):
        """The new streams asked for, then the round: [(stream or None, error)], [results]."""
        if drops:
            self.backend.forget(drops)     # before placing this round's new streams
        call_results = []
        for args, _ in calls:
            try:
                call_results.append((await self.backend.new_stream(*args), None))
            except Exception as e:
                call_results.append((None, e))
        if not work and not drops:
            return call_results, []
        return call_results, await self.backend.round(work)

    async def _run(self) -> None:
        assert self._wake is not None and self._loop is not None
        while True:
            await self._wake.wait()
            due = self._clock.due()
            if due is not None and (wait := due - time.perf_counter()) > 0.0005:
                await asyncio.sleep(wait)
            self._wake.clear()
            calls, self._calls = self._calls, []
            drops, self._drops = self._drops, []
            work = []
            now = time.perf_counter()
            period = self._clock.period
            for job in list(self._jobs):
                first_fed = job.fed_s[0] if job.fed_s else now
                x = job.take(now, 0 if job.flush_future is not None else int(period * job.stream.sample_rate),
                             period if self._reads_batched else 0.0)
                flush = job.flush_future is not None and not job.pending
                if x is None and not flush:
                    self._jobs.discard(job)
                    continue
                if x is not None:
                    self.wait_ms.append(1000 * (now - first_fed))
                work.append((job, x, flush))
                if not job.pending and not flush:
                    self._jobs.discard(job)
            if not work and not calls and not drops:
                continue
            t0 = time.perf_counter()
            self.rounds_read_batched += bool(work) and self._reads_batched
            self._clock.started(t0, len(work))
            if self._defer_reads_until is not None:
                # Full-period rounds of up to BATCHED_READS_MAX_STREAMS: the publishers' audio is
                # read just before the next round.
                due = self._clock.due()
                self._reads_batched = (due is not None and self._clock.period >= self.round_period_s
                                       and len(work) <= BATCHED_READS_MAX_STREAMS)
                self._defer_reads_until(due - READ_LEAD_S if self._reads_batched else None)
            try:
                call_results, results = await self._backend_round(calls, [(j.stream, x, f) for j, x, f in work], drops)
            except Exception as e:  # the round itself failed: everyone in it learns why
                call_results = [(None, e)] * len(calls)
                results = [(None, e)] * len(work)
            t1 = time.perf_counter()
            if work:
                self.rounds += 1
                self.pushes += len(work)
                self.busy_s += t1 - t0
                self.round_ms.append(1000 * (t1 - t0))
                self.round_size.append(len(work))
            for (_, fut), (value, exc) in zip(calls, call_results):
                if not fut.done():
                    fut.set_exception(exc) if exc is not None else fut.set_result(value)
            for (job, x, flush), (frames, exc) in zip(work, results):
                if x is not None:
                    self.push_ms_audio.append(1000.0 * samples_in(x) / max(1, job.stream.sample_rate))
                if job.closed:
                    continue
                if exc is not None:
                    job.error = exc
                    self._jobs.discard(job)
                    if job.flush_future and not job.flush_future.done():
                        job.flush_future.set_exception(exc)
                    job.on_frames(exc)
                    continue
                if frames[1]:
                    job.on_frames(frames)
                if flush and job.flush_future and not job.flush_future.done():
                    job.flush_future.set_result(None)
                    job.flush_future = None
                    self._jobs.discard(job)
                if not job.pending:
                    job.drained.set()
            if self._jobs or self._calls or self._drops:
                self._wake.set()  # audio arrived during the round, or a long backlog

    def stats(self) -> dict[str, Any]:
        def pct(values, q):
            return round(float(np.percentile(np.asarray(values), q)), 3) if values else None
        return {
            "backend": self.backend.name, "batched": bool(self.backend.batched),
            "round_period_ms": round(1000 * self.round_period_s, 3),
            "processes": self.backend.processes,
            "rounds": self.rounds, "rounds_read_batched": self.rounds_read_batched, "pushes": self.pushes, "busy_s": round(self.busy_s, 3),
            "streams_waiting": len(self._jobs),
            "round_ms_p50": pct(self.round_ms, 50), "round_ms_p95": pct(self.round_ms, 95),
            "round_ms_p99": pct(self.round_ms, 99),
            "queue_wait_ms_p50": pct(self.wait_ms, 50), "queue_wait_ms_p95": pct(self.wait_ms, 95),
            "push_audio_ms_p50": pct(self.push_ms_audio, 50), "push_audio_ms_p95": pct(self.push_ms_audio, 95),
            "round_size_mean": round(float(np.mean(self.round_size)), 2) if self.round_size else None,
            "round_size_max": max(self.round_size) if self.round_size else None,
            **self.backend.stats(),
        }
