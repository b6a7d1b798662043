"""``live2d-sync vts`` and ``live2d-sync vmc``: drive VTube Studio or a VMC app from a room of a
running server, the microphone, or a file. Heavy imports stay inside the handlers."""
from __future__ import annotations

import argparse
import os
import sys

DEFAULT_SERVER = "http://127.0.0.1:8765"
TOKEN_ENV = "LIVE2D_SYNC_TOKEN"


def _common(p: argparse.ArgumentParser) -> None:
    src = p.add_argument_group("where the voice comes from (default: a room of a running server)")
    src.add_argument("--room", default="main", help="room to follow (default %(default)s)")
    src.add_argument("--server", default=DEFAULT_SERVER, help="the server (default %(default)s, as `stream`)")
    src.add_argument("--token", default=None, help=f"token of the server (default ${TOKEN_ENV})")
    src.add_argument("--mic", action="store_true", help="no server: run the engine here on the microphone")
    src.add_argument("--file", default=None, metavar="PATH", help="no server: run the engine here on this file, "
                     "paced in real time, then rest the mouth and exit")
    src.add_argument("--device", default=None, help="with --mic: sounddevice input device (name or index)")
    src.add_argument("--fps", type=int, default=24, choices=[12, 24, 30, 60], help="with --mic/--file: engine frames "
                     "per second (default %(default)s; a room's fps is its stream's)")
    p.add_argument("--rate", type=float, default=60.0, metavar="HZ", help="sends per second (default %(default)s)")
    p.add_argument("--rig-config", default=None, metavar="TOML", help="per-avatar names, ranges, gains, times")
    p.add_argument("-q", "--quiet", action="store_true", help="print only errors")


def add_commands(subparsers: argparse._SubParsersAction) -> None:
    v = subparsers.add_parser(
        "vts", help="drive VTube Studio's mouth (MouthOpen, MouthSmile) through its plugin API",
        description="Follow a room (or the microphone, or a file) and inject MouthOpen and MouthSmile into "
                    "VTube Studio at 60 Hz. The first run asks for permission in VTube Studio's pop-up; the "
                    "token is saved for the next runs.")
    _common(v)
    v.add_argument("--vts-url", default="ws://127.0.0.1:8001", help="VTube Studio's API (default %(default)s)")
    v.add_argument("--vowels", action="store_true", help="also create and drive five custom parameters "
                   "Live2DSyncVowelA/I/U/E/O (0..1) for models rigged for vowel lip sync")
    v.add_argument("--face-found", action="store_true", help="tell VTube Studio the face is found (no tracking-lost "
                   "animation while there is no face tracker)")
    v.set_defaults(func=vts_command)

    m = subparsers.add_parser(
        "vmc", help="send the mouth's blendshapes over the VMC protocol (VSeeFace, Warudo, VNyan)",
        description="Follow a room (or the microphone, or a file) and send /VMC/Ext/Blend/Val for each mouth "
                    "shape and /VMC/Ext/Blend/Apply, at 60 Hz, over OSC/UDP.")
    _common(m)
    m.add_argument("--host", default="127.0.0.1", help="the VMC receiver's address (default %(default)s)")
    m.add_argument("--port", type=int, default=39539, help="its port (default %(default)s)")
    m.add_argument("--names", choices=["vrm0", "vrm1", "arkit"], default="vrm0",
                   help="shape names: vrm0 (A I U E O), vrm1 (aa ih ou ee oh) or arkit (jawOpen, mouthClose, ... "
                        "for Perfect Sync avatars); default %(default)s")
    m.add_argument("--no-bundle", action="store_true", help="send single OSC messages, not one bundle per tick")
    m.set_defaults(func=vmc_command)


def _log(args):
    def log(line: str) -> None:
        if not args.quiet:
            print(f"live2d-sync {args.command}: {line}", flush=True)
    return log


def _rig_config(args, rig: str):
    from live2d_sync.engine.rigs import load_rig_config
    if not args.rig_config:
        return None
    cfg = load_rig_config(args.rig_config)
    return cfg if cfg.rig in ("", rig) else None


def _source(args, log):
    """The frames' source as a coroutine function of ``(mouth, stop)``."""
    from .follow import follow_file, follow_mic, follow_room
    if args.file and args.mic:
        raise SystemExit(f"live2d-sync {args.command}: --file and --mic: choose one")
    if args.file:
        return lambda mouth, stop: follow_file(mouth, args.file, fps=args.fps, stop=stop, log=log)
    if args.mic:
        return lambda mouth, stop: follow_mic(mouth, fps=args.fps, device=args.device, stop=stop, log=log)
    token = args.token or os.environ.get(TOKEN_ENV) or None
    return lambda mouth, stop: follow_room(mouth, args.server, args.room, token=token, stop=stop, log=log)


def _run(args, main) -> int:
    import asyncio
    import signal

    from live2d_sync.engine.audio import AudioError
    from live2d_sync.engine.rigs import RigConfigError

    from .follow import FollowError

    async def wrapped():
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError, ValueError):
                pass
        await main(stop)

    try:
        asyncio.run(wrapped())
    except (FollowError, AudioError, RigConfigError) as e:
        print(f"live2d-sync {args.command}: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    return 0


def vts_command(args: argparse.Namespace) -> int:
    from .follow import Mouth, drive
    from .vts import VTSPlugin, live2d_config
    log = _log(args)
    source = _source(args, log)

    async def main(stop):
        configs = {"live2d": live2d_config(_rig_config(args, "live2d"))}
        rigs = ["live2d"]
        if args.vowels:
            rigs.append("vowels")
            if (c := _rig_config(args, "vowels")) is not None and c.rig == "vowels":
                configs["vowels"] = c
        mouth = Mouth(rigs, args.fps, configs)
        plugin = VTSPlugin(mouth, args.vts_url, vowels=args.vowels, face_found=args.face_found, log=log)
        await drive(mouth, lambda s: source(mouth, s), plugin.send, stop=stop, rate=args.rate,
                    extra=[plugin.run(stop)])

    return _run(args, main)


def vmc_command(args: argparse.Namespace) -> int:
    from .follow import Mouth, drive
    from .vmc import VMCSender, config_for, rig_of
    log = _log(args)
    source = _source(args, log)

    async def main(stop):
        rig = rig_of(args.names)
        mouth = Mouth([rig], args.fps, {rig: config_for(args.names, _rig_config(args, rig))})
        sender = VMCSender(mouth, args.host, args.port, args.names, bundle=not args.no_bundle)
        log(f"sending {', '.join(sender.shape_names())} to {args.host}:{args.port} at {args.rate:g} Hz")
        await drive(mouth, lambda s: source(mouth, s), sender.send, stop=stop, rate=args.rate)

    return _run(args, main)
