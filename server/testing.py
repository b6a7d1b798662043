"""Run a real server in a background thread, for tests and benchmarks.

The server gets its own event loop and thread, so test code can use any client (sync or
async, another library, a browser) against ``http_url``/``ws_url`` on a port chosen by the OS.
"""
from __future__ import annotations

import asyncio
import threading
from concurrent.futures import Future
from typing import Any, Callable

from .app import SERVER, RunningServer, Server, ServerConfig, start_server
from .eventloop import new_event_loop


def http(srv_or_url, path: str, data: bytes | None = None, headers: dict | None = None,
         method: str | None = None, timeout_s: float = 30.0) -> tuple[int, Any, bytes]:
    """One HTTP request -> (status, headers, body), error statuses included (not raised).
    ``srv_or_url``: a running server (``.http_url``) or a base URL."""
    import urllib.error
    import urllib.request
    url = (srv_or_url if isinstance(srv_or_url, str) else srv_or_url.http_url) + path
    req = urllib.request.Request(url, data=data, headers=headers or {}, method=method)
    try:
        with urllib.request.urlopen(req, timeout=timeout_s) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


class ServerThread:
    def __init__(self, config: ServerConfig | None = None, start_timeout_s: float = 120.0):
        self.config = config or ServerConfig(port=0)
        self.start_timeout_s = start_timeout_s
        self.loop: asyncio.AbstractEventLoop | None = None
        self.running: RunningServer | None = None
        self._thread: threading.Thread | None = None

    def __enter__(self) -> "ServerThread":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def start(self) -> None:
        started: Future = Future()

        def main() -> None:
            loop = new_event_loop()   # the loop `serve` runs on (server/eventloop.py)
            self.loop = loop
            asyncio.set_event_loop(loop)
            try:
                self.running = loop.run_until_complete(start_server(self.config))
            except BaseException as e:
                started.set_exception(e)
                loop.close()
                return
            started.set_result(None)
            loop.run_forever()
            loop.run_until_complete(self.running.close())
            loop.close()

        self._thread = threading.Thread(target=main, name="live2d-test-server", daemon=True)
        self._thread.start()
        started.result(timeout=self.start_timeout_s)

    def stop(self, timeout_s: float = 15.0) -> None:
        if self.loop is not None and self._thread is not None and self._thread.is_alive():
            self.loop.call_soon_threadsafe(self.loop.stop)
            self._thread.join(timeout_s)

    @property
    def port(self) -> int:
        assert self.running is not None
        return self.running.port

    @property
    def http_url(self) -> str:
        assert self.running is not None
        return self.running.http_url

    @property
    def ws_url(self) -> str:
        assert self.running is not None
        return self.running.ws_url

    @property
    def server(self) -> Server:
        assert self.running is not None
        return self.running.app[SERVER]

    def call(self, fn: Callable[[Server], Any], timeout_s: float = 10.0) -> Any:
        """Run fn(server) on the server's loop (its state is not thread-safe) and return its result."""
        assert self.loop is not None
        async def run():
            return fn(self.server)
        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout_s)


class ServerProcess:
    """``python -m server serve`` in a child process (for benchmarks: its own interpreter,
    memory and CPU, measured from /proc)."""

    def __init__(self, *args: str, port: int = 0, timeout_s: float = 120.0, nice: int = 0):
        self.args = list(args)
        self.port = port or _free_port()
        self.timeout_s = timeout_s
        self.nice = nice
        self.proc = None

    def __enter__(self) -> "ServerProcess":
        import subprocess
        import sys
        import time
        from pathlib import Path
        cmd = [sys.executable, "-m", "server", "serve", "--port", str(self.port), *self.args]
        if self.nice:
            cmd = ["nice", "-n", str(self.nice), *cmd]
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     cwd=Path(__file__).resolve().parents[1])
        deadline = time.monotonic() + self.timeout_s
        seen = []
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()
            if not line:
                raise RuntimeError("server exited:\n" + "".join(seen))
            seen.append(line)
            if "Ctrl-C" in line:
                break
        else:
            raise RuntimeError("server did not start:\n" + "".join(seen))
        self.banner = "".join(seen)
        return self

    def __exit__(self, *exc) -> None:
        import signal
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(30)
            except Exception:
                self.proc.kill()

    @property
    def pid(self) -> int:
        # Under `nice`, the server is nice's exec'd image: same pid.
        return self.proc.pid

    @property
    def http_url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def rss_bytes(self) -> int | None:
        from .app import rss_bytes
        return rss_bytes(self.pid)

    def cpu_s(self, pid: int | None = None, thread: int | None = None) -> float:
        """User + system CPU seconds the server (or one of its children) has used; with
        ``thread``, that thread's alone (the server's own pid is its main thread, the event loop)."""
        import os
        pid = pid or self.pid
        path = f"/proc/{pid}/task/{thread}/stat" if thread else f"/proc/{pid}/stat"
        try:
            fields = open(path).read().rsplit(")", 1)[1].split()
        except OSError:
            return 0.0
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")

    def children_cpu_s(self) -> float:
        """CPU of the server's live children (the engine process)."""
        return sum(self.cpu_s(c) for c in _children(self.pid))

    def children_rss_bytes(self) -> int:
        from .app import rss_bytes
        return sum(rss_bytes(c) or 0 for c in _children(self.pid))


def _children(pid: int) -> list[int]:
    import glob
    out = []
    for path in glob.glob(f"/proc/{pid}/task/*/children"):  # a child belongs to the thread that started it
        try:
            out += [int(c) for c in open(path).read().split()]
        except OSError:
            pass
    return out


def _free_port() -> int:
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]
