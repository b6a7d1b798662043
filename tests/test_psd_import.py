"""Importing a Character Animator style PSD (tests/data/puppet.psd, from scripts/make_test_psd.py)."""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import pytest
from psd_tools import PSDImage

from live2d_sync.characters import cli as cli_art
from live2d_sync.characters.character import check_character, load_character
from live2d_sync.characters.psd_import import PSDImportError, import_psd
from live2d_sync.characters.compositor import Compositor, over, premultiply, unpremultiply
from live2d_sync.engine.visemes import CANONICAL

PUPPET = Path(__file__).parent / "data" / "puppet.psd"


def _cli(*argv) -> int:
    p = argparse.ArgumentParser()
    cli_art.add_commands(p.add_subparsers())
    args = p.parse_args([str(a) for a in argv])
    return args.func(args)


@pytest.fixture(scope="module")
def imported(tmp_path_factory):
    out = tmp_path_factory.mktemp("imp") / "puppet"
    return import_psd(PUPPET, out, sheet=False)


def test_import_finds_every_viseme_the_eyes_and_skips_the_rest(imported):
    assert imported.mouths == list(CANONICAL)
    assert imported.check is not None and imported.check.ok
    assert any("Smile" in w and "not a viseme" in w for w in imported.warnings)
    assert any("Sketch" in w for w in imported.warnings)
    c = load_character(imported.out_dir)
    assert c.has_blink and c.canvas_size == (256, 256)
    names = [l.name for l in c.layers]
    assert names.index("Face") < names.index("mouth") < names.index("Hair Front")
    assert "Sketch" not in names


def _psd_view(psd: PSDImage, viseme: str, eyes_closed: bool) -> np.ndarray:
    """The puppet as Character Animator shows it (one viseme, eyes open or shut), stacked from
    the PSD's raw layer pixels, independently of psd-tools' compositor and of the importer."""
    def show(layer) -> bool:
        if layer.parent is not None and getattr(layer.parent, "name", "") == "Mouth":
            return layer.name == viseme
        if "Blink" in layer.name:
            return eyes_closed
        if "Eyeball" in layer.name:
            return not eyes_closed
        return layer.visible
    acc = np.zeros((psd.height, psd.width, 4), np.float32)
    for layer in psd.descendants():
        if layer.is_group() or not show(layer):
            continue
        px = np.asarray(layer.topil().convert("RGBA"), np.float32)[..., [2, 1, 0, 3]]
        over(acc, premultiply(px.astype(np.uint8)), layer.left, layer.top)
    return unpremultiply(acc)


def _premul(a: np.ndarray) -> np.ndarray:
    a = a.astype(np.float32)
    return np.concatenate([a[..., :3] * a[..., 3:] / 255, a[..., 3:]], axis=2)


@pytest.mark.parametrize("eyes_closed", [False, True])
def test_round_trip_every_viseme_matches_the_psd(imported, eyes_closed):
    psd = PSDImage.open(PUPPET)
    comp = Compositor(load_character(imported.out_dir))
    for v in ("Neutral", "Ah", "M", "W-Oo", "F") if eyes_closed else CANONICAL:
        ours = _premul(comp.compose(v, eyes_closed))
        ref = _premul(_psd_view(psd, v, eyes_closed))
        diff = np.abs(ours - ref)
        assert diff.max() <= 3, (v, eyes_closed, diff.max())


def test_cli_import_refuses_to_overwrite_without_force(tmp_path, capsys):
    out = tmp_path / "mochi_psd"
    assert _cli("character", "import", PUPPET, "-o", out) == 0
    assert (out / "sheet.png").is_file()
    assert _cli("character", "import", PUPPET, "-o", out) == 2
    assert "--force" in capsys.readouterr().err
    assert _cli("character", "import", PUPPET, "-o", out, "--force", "--no-sheet") == 0
    assert _cli("character", "check", out) == 0
    assert "ok" in capsys.readouterr().out


def test_big_psds_get_a_display_scale(tmp_path):
    r = import_psd(PUPPET, tmp_path / "small", max_output_px=128, sheet=False)
    c = load_character(r.out_dir)
    assert c.scale == 0.5 and Compositor(c).size == (128, 128)
    assert c.canvas_size == (256, 256)   # sprites keep the PSD's resolution


def test_not_a_psd_and_no_mouth_group_are_clear_errors(tmp_path):
    junk = tmp_path / "junk.psd"
    junk.write_text("hello")
    with pytest.raises(PSDImportError, match="not a readable PSD"):
        import_psd(junk, tmp_path / "o")
    from psd_tools.api.layers import PixelLayer
    psd = PSDImage.new("RGBA", (32, 32))
    PixelLayer.fromarray(np.full((8, 8, 4), 255, np.uint8), psd, name="Face")
    psd.save(str(tmp_path / "nomouth.psd"))
    with pytest.raises(PSDImportError, match="no group named 'Mouth'"):
        import_psd(tmp_path / "nomouth.psd", tmp_path / "o")


def test_cli_check_names_problems_and_fails(tmp_path, capsys):
    r = import_psd(PUPPET, tmp_path / "broken", sheet=False)
    (r.out_dir / "mouths" / "ah.png").unlink()
    assert _cli("character", "check", r.out_dir) == 2
    out = capsys.readouterr()
    assert "missing file mouths/ah.png" in out.out and "cannot be used" in out.err
    assert not check_character(r.out_dir).ok
