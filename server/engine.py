"""The one place where the server calls the engine.

Every stream's engine work goes through ``EngineWorker``: requests from all streams queue up
while the worker thread is busy and are then run together as one *round* in one executor hop.
That keeps the event loop free (the engine never runs on it), costs one thread switch per
round rather than per 20 ms message, and is where a batched engine (one LSTM call for all
streams of a round) slots in: see ``_run_round``.
"""
from __future__ import annotations

import asyncio
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np


@dataclass
class _Op:
    kind: str  # "push" | "flush" | "call"
    stream: Any
    arg: Any
    future: asyncio.Future
    queued_s: float = field(default_factory=time.perf_counter)


class EngineWorker:
    def __init__(self, executor: ThreadPoolExecutor | None = None, history: int = 4096):
        self._executor = executor or ThreadPoolExecutor(1, thread_name_prefix="live2d-engine")
        self._own_executor = executor is None
        self._pending: list[_Op] = []
        self._wake: asyncio.Event | None = None
        self._task: asyncio.Task | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        # For /v1/stats and the benchmarks: recent round sizes and durations.
        self.rounds = 0
        self.ops = 0
        self.busy_s = 0.0
        self.round_ms: deque[float] = deque(maxlen=history)
        self.round_size: deque[int] = deque(maxlen=history)
        self.wait_ms: deque[float] = deque(maxlen=history)

    def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._task = self._loop.create_task(self._run(), name="engine-worker")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
            self._task = None
        for op in self._pending:
            if not op.future.done():
                op.future.set_exception(RuntimeError("engine worker closed"))
        self._pending.clear()
        if self._own_executor:
            self._executor.shutdown(wait=False, cancel_futures=True)

    def _submit(self, kind: str, stream: Any, arg: Any) -> asyncio.Future:
        assert self._loop is not None and self._wake is not None, "EngineWorker.start() first"
        fut = self._loop.create_future()
        self._pending.append(_Op(kind, stream, arg, fut))
        self._wake.set()
        return fut

    async def push(self, stream: Any, samples: np.ndarray) -> list:
        """``stream.push(samples)`` on the worker; at most one op per stream should be pending
        (callers await each), which keeps a stream's calls in order."""
        return await self._submit("push", stream, samples)

    async def flush(self, stream: Any) -> list:
        return await self._submit("flush", stream, None)

    async def call(self, fn: Callable[[], Any]) -> Any:
        """Any other engine work (creating a stream, an offline export) in the same queue, so
        the engine is never entered from two threads at once."""
        return await self._submit("call", None, fn)

    async def _run(self) -> None:
        assert self._wake is not None and self._loop is not None
        while True:
            await self._wake.wait()
            self._wake.clear()
            if not self._pending:
                continue
            ops, self._pending = self._pending, []
            t0 = time.perf_counter()
            try:
                results = await self._loop.run_in_executor(self._executor, self._run_round, ops)
            except Exception as e:  # the round itself failed: every op in it learns why
                results = [(None, e)] * len(ops)
            t1 = time.perf_counter()
            self.rounds += 1
            self.ops += len(ops)
            self.busy_s += t1 - t0
            self.round_ms.append(1000 * (t1 - t0))
            self.round_size.append(len(ops))
            for op, (value, exc) in zip(ops, results):
                self.wait_ms.append(1000 * (t0 - op.queued_s))
                if op.future.done():  # the caller went away (disconnect)
                    continue
                if exc is not None:
                    op.future.set_exception(exc)
                else:
                    op.future.set_result(value)

    @staticmethod
    def _run_round(ops: list[_Op]) -> list[tuple[Any, BaseException | None]]:
        # Runs on the worker thread. One stream's failure is that stream's error only.
        # A batched engine would group the "push" ops here into one call.
        out: list[tuple[Any, BaseException | None]] = []
        for op in ops:
            try:
                if op.kind == "push":
                    out.append((op.stream.push(op.arg), None))
                elif op.kind == "flush":
                    out.append((op.stream.flush(), None))
                else:
                    out.append((op.arg(), None))
            except Exception as e:
                out.append((None, e))
        return out

    def stats(self) -> dict[str, Any]:
        def pct(values, q):
            return float(np.percentile(np.asarray(values), q)) if values else None
        return {
            "rounds": self.rounds, "ops": self.ops, "busy_s": round(self.busy_s, 3),
            "pending": len(self._pending),
            "round_ms_p50": pct(self.round_ms, 50), "round_ms_p95": pct(self.round_ms, 95),
            "round_ms_p99": pct(self.round_ms, 99),
            "queue_wait_ms_p50": pct(self.wait_ms, 50), "queue_wait_ms_p95": pct(self.wait_ms, 95),
            "round_size_mean": float(np.mean(self.round_size)) if self.round_size else None,
            "round_size_max": max(self.round_size) if self.round_size else None,
        }


def new_stream(sample_rate: int, fps: float, mouth_set: str):
    """A fresh engine stream (imported here so the server module imports without the model)."""
    from live2d_sync.lipsync import LipSync
    fps_arg: float | int = int(fps) if float(fps).is_integer() else fps
    return LipSync(sample_rate=sample_rate, fps=fps_arg, mouth_set=mouth_set)
