"""live2d_sync.characters.art: `character draw` reproduces the committed art byte for byte."""
from __future__ import annotations

from pathlib import Path

import pytest

from live2d_sync.cli import main

ART = Path(__file__).resolve().parents[1] / "art"


@pytest.mark.slow
def test_draw_reproduces_the_committed_character(tmp_path, capsys):
    assert main(["character", "draw", "nova", "-o", str(tmp_path)]) == 0
    assert "wrote" in capsys.readouterr().out
    made = sorted(p.relative_to(tmp_path / "nova") for p in (tmp_path / "nova").rglob("*") if p.is_file())
    committed = sorted(p.relative_to(ART / "nova") for p in (ART / "nova").rglob("*") if p.is_file())
    assert made == committed
    for rel in made:
        assert (tmp_path / "nova" / rel).read_bytes() == (ART / "nova" / rel).read_bytes(), rel


def test_draw_refuses_an_unknown_character(tmp_path, capsys):
    assert main(["character", "draw", "zelda", "-o", str(tmp_path)]) != 0
    err = capsys.readouterr().err
    assert "zelda" in err and "mochi" in err and "nova" in err
    assert not any(tmp_path.iterdir())
