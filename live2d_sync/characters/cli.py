"""The art commands of ``live2d-sync``: render, plot, and character check/import/list/sheet.

Heavy imports (OpenCV, PyAV, matplotlib, psd-tools, the model) happen inside the handlers, so
``live2d-sync --help`` stays fast.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from live2d_sync.engine.lipsync import SUPPORTED_FPS as FPS_CHOICES
from live2d_sync.engine.visemes import MOUTH_SETS


def _fail(msg: str) -> int:
    print(f"live2d-sync: error: {msg}", file=sys.stderr)
    return 2


def _user_errors() -> tuple[type[BaseException], ...]:
    """Exceptions whose message is the whole story for a user: print it, no traceback."""
    from live2d_sync.characters.character import CharacterError
    from live2d_sync.characters.plot import PlotError
    from live2d_sync.characters.compositor import RenderError
    errs: list[type[BaseException]] = [CharacterError, PlotError, RenderError, FileNotFoundError]
    try:
        from live2d_sync.engine.audio import AudioError
        errs.append(AudioError)
    except ImportError:
        pass
    return tuple(errs)


def _add_art_dirs(p: argparse.ArgumentParser) -> None:
    p.add_argument("--art-dir", action="append", default=[], metavar="DIR",
                   help="also look for characters in DIR (repeatable; also $LIVE2D_SYNC_ART)")


# --- render -------------------------------------------------------------------------------

def cmd_render(args) -> int:
    from live2d_sync.characters.character import DEFAULT_CHARACTER, load_character
    from live2d_sync.characters.compositor import output_kind, render_track
    try:
        kind = output_kind(args.output)
        character = load_character(args.character or DEFAULT_CHARACTER, args.art_dir)
        src = Path(args.input)
        if not src.exists():
            return _fail(f"{src}: no such file")
        if src.suffix.lower() == ".json":
            from live2d_sync.characters.plot import read_json_track
            jt = read_json_track(src, args.audio)
            fps = args.fps
            frames = jt.frames(fps)
            audio = jt.sound_file if jt.sound_file is not None and jt.sound_file.is_file() else None
            if jt.sound_file is not None and audio is None and kind != "png":
                print(f"live2d-sync: warning: {jt.sound_file}: not found; rendering without audio "
                      f"(use --audio)", file=sys.stderr)
            result = render_track(frames, character, args.output, fps=fps, audio=audio,
                                  mouth_set=jt.mouth_set, background=args.background,
                                  progress=None if not args.quiet else False)
        else:
            from live2d_sync.engine.lipsync import track_file
            try:
                track = track_file(src, args.fps, args.mouth_set, args.model)
            except ValueError as e:  # AudioError and the engine's own argument checks
                return _fail(str(e))
            result = render_track(track, character, args.output, audio=args.audio or src,
                                  background=args.background, progress=None if not args.quiet else False)
    except _user_errors() as e:
        return _fail(str(e))
    if not args.quiet:
        what = "PNG frames" if kind == "png" else ("video with alpha" if kind == "video-alpha" else "video")
        audio_note = ", with audio" if result.has_audio else ""
        print(f"wrote {result.path} ({what}: {result.n_frames} frames at {result.fps:g} fps{audio_note}; "
              f"{result.n_states} distinct images)")
    return 0


# --- plot ---------------------------------------------------------------------------------

def cmd_plot(args) -> int:
    from live2d_sync.characters.character import DEFAULT_CHARACTER, load_character
    from live2d_sync.characters.plot import plot_track, read_json_track
    try:
        track = read_json_track(args.track, args.audio)
        character = load_character(args.character or DEFAULT_CHARACTER, args.art_dir)
        out = Path(args.output) if args.output else Path(args.track).with_suffix(".png")
        if track.sound_file is None or not track.sound_file.is_file():
            print(f"live2d-sync: warning: audio {track.sound_file or '(none named)'} not found; "
                  f"plotting the track without a waveform (use --audio)", file=sys.stderr)
        plot_track(track, out, character, width_px=args.width)
    except _user_errors() as e:
        return _fail(str(e))
    if not args.quiet:
        print(f"wrote {out}")
    return 0


# --- character ----------------------------------------------------------------------------

def cmd_character_check(args) -> int:
    from live2d_sync.characters.character import check_character, describe
    report = check_character(args.path, args.art_dir)
    where = report.path.parent if report.path is not None else args.path
    for e in report.errors:
        print(f"error: {e}")
    for w in report.warnings:
        print(f"warning: {w}")
    if report.errors:
        n = len(report.errors)
        print(f"{where}: {n} problem{'s' if n != 1 else ''}; the character cannot be used", file=sys.stderr)
        return 2
    c = report.character
    assert c is not None
    print(f"{where}: ok: {c.display_name or c.name}, {c.canvas_size[0]}x{c.canvas_size[1]}"
          f"{f' shown at x{c.scale:g}' if c.scale != 1 else ''}, {len(c.layers)} layers, "
          f"{len(c.mouths)} mouth sprites, {'blinks' if c.has_blink else 'no blink sprites'}")
    print("each viseme draws (name->sprite where it falls back):")
    for line in describe(c):
        print(f"  {line}")
    return 0


def cmd_character_import(args) -> int:
    from live2d_sync.characters.psd_import import PSDImportError, import_psd
    out = Path(args.output) if args.output else Path(Path(args.psd).stem)
    try:
        r = import_psd(args.psd, out, force=args.force, max_output_px=args.max_size, sheet=not args.no_sheet)
    except PSDImportError as e:
        return _fail(str(e))
    for w in r.warnings:
        print(f"warning: {w}", file=sys.stderr)
    rep = r.check
    if rep is not None and rep.errors:
        for e in rep.errors:
            print(f"error: {e}", file=sys.stderr)
        return _fail(f"imported into {out}, but the result does not load; see the errors above")
    print(f"imported {args.psd} into {out}/character.toml: {len(r.layers)} layers, "
          f"mouths {', '.join(r.mouths)}")
    if not args.no_sheet:
        print(f"look at {out}/sheet.png; check it with: live2d-sync character check {out}")
    return 0


def cmd_character_list(args) -> int:
    from live2d_sync.characters.character import DEFAULT_CHARACTER, character_dirs, list_characters
    names = list_characters(args.art_dir)
    for n in names:
        print(f"{n}{'  (default)' if n == DEFAULT_CHARACTER else ''}")
    if not names:
        dirs = [str(d) for d in [*map(Path, args.art_dir), *character_dirs()]]
        print(f"no characters in {', '.join(dirs)}", file=sys.stderr)
    return 0


def cmd_character_sheet(args) -> int:
    from live2d_sync.characters.character import load_character
    from live2d_sync.characters.plot import contact_sheet
    try:
        c = load_character(args.path, args.art_dir)
        out = Path(args.output) if args.output else c.root / "sheet.png"
        contact_sheet(c, out)
    except _user_errors() as e:
        return _fail(str(e))
    print(f"wrote {out}")
    return 0


def cmd_character_draw(args) -> int:
    from live2d_sync.characters.art import BUILDERS, draw
    try:
        dirs = draw(args.names, args.output)
    except ValueError as e:
        return _fail(f"{e}; the shipped characters are {', '.join(BUILDERS)}")
    for d in dirs:
        size_kb = sum(f.stat().st_size for f in d.rglob("*.png")) / 1024
        print(f"wrote {d} ({size_kb:.0f} KB of PNG)")
    return 0


def add_commands(sub: argparse._SubParsersAction) -> None:
    """Register ``render``, ``plot`` and ``character`` on the main parser's subparsers."""
    r = sub.add_parser("render", help="render a character speaking an audio file (or a JSON track) to video",
                       description="Render a character speaking. OUTPUT by extension: .mp4/.mkv (H.264, "
                                   "background colour), .webm (VP9 with transparency), .mov (ProRes 4444 "
                                   "with transparency), or a folder (PNG sequence with transparency).")
    r.add_argument("input", help="audio file (lip sync runs on it), or a JSON track (Rhubarb format or export --format frames)")
    r.add_argument("-o", "--output", required=True, help="speech.mp4, speech.webm, speech.mov or frames/")
    r.add_argument("--character", "-c", default=None, help="character name or folder (default: the default character)")
    r.add_argument("--fps", type=int, choices=FPS_CHOICES, default=24)
    r.add_argument("--mouth-set", choices=MOUTH_SETS, default="canonical",
                   help="mouth set the lip sync uses for audio input (art falls back between sets)")
    r.add_argument("--audio", help="audio to mux in (default: the input, or the JSON's soundFile)")
    r.add_argument("--background", default=None,
                   help="colour behind the character in .mp4/.mkv: #rrggbb or green/white/black/blue/magenta/gray "
                        "(default chroma-key green)")
    r.add_argument("--model", help="an ONNX model other than the shipped one")
    r.add_argument("-q", "--quiet", action="store_true")
    _add_art_dirs(r)
    r.set_defaults(func=cmd_render)

    p = sub.add_parser("plot", help="plot a JSON track: waveform, viseme runs and a strip of mouths")
    p.add_argument("track", help="a JSON track: Rhubarb format (canonical names or Rhubarb letters) or `export --format frames`")
    p.add_argument("-o", "--output", help="PNG to write (default: the track's name with .png)")
    p.add_argument("--audio", help="audio file to draw (default: the track's soundFile, relative to the JSON)")
    p.add_argument("--character", "-c", default=None, help="character whose mouths fill the strip")
    p.add_argument("--width", type=int, default=1600, help="image width in pixels (default 1600)")
    p.add_argument("-q", "--quiet", action="store_true")
    _add_art_dirs(p)
    p.set_defaults(func=cmd_plot)

    c = sub.add_parser("character", help="characters: check, import a PSD, list, contact sheet, draw the shipped art")
    csub = c.add_subparsers(dest="character_command", required=True, metavar="ACTION")
    k = csub.add_parser("check", help="validate a character; names every missing file, bad size or unknown viseme")
    k.add_argument("path", help="character name, folder or character.toml")
    _add_art_dirs(k)
    k.set_defaults(func=cmd_character_check)
    i = csub.add_parser("import", help="import a layered PSD in Adobe Character Animator's puppet convention")
    i.add_argument("psd", help="puppet.psd: a Mouth group with one layer per viseme, eye and Blink layers")
    i.add_argument("-o", "--output", help="character folder to create (default: ./<psd name>)")
    i.add_argument("--force", action="store_true", help="overwrite an existing character.toml")
    i.add_argument("--max-size", type=int, default=1024,
                   help="largest output side in px; bigger PSDs get a display scale (default 1024, 0: none)")
    i.add_argument("--no-sheet", action="store_true", help="do not write sheet.png")
    i.set_defaults(func=cmd_character_import)
    lst = csub.add_parser("list", help="list the characters found by name")
    _add_art_dirs(lst)
    lst.set_defaults(func=cmd_character_list)
    s = csub.add_parser("sheet", help="write a contact sheet of every mouth of a character")
    s.add_argument("path", help="character name, folder or character.toml")
    s.add_argument("-o", "--output", help="PNG to write (default: <character folder>/sheet.png)")
    _add_art_dirs(s)
    s.set_defaults(func=cmd_character_sheet)
    d = csub.add_parser("draw", help="draw the shipped characters' art from code (layers, mouths, character.toml, sheet)")
    d.add_argument("names", nargs="*", help="characters to draw (default: mochi and nova)")
    d.add_argument("-o", "--output", default="art", help="art folder to write into (default: ./art)")
    d.set_defaults(func=cmd_character_draw)

