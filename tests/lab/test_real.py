"""The real check set (lab/realcheck/) and `emqa eval real` (lab/real.py)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from lab._ortho import build_orthophoto, polygon_mask
from lab.metrics import mask_scores
from lab.real import (
    SEQUENCES,
    EgoLabel,
    default_real_dir,
    ego_mask,
    import_options,
    load_sequence,
)
from service.cli import main
from storage.conventions import MapGeometry
from storage.tourfile import read_frames
from storage.tum import import_tum

REAL = default_real_dir()
needs_real = pytest.mark.skipif(not REAL.is_dir(), reason=f"{REAL} (the real sequences) absent")


@needs_real
@pytest.mark.parametrize("name", SEQUENCES)
def test_polygons_lie_in_the_observed_area(name: str, tmp_path: Path) -> None:
    """test that every labelled polygon lies on the orthophoto's cells, mostly observed ones,
    and every egocentric label is a frame of the check set's import"""
    seq = load_sequence(name)
    out = tmp_path / "tour.mcap"
    import_tum(REAL / name, out, import_options(seq.camera))
    frames = list(read_frames(out))
    ortho = build_orthophoto(frames)
    g = ortho.geom
    for ins in seq.instances:
        x, y = ins.polygon_xy[:, 0], ins.polygon_xy[:, 1]
        assert g.origin_x <= x.min() and x.max() <= g.origin_x + g.cols * g.cell_m, ins.name
        assert g.origin_y <= y.min() and y.max() <= g.origin_y + g.rows * g.cell_m, ins.name
        cells = polygon_mask([ins.polygon_xy], g)
        assert cells.sum() > 100, ins.name  # larger than 0.04 m²
        assert (cells & ortho.observed).sum() > 0.5 * cells.sum(), ins.name
        z_top = np.nanpercentile(ortho.height_m[cells & ortho.observed], 90)
        assert z_top > ins.z_m[0] + 0.2, f"{ins.name}: its cells are floor ({z_top:.2f} m)"
    stamps = {f.stamp_ns: f for f in frames}
    for lab in seq.frames:
        assert lab.stamp_ns in stamps, lab.index
        f = stamps[lab.stamp_ns]
        for i in lab.polygons:
            assert ego_mask(lab, [i], f.intr.width, f.intr.height).sum() >= 50, (lab.index, i)


def test_check_set_has_twelve_labelled_frames() -> None:
    """test that the check set labels at least 12 frames across its sequences, each instance
    on at least one"""
    seqs = [load_sequence(s) for s in SEQUENCES]
    assert sum(len(s.frames) for s in seqs) >= 12
    for s in seqs:
        shown = {i for lab in s.frames for i in lab.polygons}
        assert shown == {i.id for i in s.instances}, s.name


def test_scores_of_a_known_mask() -> None:
    """test that two 1 m squares overlapping by half score IoU 1/3, precision and recall 1/2,
    on cells rasterised from world polygons"""
    g = MapGeometry(-1.0, -1.0, 0.02, 200, 200)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    truth = polygon_mask([square], g)
    assert truth.sum() == 2500  # 50 x 50 cells of 2 cm
    pred = polygon_mask([square + np.array([0.5, 0.0])], g)
    s = mask_scores(pred, truth)
    assert s.iou == pytest.approx(1 / 3)
    assert s.precision == pytest.approx(0.5) and s.recall == pytest.approx(0.5)
    half = g.cells_of(np.array([0.75]), np.array([0.5]))  # a cell in both
    assert pred[half[0][0], half[1][0]] and truth[half[0][0], half[1][0]]
    observed = np.zeros_like(truth)
    observed[:, :75] = True  # x < 0.5 m: only the truth's left half is observed
    assert mask_scores(pred, truth, observed).iou == 0.0


def test_ego_mask_of_a_known_polygon() -> None:
    """test that a labelled 20 x 10 pixel rectangle covers exactly its 200 pixels"""
    rect = np.array([[10.0, 10.0], [29.0, 10.0], [29.0, 19.0], [10.0, 19.0]])
    lab = EgoLabel(0, 0, {1: [rect]})
    m = ego_mask(lab, [1], 64, 48)
    assert m.sum() == 200 and m[10:20, 10:30].all()
    assert not ego_mask(lab, [2], 64, 48).any()


def test_unknown_sequence_is_named() -> None:
    """test that asking for a sequence the check set lacks names the known ones"""
    with pytest.raises(ValueError, match="fr3_cabinet"):
        load_sequence("rgbd_dataset_freiburg1_room")


def test_missing_real_folder_exits_2(tmp_path: Path, capsys) -> None:
    """test that emqa eval real with a missing --real-dir or an unknown --sequence exits 2 with
    a sentence naming it"""
    assert main(["eval", "real", "--real-dir", str(tmp_path / "nowhere")]) == 2
    assert "nowhere is missing" in capsys.readouterr().err
    assert main(["eval", "real", "--real-dir", str(tmp_path), "--sequence", "fr2_desk"]) == 2
    assert "'fr2_desk'" in capsys.readouterr().err


@needs_real
@pytest.mark.slow
def test_eval_real_on_fr3_cabinet(tmp_path: Path, capsys) -> None:
    """test that emqa eval real on fr3_cabinet imports, ingests, asks and prints the table, and
    writes the same figures as JSON"""
    out = tmp_path / "real.json"
    assert main(["eval", "real", "--sequence", "fr3_cabinet", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "| fr3_cabinet | where did you see the drawers? |" in table
    assert "| **mean** |" in table
    doc = json.loads(out.read_text())
    (q,) = doc["questions"]
    assert q["sequence"] == "fr3_cabinet" and q["kind"] == "spatial"
    assert 0.0 <= q["topdown"]["iou"] <= 1.0 and q["truth_m2"] > 0.3  # the pedestal's top
    assert len(q["ego_frames"]) == 6 and 0.0 <= q["egocentric"]["iou"] <= 1.0
    assert doc["categories"]["drawers"]["iou"] == q["topdown"]["iou"]
    assert f"{q['topdown']['iou']:5.3f}" in table
    g = doc["maps"]["fr3_cabinet"]  # the memory's cells lie on the lattice of world (0, 0)
    for k in ("origin_x", "origin_y"):
        assert g[k] / g["cell_m"] == pytest.approx(round(g[k] / g["cell_m"]), abs=1e-6)
    shares = doc["map_shares"]["drawers"]  # what the map calls the pedestal's cells
    assert 0.0 < sum(shares.values()) <= 1.0 + 1e-6 and "| drawers | " in table
