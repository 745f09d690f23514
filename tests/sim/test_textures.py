"""The floors' and walls' textures without GIMP's patterns: an error naming the package, or
procedural stand-ins when asked for."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

from sim import textures
from sim.textures import PROCEDURAL_FALLBACK, TexturesMissing, floor_texture, wall_texture

SEEDS = range(60)  # enough draws that GIMP patterns are chosen for floors and for walls


def _draw_all(make) -> list[tuple[np.ndarray, float]]:
    return [make(np.random.default_rng(s)) for s in SEEDS]


def test_missing_gimp_patterns_are_an_error_naming_gimp_data(tmp_path: Path, monkeypatch) -> None:
    """test that floors and walls that draw a GIMP pattern where none is installed raise
    TexturesMissing naming the Debian package and the folder, rather than drawing another
    texture (which would change the house made from the seed)."""
    monkeypatch.setattr(textures, "GIMP_PATTERN_DIR", tmp_path / "patterns")
    with pytest.raises(TexturesMissing, match="install the Debian package gimp-data") as err:
        _draw_all(lambda rng: floor_texture(rng, "living"))
    assert str(tmp_path / "patterns") in str(err.value)
    with pytest.raises(TexturesMissing, match="gimp-data"):
        _draw_all(wall_texture)


def test_a_partial_pattern_set_is_an_error_naming_the_missing_files(
    tmp_path: Path, monkeypatch
) -> None:
    """test that a set missing some of the curated patterns of a kind is refused, naming
    them (fewer patterns would change which one a seed draws)."""
    if not textures.gimp_patterns("brick"):
        pytest.skip("gimp-data is not installed")
    dst = tmp_path / "patterns"
    (dst / "Stone").mkdir(parents=True)
    shutil.copy(textures.GIMP_PATTERN_DIR / "Stone/brick.pat", dst / "Stone/brick.pat")
    monkeypatch.setattr(textures, "GIMP_PATTERN_DIR", dst)
    with pytest.raises(TexturesMissing, match=r"Wood/\w+\.pat"):
        _draw_all(lambda rng: floor_texture(rng, "living"))


def test_procedural_textures_when_asked_for_stand_in_for_missing_patterns(
    tmp_path: Path, monkeypatch
) -> None:
    """test that the PROCEDURAL_FALLBACK set makes every floor and wall without GIMP's
    patterns, as seamless-size uint8 RGB with a positive tile size."""
    monkeypatch.setattr(textures, "GIMP_PATTERN_DIR", tmp_path / "patterns")
    made = _draw_all(lambda rng: PROCEDURAL_FALLBACK.floor_texture(rng, "living"))
    made += _draw_all(PROCEDURAL_FALLBACK.wall_texture)
    for tex, tile_m in made:
        assert tex.dtype == np.uint8 and tex.ndim == 3 and tex.shape[2] == 3
        assert tile_m > 0


def test_installed_patterns_give_the_same_textures_for_the_same_seed() -> None:
    """test that with gimp-data installed the default functions never raise and the same
    seed gives the same floors and walls, with or without the fallback allowed."""
    if not textures.gimp_patterns("floor"):
        pytest.skip("gimp-data is not installed")
    for s in SEEDS:
        a = floor_texture(np.random.default_rng(s), "living")
        b = PROCEDURAL_FALLBACK.floor_texture(np.random.default_rng(s), "living")
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
        c, d = wall_texture(np.random.default_rng(s)), wall_texture(np.random.default_rng(s))
        assert np.array_equal(c[0], d[0]) and c[1] == d[1]
