"""The one place where the server calls the engine.

Every stream's audio goes through ``EngineWorker``: publishers *feed* audio without waiting,
and a single worker thread runs *rounds*. A round takes, for every stream, all the audio that
arrived since its last round and pushes it in one call. So under light load each 20 ms message
is processed at once (lowest latency), and under heavy load rounds get longer and each push
carries more audio, which costs much less per second of audio (the engine's cost is mostly per
call), so the server slows down gracefully instead of falling behind without bound.

The engine never runs on the event loop, and there is one executor hop per round rather than
per message. A batched engine (one LSTM call for all streams of a round) slots in at
``_run_round``: if ``live2d_sync.lipsync`` provides ``push_many(streams, samples)``, it is used.
"""
from __future__ import annotations

import asyncio
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from typing import Any, Callable

import numpy as np


class StreamJob:
    """One stream's place in the worker: its engine object, audio waiting for a round, and
    where its frames go (``on_frames`` runs on the event loop, in order)."""

    def __init__(self, stream: Any, on_frames: Callable[[list], None], max_round_samples: int):
        self.stream = stream
        self.on_frames = on_frames
        self.max_round_samples = max_round_samples
        self.pending: deque[np.ndarray] = deque()
        self.pending_samples = 0
        self.flush_future: asyncio.Future | None = None
        self.error: BaseException | None = None
        self.closed = False
        self.drained = asyncio.Event()
        self.drained.set()
        self.fed_s: deque[float] = deque()  # perf_counter of each fed block, for queue-wait stats

    def take(self) -> np.ndarray | None:
        """Up to max_round_samples of pending audio (None if there is none)."""
        if not self.pending:
            return None
        out, n = [], 0
        while self.pending and n < self.max_round_samples:
            x = self.pending.popleft()
            room = self.max_round_samples - n
            if len(x) > room:
                self.pending.appendleft(x[room:])
                x = x[:room]
            out.append(x)
            n += len(x)
        self.pending_samples -= n
        return out[0] if len(out) == 1 else np.concatenate(out)


class EngineWorker:
    def __init__(self, executor: ThreadPoolExecutor | None = None, history: int = 4096):
        self._executor = executor or ThreadPoolExecutor(1, thread_name_prefix="live2d-engine")
        self._own_executor = executor is None
        self._jobs: set[StreamJob] = set()      # jobs with audio or a flush waiting
        self._calls: list[tuple[Callable[[], Any], asyncio.Future]] = []
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._batched = None
        # For /v1/stats and the benchmarks.
        self.rounds = 0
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
        try:
            from live2d_sync import lipsync
            self._batched = getattr(lipsync, "push_many", None)
        except ImportError:
            self._batched = None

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
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)

    # --- the API the drivers use ---------------------------------------------------------------
    def job(self, stream: Any, on_frames: Callable[[list], None], sample_rate: int,
            max_round_ms: float = 250.0) -> StreamJob:
        return StreamJob(stream, on_frames, max(1, int(sample_rate * max_round_ms / 1000)))

    def feed(self, job: StreamJob, samples: np.ndarray) -> None:
        """Queue audio for the stream's next round; never blocks."""
        if job.error is not None:
            raise job.error
        if job.closed or not len(samples):
            return
        job.pending.append(samples)
        job.pending_samples += len(samples)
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
        """The stream is gone (disconnect): drop its audio, deliver nothing more."""
        job.closed = True
        job.pending.clear()
        job.pending_samples = 0
        self._jobs.discard(job)
        job.drained.set()

    async def call(self, fn: Callable[[], Any]) -> Any:
        """Other engine work (creating a stream) in the same thread, between rounds."""
        fut = self._loop.create_future()
        self._calls.append((fn, fut))
        self._wake.set()
        return await fut

    # --- rounds ---------------------------------------------------------------------------------
    async def _run(self) -> None:
        assert self._wake is not None and self._loop is not None
        while True:
            await self._wake.wait()
            self._wake.clear()
            calls, self._calls = self._calls, []
            work = []
            now = time.perf_counter()
            for job in list(self._jobs):
                x = job.take()
                flush = job.flush_future is not None and not job.pending
                if x is None and not flush:
                    self._jobs.discard(job)
                    continue
                if x is not None and job.fed_s:
                    self.wait_ms.append(1000 * (now - job.fed_s[0]))
                    if job.pending:
                        job.fed_s.popleft()
                    else:
                        job.fed_s.clear()
                work.append((job, x, flush))
                if not job.pending and not flush:
                    self._jobs.discard(job)
            if not work and not calls:
                continue
            t0 = time.perf_counter()
            try:
                call_results, results = await self._loop.run_in_executor(
                    self._executor, self._run_round, calls, [(j.stream, x, f) for j, x, f in work], self._batched)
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
            for (fn, fut), (value, exc) in zip(calls, call_results):
                if not fut.done():
                    fut.set_exception(exc) if exc is not None else fut.set_result(value)
            for (job, x, flush), (frames, exc) in zip(work, results):
                if x is not None and job.stream is not None:
                    self.push_ms_audio.append(1000.0 * len(x) / max(1, getattr(job.stream, "sample_rate", 1)))
                if job.closed:
                    continue
                if exc is not None:
                    job.error = exc
                    self._jobs.discard(job)
                    if job.flush_future and not job.flush_future.done():
                        job.flush_future.set_exception(exc)
                    job.on_frames(exc)
                    continue
                if frames:
                    job.on_frames(frames)
                if flush and job.flush_future and not job.flush_future.done():
                    job.flush_future.set_result(None)
                    job.flush_future = None
                    self._jobs.discard(job)
                if not job.pending:
                    job.drained.set()
            if self._jobs:
                self._wake.set()  # audio arrived during the round, or a long backlog

    @staticmethod
    def _run_round(calls, work, batched):
        # The worker thread. One stream's failure is that stream's error only.
        call_results = []
        for fn, _ in calls:
            try:
                call_results.append((fn(), None))
            except Exception as e:
                call_results.append((None, e))
        results: list[tuple[Any, BaseException | None]] = [(None, None)] * len(work)
        pushes = [(i, s, x) for i, (s, x, _) in enumerate(work) if x is not None]
        if batched is not None and len(pushes) > 1:
            try:
                outs = batched([s for _, s, _ in pushes], [x for _, _, x in pushes])
                for (i, _, _), frames in zip(pushes, outs):
                    results[i] = (list(frames), None)
                pushes = []
            except Exception:
                pass  # fall back to one call per stream, which isolates the failing one
        for i, s, x in pushes:
            try:
                results[i] = (s.push(x), None)
            except Exception as e:
                results[i] = (None, e)
        for i, (s, _, flush) in enumerate(work):
            if flush and results[i][1] is None:
                try:
                    results[i] = ((results[i][0] or []) + s.flush(), None)
                except Exception as e:
                    results[i] = (None, e)
        return call_results, results

    def stats(self) -> dict[str, Any]:
        def pct(values, q):
            return round(float(np.percentile(np.asarray(values), q)), 3) if values else None
        return {
            "rounds": self.rounds, "pushes": self.pushes, "busy_s": round(self.busy_s, 3),
            "batched": self._batched is not None, "streams_waiting": len(self._jobs),
            "round_ms_p50": pct(self.round_ms, 50), "round_ms_p95": pct(self.round_ms, 95),
            "round_ms_p99": pct(self.round_ms, 99),
            "queue_wait_ms_p50": pct(self.wait_ms, 50), "queue_wait_ms_p95": pct(self.wait_ms, 95),
            "push_audio_ms_p50": pct(self.push_ms_audio, 50), "push_audio_ms_p95": pct(self.push_ms_audio, 95),
            "round_size_mean": round(float(np.mean(self.round_size)), 2) if self.round_size else None,
            "round_size_max": max(self.round_size) if self.round_size else None,
        }


def new_stream(sample_rate: int, fps: float, mouth_set: str):
    """A fresh engine stream (imported here so the server module imports without the model)."""
    from live2d_sync.lipsync import LipSync
    fps_arg: float | int = int(fps) if float(fps).is_integer() else fps
    return LipSync(sample_rate=sample_rate, fps=fps_arg, mouth_set=mouth_set)
