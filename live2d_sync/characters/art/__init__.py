"""The shipped characters' art, drawn in code: ``live2d-sync character draw`` writes each one's
layer PNGs, mouth sprites, ``character.toml`` and contact sheet into ``art/<name>/``.

The output is deterministic, so drawing again reproduces the committed PNGs. One module per
character (:mod:`.mochi`, :mod:`.nova`) over shared primitives (:mod:`.paint`, :mod:`.mouths`)
and the writer (:mod:`.build`).
"""
from __future__ import annotations

from pathlib import Path

from .build import Built, write_character
from .mochi import build_mochi
from .nova import build_nova

BUILDERS = {"mochi": build_mochi, "nova": build_nova}


def draw(names: list[str], out: str | Path) -> list[Path]:
    """Draw the named characters (all when empty) into ``out/<name>/``; returns their folders."""
    unknown = [n for n in names if n not in BUILDERS]
    if unknown:
        raise ValueError(f"unknown character {unknown[0]!r} (choose from {', '.join(BUILDERS)})")
    return [write_character(BUILDERS[n](), Path(out) / n) for n in names or list(BUILDERS)]


__all__ = ["BUILDERS", "Built", "draw", "write_character"]
