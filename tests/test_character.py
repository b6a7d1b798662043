"""Characters: the shipped art, the character.toml format, validation and the fallback chain."""
from __future__ import annotations

import itertools
import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from live2d_sync.characters.character import (DEFAULT_CHARACTER, CharacterError, character_dirs, check_character,
                                   fallback_chain, list_characters, load_character, parse_viseme)
from live2d_sync.engine.visemes import CANONICAL, MOUTH_SETS, PRESTON_BLAIR, RHUBARB

SHIPPED = ("mochi", "nova")


def _png(path: Path, w: int, h: int, bgra=(40, 80, 200, 255)) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    img = np.zeros((h, w, 4), np.uint8)
    img[:] = bgra
    cv2.imwrite(str(path), img)


def make_character(root: Path, mouths: dict[str, str] | None = None, *, extra: str = "",
                   names: str | None = None, size=(64, 64), layers: str | None = None) -> Path:
    """A tiny character folder; each mouth gets a distinctly coloured sprite."""
    root.mkdir(parents=True, exist_ok=True)
    _png(root / "face.png", 48, 48, (200, 200, 255, 255))
    _png(root / "eyes.png", 20, 6, (0, 0, 0, 255))
    _png(root / "eyes_closed.png", 20, 6, (90, 90, 90, 255))
    mouths = mouths if mouths is not None else {n: f"m/{n.lower()}.png" for n in CANONICAL}
    lines = []
    for k, (name, file) in enumerate(mouths.items()):
        _png(root / file, 12, 8, (k * 20 % 256, 255 - k * 20 % 256, k * 7 % 256, 255))
        lines.append(f'"{name}" = "{file}"')
    names_line = f'names = "{names}"\n' if names else ""
    layers = layers if layers is not None else """
[[layers]]
name = "face"
file = "face.png"
offset = [8, 8]

[[layers]]
name = "mouth"
mouth = true

[[layers]]
name = "eyes"
file = "eyes.png"
closed_file = "eyes_closed.png"
offset = [22, 24]
"""
    (root / "character.toml").write_text(f"""
[canvas]
width = {size[0]}
height = {size[1]}

[mouth]
anchor = [32, 44]
{names_line}
[blink]
interval_ms = 3000
{layers}
{extra}
[mouths]
""" + "\n".join(lines) + "\n")
    return root


# --- shipped characters --------------------------------------------------------------------

def test_shipped_characters_are_listed_and_the_default_is_one_of_them():
    names = list_characters()
    for n in SHIPPED:
        assert n in names
    assert DEFAULT_CHARACTER in names
    assert character_dirs()[0] == Path(__file__).resolve().parents[1] / "art"


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_character_has_every_canonical_mouth_blinks_and_a_sheet(name):
    c = load_character(name)
    assert not check_character(name).errors
    assert {k for k in c.mouths} == {("canonical", n) for n in CANONICAL}
    assert c.has_blink
    assert (c.root / "sheet.png").is_file()
    # Layers are separate files: face and body are not baked into one image.
    assert len([l for l in c.layers if not l.is_mouth]) >= 5
    assert sum(l.is_mouth for l in c.layers) == 1


@pytest.mark.parametrize("name", SHIPPED)
def test_shipped_mouths_all_differ_and_have_soft_transparent_edges(name):
    c = load_character(name)
    sprites = {k[1]: sp.image for k, sp in c.mouths.items()}
    for a, b in itertools.combinations(CANONICAL, 2):
        diff = np.abs(sprites[a].astype(int) - sprites[b].astype(int)).sum()
        assert diff > 1000 * 255 // 40, f"{name}: mouths {a} and {b} look the same"
    for v, img in sprites.items():
        alpha = img[..., 3]
        assert alpha[0, 0] == 0 and alpha[-1, -1] == 0, f"{name} {v}: corners not transparent"
        partial = np.count_nonzero((alpha > 0) & (alpha < 255))
        assert partial > 20, f"{name} {v}: edges are not anti-aliased"


def test_rest_and_closed_mouths_are_small_and_open_mouths_big():
    for name in SHIPPED:
        c = load_character(name)
        area = {k[1]: np.count_nonzero(sp.image[..., 3] > 128) for k, sp in c.mouths.items()}
        assert area["Ah"] > 2 * area["M"]
        assert area["Ah"] > area["Oh"] > area["W-Oo"]
        assert area["W-Oo"] < area["Ee"]


# --- names and search path -----------------------------------------------------------------

def test_unknown_name_lists_the_available_characters():
    with pytest.raises(CharacterError) as e:
        load_character("no-such-character")
    msg = str(e.value)
    assert "unknown character 'no-such-character'" in msg and "mochi" in msg and "nova" in msg


@pytest.mark.parametrize("bad", ["mo chi", "a;b", "x" * 65, "", "naïve"])
def test_bad_names_are_refused_without_touching_the_filesystem(bad):
    with pytest.raises(CharacterError):
        load_character(bad)


def test_characters_load_from_a_named_folder_and_from_the_environment(tmp_path, monkeypatch):
    make_character(tmp_path / "extra" / "tiny")
    assert "tiny" not in list_characters()
    assert "tiny" in list_characters([tmp_path / "extra"])
    assert load_character("tiny", [tmp_path / "extra"]).name == "tiny"
    monkeypatch.setenv("LIVE2D_SYNC_ART", os.pathsep.join([str(tmp_path / "nothing"), str(tmp_path / "extra")]))
    assert "tiny" in list_characters()
    assert load_character("tiny").root == (tmp_path / "extra" / "tiny").resolve()


def test_a_path_to_a_folder_or_its_toml_loads_it(tmp_path):
    d = make_character(tmp_path / "pal")
    assert load_character(d).name == "pal"
    assert load_character(str(d / "character.toml")).name == "pal"


def test_files_outside_the_character_folder_are_refused(tmp_path):
    secret = tmp_path / "secret.png"
    _png(secret, 4, 4)
    d = make_character(tmp_path / "sneaky", {"Ah": "../secret.png", "M": str(secret), "Neutral": "ok.png"})
    (d / "link.png").symlink_to(secret)
    toml = d / "character.toml"
    toml.write_text(toml.read_text() + '"Oh" = "link.png"\n')
    errors = check_character(d).errors
    assert any("'../secret.png' is outside the character folder" in e for e in errors)
    assert any("must be relative" in e for e in errors)
    assert any("'link.png' is outside the character folder" in e for e in errors)


# --- validation ----------------------------------------------------------------------------

def test_check_names_every_missing_file(tmp_path):
    d = make_character(tmp_path / "gappy")
    for f in ("m/ah.png", "m/oh.png", "eyes_closed.png"):
        (d / f).unlink()
    errors = check_character(d).errors
    for f in ("m/ah.png", "m/oh.png", "eyes_closed.png"):
        assert any(f"missing file {f}" in e for e in errors), errors
    with pytest.raises(CharacterError) as e:
        load_character(d)
    assert "m/ah.png" in str(e.value) and "m/oh.png" in str(e.value)


def test_check_reports_bad_sizes(tmp_path):
    d = make_character(tmp_path / "sizes", extra="""
[[layers]]
name = "far away"
file = "face.png"
offset = [500, 500]
""")
    _png(d / "eyes_closed.png", 21, 6)          # blink sprite must match its open sprite
    _png(d / "m/ah.png", 200, 10)               # wider than the canvas
    text = (d / "character.toml").read_text().replace("width = 64", "width = 0")
    (d / "character.toml").write_text(text)
    errors = check_character(d).errors
    assert any("bad size" in e and "[canvas] width = 0" in e for e in errors)
    assert any("bad size" in e and "eyes_closed.png is 21x6" in e for e in errors)
    errors = check_character(make_character(tmp_path / "sizes2", extra="""
[[layers]]
name = "far away"
file = "face.png"
offset = [500, 500]
""")).errors
    assert any("bad size" in e and "entirely outside" in e for e in errors)
    d3 = make_character(tmp_path / "sizes3")
    _png(d3 / "m/ah.png", 200, 10)
    assert any("bad size" in e and "m/ah.png is 200x10" in e for e in check_character(d3).errors)


def test_check_reports_unknown_visemes_and_bad_toml(tmp_path):
    d = make_character(tmp_path / "typo", {"Ahh": "a.png", "Neutral": "n.png", "rhubarb:Q": "q.png"})
    errors = check_character(d).errors
    assert any("'Ahh'" in e and "unknown viseme" in e for e in errors)
    assert any("rhubarb:Q" in e for e in errors)
    (d / "character.toml").write_text("[canvas\nwidth = 3")
    assert "not valid TOML" in check_character(d).errors[0]


def test_unknown_keys_are_warnings_not_errors(tmp_path):
    d = make_character(tmp_path / "extra_keys", extra="[blink.extra]\n")
    text = (d / "character.toml").read_text().replace("[canvas]", "[canvas]\ncolour = 1")
    (d / "character.toml").write_text(text)
    rep = check_character(d)
    assert rep.ok
    assert any("unknown key 'colour'" in w for w in rep.warnings)


# --- fallback chain ------------------------------------------------------------------------

def test_names_parse_in_every_set_with_canonical_first_for_shared_names():
    assert parse_viseme("Ah") == ("canonical", "Ah")
    assert parse_viseme("D") == ("canonical", "D")
    assert parse_viseme("D", "rhubarb") == ("rhubarb", "D")
    assert parse_viseme("rhubarb:F") == ("rhubarb", "F")
    assert parse_viseme("X") == ("rhubarb", "X")
    assert parse_viseme("MBP") == ("preston-blair", "MBP")
    assert parse_viseme("w-oo") == ("canonical", "W-Oo")
    for s, names in MOUTH_SETS.items():
        for n in names:
            assert parse_viseme(n, s) == (s, n)


def test_rhubarb_basic_six_fall_back_by_rhubarbs_own_rules(tmp_path):
    c = load_character(make_character(tmp_path / "six", {n: f"m/{n}.png" for n in "ABCDEF"}))
    assert ("rhubarb", "A") in c.mouths      # bare letters were read as Rhubarb
    assert c.resolve("G", "rhubarb").key == ("rhubarb", "A")
    assert c.resolve("H", "rhubarb").key == ("rhubarb", "C")
    assert c.resolve("X", "rhubarb").key == ("rhubarb", "A")
    # Canonical requests go canonical -> Rhubarb: F is Rhubarb G, which falls back to A.
    assert c.resolve("F").key == ("rhubarb", "A")
    assert c.resolve("L").key == ("rhubarb", "C")
    assert c.resolve("Neutral").key == ("rhubarb", "A")
    assert c.resolve("Ah").key == ("rhubarb", "D")
    assert c.resolve("W-Oo").key == ("rhubarb", "F")


def test_canonical_falls_back_to_rhubarb_then_preston_blair(tmp_path):
    c = load_character(make_character(tmp_path / "mixed", {
        "Neutral": "n.png", "rhubarb:D": "rd.png", "preston-blair:AI": "ai.png", "preston-blair:FV": "fv.png"}))
    assert c.resolve("Ah").key == ("rhubarb", "D")                # Rhubarb before Preston Blair
    assert c.resolve("F").key == ("preston-blair", "FV")          # no Rhubarb G: Preston Blair
    assert c.resolve("AI", "preston-blair").key == ("preston-blair", "AI")  # exact beats fallback
    assert c.resolve("Uh").key == ("canonical", "Neutral")        # nothing like it: the rest mouth


def test_preston_blair_only_art_serves_canonical_and_rhubarb_tracks(tmp_path):
    c = load_character(make_character(tmp_path / "pb", {n: f"m/{n}.png" for n in PRESTON_BLAIR}))
    assert ("preston-blair", "E") in c.mouths  # E read as Preston Blair, not Rhubarb, in a PB set
    assert c.resolve("Ee").key == ("preston-blair", "E")
    assert c.resolve("Ah").key == ("preston-blair", "AI")
    assert c.resolve("A", "rhubarb").key == ("preston-blair", "MBP")
    for n in CANONICAL:
        c.resolve(n)
    for n in RHUBARB:
        c.resolve(n, "rhubarb")


def test_every_request_resolves_even_for_a_single_sprite(tmp_path):
    c = load_character(make_character(tmp_path / "one", {"Oh": "o.png"}))
    for s, names in MOUTH_SETS.items():
        for n in names:
            assert c.resolve(n, s).key == ("canonical", "Oh")


def test_fallback_chain_is_documented_order():
    chain = fallback_chain(("canonical", "F"))
    assert chain[:4] == [("canonical", "F"), ("rhubarb", "G"), ("preston-blair", "FV"), ("rhubarb", "A")]
    assert fallback_chain(("rhubarb", "X"))[:3] == [("rhubarb", "X"), ("canonical", "Neutral"),
                                                   ("preston-blair", "rest")]


def test_unknown_viseme_request_is_a_character_error():
    with pytest.raises(CharacterError, match="unknown viseme 'Zz'"):
        load_character("mochi").resolve("Zz")
