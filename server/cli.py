"""``live2d-sync serve`` and ``live2d-sync stream``.

``live2d_sync.cli`` calls ``add_commands(subparsers)``; ``python -m server`` runs the same two
commands without it. Heavy imports stay inside the handlers so ``--help`` is instant.
"""
from __future__ import annotations

import argparse
import os
import sys

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
TOKEN_ENV = "LIVE2D_SYNC_TOKEN"


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "serve", help="run the live service: mic page, OBS page, websockets, export",
        description="Run the live lip-sync service. Open the printed mic page (or run `live2d-sync stream`) "
                    "and add the OBS page as a browser source.")
    p.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default %(default)s; any non-loopback "
                   "address needs --token)")
    p.add_argument("--port", type=int, default=DEFAULT_PORT, help="port (default %(default)s; 0 picks a free one)")
    p.add_argument("--token", default=None, help=f"require this token on every request (?token= or "
                   f"'Authorization: Bearer'); default ${TOKEN_ENV}")
    p.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                   help="also accept websockets from pages of this origin (repeatable)")
    p.add_argument("--character", default=None, help="default character of the OBS page (a name from art/ or $LIVE2D_SYNC_ART)")
    p.add_argument("--room", default="main", help="room shown in the printed URLs (default %(default)s)")
    p.add_argument("--max-rooms", type=int, default=None, help="rooms open at once")
    p.add_argument("--max-connections", type=int, default=None, help="websockets open at once")
    p.add_argument("--max-watchers", type=int, default=None, help="watchers and OBS viewers per room")
    p.add_argument("--max-speed", type=float, default=None, metavar="X",
                   help="how many times real time a publisher may stream after a 5 s burst (default 8)")
    # The default is the mode that carried the most streams in benchmarks/bench_load.py (2
    # cores: one engine process per core held p95 <= 150 ms at 140 and sometimes 160, the
    # thread engine at most 140; docs/performance.md, Load).
    p.add_argument("--engine", choices=["thread", "process"], default="process",
                   help="run the engine in child processes (default: it carries the most streams) or in a "
                        "thread of the server (less CPU per stream at light load, 130 MB less memory)")
    p.add_argument("--engine-processes", type=int, default=None, metavar="N",
                   help="with --engine process: N engine processes, each holding a share of the streams "
                        "(default: one per core)")
    p.add_argument("--engine-fill", type=int, default=None, metavar="N",
                   help="with --engine process: a new stream goes to the first engine process holding "
                        "fewer than N (default 48), else to the emptiest; 1 spreads streams evenly from the first")
    p.add_argument("--engine-inline", type=int, default=None, metavar="N",
                   help="with --engine process: up to N streams run on the event loop while no engine process "
                        "holds any, and move to the processes when more come (default 64; 0: never)")
    p.add_argument("--round-ms", type=float, default=None, metavar="MS",
                   help="under load, start an engine round at most every MS ms (default 40): longer "
                        "rounds cost less CPU per stream and add up to that much wait")
    p.add_argument("--loop", choices=["asyncio", "uvloop", "auto"], default="asyncio",
                   help="event loop: asyncio's, uvloop (pip install uvloop), or auto (uvloop when installed)")
    p.add_argument("--redis", default=None, metavar="URL",
                   help="share rooms with other replicas through this Redis (redis://HOST:PORT/N): publish "
                        "to one, watch from any (see docs/scaling.md)")
    p.add_argument("--model", default=None, metavar="PATH",
                   help="the model streams and exports use (an ONNX file, e.g. from live2d-sync adapt; "
                        "default: the shipped one)")
    p.add_argument("--extra-model", action="append", default=[], metavar="NAME=PATH",
                   help="another model a publisher may ask for by NAME in its hello (repeatable)")
    p.add_argument("--model-dir", default=None, metavar="DIR",
                   help="every DIR/NAME.onnx as a model a publisher may ask for by NAME")
    p.add_argument("--recordings", default=None, metavar="DIR",
                   help="save the mic page's prompt readings here (WAV + .txt, for live2d-sync adapt); "
                        "off by default")
    p.add_argument("-v", "--verbose", action="store_true", help="log each connection's errors")
    p.set_defaults(func=serve_command)

    s = subparsers.add_parser(
        "stream", help="stream the microphone (or a file, paced in real time) to a room",
        description="Publish audio to a running server's room and print the visemes as they come back.")
    s.add_argument("--room", default="main", help="room name (default %(default)s)")
    s.add_argument("--file", default=None, metavar="PATH",
                   help="stream this audio file in real time instead of the microphone; '-' reads stdin "
                        "(a whole file, or raw s16le mono with --raw-rate)")
    s.add_argument("--raw-rate", type=int, default=None, metavar="HZ", help="stdin is raw s16le mono at this rate")
    s.add_argument("--fast", action="store_true", help="with --file: do not pace in real time")
    s.add_argument("--url", default=None, help=f"server URL (default http://{DEFAULT_HOST}:{DEFAULT_PORT})")
    s.add_argument("--token", default=None, help=f"token of the server (default ${TOKEN_ENV})")
    s.add_argument("--mouth-set", default=None, choices=["canonical", "rhubarb", "preston-blair"])
    s.add_argument("--fps", type=float, default=None)
    s.add_argument("--device", default=None, help="sounddevice input device (name or index)")
    s.add_argument("--rate", type=int, default=None, help="microphone sample rate (default 16000 if the device takes it, else its own)")
    s.add_argument("--json", action="store_true", help="print every event as a JSON line")
    s.set_defaults(func=stream_command)


def serve_command(args: argparse.Namespace) -> int:
    import asyncio
    import logging
    from dataclasses import replace

    from .app import ServerConfig, start_server
    from .protocol import Limits

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    limits = Limits()
    overrides = {k: v for k, v in (("max_rooms", args.max_rooms), ("max_connections", args.max_connections),
                                   ("max_watchers_per_room", args.max_watchers), ("max_speed", args.max_speed))
                 if v is not None}
    limits = replace(limits, **overrides)
    token = args.token or os.environ.get(TOKEN_ENV) or None
    for flag, value in (("--engine-processes", args.engine_processes), ("--engine-fill", args.engine_fill),
                        ("--engine-inline", args.engine_inline)):
        if value is not None and args.engine != "process":
            print(f"live2d-sync serve: {flag} needs --engine process", file=sys.stderr)
            return 2
    try:
        default_model, models = _models(args)
    except ValueError as e:
        print(f"live2d-sync serve: {e}", file=sys.stderr)
        return 2
    config = ServerConfig(host=args.host, port=args.port, token=token, allow_origins=tuple(args.allow_origin),
                          default_character=args.character, limits=limits, engine=args.engine,
                          round_ms=args.round_ms, engine_processes=_engine_processes(args),
                          engine_fill_streams=args.engine_fill, engine_inline_streams=args.engine_inline,
                          redis_url=args.redis, model=default_model, models=models,
                          recordings_dir=getattr(args, "recordings", None))
    try:
        config.check()
        if args.redis:
            if not args.redis.startswith(("redis://", "rediss://", "unix://")):
                raise ValueError(f"--redis {args.redis!r} is not a redis://HOST:PORT/N URL")
            try:
                import redis.asyncio  # noqa: F401
            except ImportError:
                raise ValueError("--redis needs the redis package (pip install 'redis>=5')") from None
        if args.character:
            # Asked for by name: an OBS page of a character that cannot load shows nothing, so
            # say so now rather than in a log line under a working-looking banner.
            from live2d_sync.characters.character import load_character
            load_character(args.character)
    except ValueError as e:  # CharacterError is one
        print(f"live2d-sync serve: {e}", file=sys.stderr)
        return 2

    async def main() -> None:
        import signal
        try:
            running = await start_server(config)
        except OSError as e:
            raise SystemExit(f"live2d-sync serve: cannot listen on {args.host}:{args.port}: {e.strerror or e}")
        from .app import SERVER
        s = running.app[SERVER]
        character = args.character or _default_character_name(s)
        q = f"&token={token}" if token else ""
        base, wsb = running.http_url, running.ws_url
        size = ""
        if character in s.arts:
            w, h = s.arts[character].size
            size = f"   (browser source size {w}x{h})"
        print(f"live2d-sync serving on {base}  (protocol v1, lookahead {s.lookahead_ms:.0f} ms)")
        print(f"  mic page:    {base}/mic?room={args.room}{q}")
        print(f"  OBS source:  {base}/obs?room={args.room}&character={character}{q}{size}")
        print(f"  publish:     {wsb}/v1/stream?room={args.room}{q}   (or: live2d-sync stream --room {args.room})")
        print(f"  watch:       {wsb}/v1/watch?room={args.room}{q}")
        print(f"  export:      curl --data-binary @speech.wav '{base}/v1/export?format=json{q}'")
        if config.models:
            print(f"  models:      {', '.join(sorted(config.models))}   (hello {{\"model\": NAME}})")
        if config.recordings_dir:
            print(f"  recordings:  saved into {config.recordings_dir}   (mic page, record prompts)")
        if s.sharing is not None:
            st = s.sharing.status()
            print(f"  rooms shared through {st['url']} as replica {st['replica']}"
                  + ("" if st["connected"] else f"  (not connected yet: {st['error']})"))
        print("Ctrl-C stops.", flush=True)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except NotImplementedError:
                pass
        await stop.wait()
        await running.close()

    try:
        run_loop(main(), args.loop)
    except KeyboardInterrupt:
        pass
    return 0


def _models(args) -> tuple[str | None, dict[str, str]]:
    """(--model's file, {name: file} of --model-dir and --extra-model), each checked to load."""
    import re
    from pathlib import Path

    named: dict[str, str] = {}
    if getattr(args, "model_dir", None):
        d = Path(args.model_dir)
        if not d.is_dir():
            raise ValueError(f"--model-dir {d}: no such folder")
        named.update({p.stem: str(p) for p in sorted(d.glob("*.onnx"))})
    for item in getattr(args, "extra_model", None) or []:
        name, sep, path = item.partition("=")
        if not sep or not path:
            raise ValueError(f"--extra-model takes NAME=PATH, not {item!r}")
        named[name] = path
    default = getattr(args, "model", None)
    for name, path in [("--model", default)] + list(named.items()):
        if path is None:
            continue
        if name != "--model" and not re.match(r"^[A-Za-z0-9_-]{1,64}$", name):
            raise ValueError(f"model name {name!r} is invalid: use 1-64 characters of A-Z a-z 0-9 _ -")
        try:
            from live2d_sync.engine.model import VisemeModel
            VisemeModel(path)
        except Exception as e:  # a missing file, not an ONNX model, not a live2d-sync model
            raise ValueError(f"model {name} ({path}) does not load: {e}") from None
    return default, named


def _engine_processes(args) -> int:
    """serve --engine-processes, or one engine process per core (1 with the thread engine)."""
    if args.engine_processes is not None:
        return args.engine_processes
    return max(1, os.cpu_count() or 1) if args.engine == "process" else 1


def run_loop(coro, which: str = "asyncio"):
    """asyncio.run, on uvloop when asked for or, with "auto", when it is installed."""
    import asyncio
    if which != "asyncio":
        try:
            import uvloop
        except ImportError:
            if which == "uvloop":
                coro.close()
                raise SystemExit("live2d-sync serve: --loop uvloop needs the uvloop package (pip install uvloop)")
        else:
            return uvloop.run(coro)
    from .eventloop import new_event_loop
    with asyncio.Runner(loop_factory=new_event_loop) as runner:
        return runner.run(coro)


def _default_character_name(s) -> str:
    try:
        return s.default_character()
    except Exception:
        return "default"


def stream_command(args: argparse.Namespace) -> int:
    import asyncio
    import json
    import signal

    from .client import StreamError, stream_file, stream_mic, stream_stdin_raw

    url = args.url or f"http://{DEFAULT_HOST}:{DEFAULT_PORT}"
    if url.startswith("http"):
        url = "ws" + url[4:]
    token = args.token or os.environ.get(TOKEN_ENV) or None
    tty = sys.stdout.isatty() and not args.json

    def on_event(ev: dict) -> None:
        if args.json:
            print(json.dumps(ev), flush=True)
        elif ev.get("type") == "viseme" and tty:
            bar = "#" * int(round(10 * float(ev.get("intensity", 0))))
            sys.stdout.write(f"\r  frame {ev['frame']:6d}  {ev['t_ms'] / 1000:8.2f} s  {ev['viseme']:<8} {bar:<10}")
            sys.stdout.flush()

    kw = dict(token=token, mouth_set=args.mouth_set, fps=args.fps, on_event=on_event)

    async def main():
        if args.file == "-" and args.raw_rate:
            return await stream_stdin_raw(url, args.room, args.raw_rate, **kw)
        if args.file == "-":
            return await stream_file(url, args.room, sys.stdin.buffer.read(), realtime=not args.fast, **kw)
        if args.file:
            return await stream_file(url, args.room, args.file, realtime=not args.fast, **kw)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        try:
            loop.add_signal_handler(signal.SIGINT, stop.set)
        except NotImplementedError:
            pass
        if tty:
            print(f"streaming the microphone to room {args.room!r}; Ctrl-C stops")
        return await stream_mic(url, args.room, sample_rate=args.rate, device=args.device, stop=stop, **kw)

    from live2d_sync.engine.audio import AudioError

    try:
        result = asyncio.run(main())
    except (StreamError, AudioError) as e:  # the server's refusal, or a file that is not audio
        print(f"\nlive2d-sync stream: {e}", file=sys.stderr)
        return 1
    except OSError as e:
        print(f"\nlive2d-sync stream: cannot connect to {url}: {e}", file=sys.stderr)
        return 1
    except Exception as e:  # sounddevice without a device, an unreadable file, ...
        print(f"\nlive2d-sync stream: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if not args.json:
        lat = result.latencies_ms()
        extra = f", latency p50 {float(__import__('numpy').median(lat)):.0f} ms" if len(lat) else ""
        end = result.end or {}
        print(f"\n{len(result.frames)} frames, {end.get('duration_ms', 0) / 1000:.2f} s of audio{extra}")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m server")
    sub = parser.add_subparsers(dest="command", required=True)
    add_commands(sub)
    args = parser.parse_args(argv)
    return args.func(args)
