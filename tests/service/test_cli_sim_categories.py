"""``emqa sim tour`` / ``sim dataset`` / ``sim pictures`` with --categories and --clutter."""

from __future__ import annotations

from pathlib import Path

import pytest
from mcap.reader import make_reader

from service.cli import main
from service.cli._world import CATEGORY_SETS
from storage.conventions import PAPER_CATEGORIES, CategorySet


def test_the_category_choices_are_the_enum():
    """test that the CLI's spelled-out category sets are exactly CategorySet's."""
    assert tuple(c.value for c in CategorySet) == CATEGORY_SETS


def test_sim_tour_with_all_categories_and_clutter(tmp_path: Path):
    """test that --categories all --clutter write a tour whose metadata says so and whose ground
    truth holds instances of the added categories."""
    from storage.tourfile import read_ground_truth

    out = tmp_path / "t.mcap"
    argv = ["sim", "tour", "--seed", "3", "--out", str(out), "--width", "64", "--height", "48",
            "--max-frames", "2", "--categories", "all", "--clutter"]  # fmt: skip
    assert main(argv) == 0
    with open(out, "rb") as fh:
        meta = [dict(m.metadata) for m in make_reader(fh).iter_metadata() if m.name == "emqa.tour"]
    assert meta[0]["categories"] == "all" and meta[0]["clutter"] == "true"
    cats = {v["category"] for v in read_ground_truth(out).instances.values()}
    assert cats - set(PAPER_CATEGORIES), cats


def test_sim_tour_refuses_an_unknown_category_set(tmp_path: Path, capsys):
    """test that --categories with another name exits 2 naming the choices."""
    with pytest.raises(SystemExit) as exc:
        main(["sim", "tour", "--seed", "1", "--out", str(tmp_path / "t.mcap"),
              "--categories", "everything"])  # fmt: skip
    assert exc.value.code == 2
    assert "'paper', 'all'" in capsys.readouterr().err
