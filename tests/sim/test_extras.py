"""Tests of the worlds with the 30 categories and with clutter (``sim.extras``)."""

from __future__ import annotations

from collections import Counter

import numpy as np
import pytest

from sim.groundtruth import semantic_from_instances
from sim.house import HouseConfig
from sim.questions import generate_questions
from sim.render import Renderer
from sim.world import WorldConfig, generate_world
from storage.conventions import (
    CATEGORIES,
    NUM_CLASSES,
    PAPER_CATEGORIES,
    CategorySet,
    category_id,
)

ADDED = CATEGORIES[12:]
SMALL = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=4, max_area_m2=60.0))
ALL = WorldConfig(categories=CategorySet.ALL)


@pytest.fixture(scope="module")
def all_worlds():
    """The plans (no rendering) of 10 full-size houses with the 30 categories."""
    return [generate_world(seed, "train", ALL) for seed in range(10)]


@pytest.mark.slow
def test_every_added_category_is_placed_in_several_houses(all_worlds):
    """test that across 10 houses each of the 18 added categories is in at least 2 of them."""
    houses = Counter(c for w in all_worlds for c in {p.category for p in w.placements})
    assert {c: houses[c] for c in ADDED if houses[c] < 2} == {}


@pytest.mark.slow
def test_extras_leave_the_papers_furniture_in_place(all_worlds):
    """test that a world with the 30 categories keeps the paper's furniture of its seed, where
    the default world has it, and numbers the new instances after it."""
    for w in all_worlds[:3]:
        base = generate_world(w.seed, "train")
        n = len(base.placements)
        keep = [(p.instance_id, p.key, p.x, p.y, p.z, p.yaw) for p in w.placements[:n]]
        assert keep == [(p.instance_id, p.key, p.x, p.y, p.z, p.yaw) for p in base.placements]
        assert {p.category for p in w.placements[n:]} <= set(ADDED)
        ids = [p.instance_id for p in w.placements[n:]]
        assert ids == list(range(n + 1, len(w.placements) + 1))


@pytest.mark.slow
def test_the_tour_walks_over_rugs_and_round_door_leaves(all_worlds):
    """test that rugs and wall pieces do not block the tour, and door leaves and floor pieces
    do, while every house is still toured."""
    for w in all_worlds:
        assert len([p for p in w.placements if p.category == "door"]) == len(w.house.doors)
        for p in w.placements:
            if p.category in ("rug", "window", "mirror"):
                assert not p.blocks, p.category
            if p.category in ("door", "fridge", "oven", "toilet", "bathtub", "shower", "bin"):
                assert p.blocks, p.category
    assert all(len(w.c2w) > 100 for w in all_worlds)


def test_a_paper_world_with_clutter_labels_only_paper_categories():
    """test that clutter in a paper world is void (instance 0) and its instances stay the
    paper's 12."""
    w = generate_world(3, "train", WorldConfig(clutter=True))
    assert {p.category for p in w.placements} <= set(PAPER_CATEGORIES)
    assert w.clutter and all(p.instance_id == 0 for p in w.clutter)
    assert {p.category for p in w.clutter} & {"clutter", "picture", "lamp", "mirror", "clock"}
    void = [o for o in w.objects if o.name in {p.key for p in w.clutter}]
    assert void and all(o.instance_id == 0 and o.category == 0 for o in void)


def test_unknown_category_set_is_a_clear_error():
    """test that WorldConfig takes "all" for CategorySet.ALL and refuses other names."""
    assert WorldConfig(categories="all").categories is CategorySet.ALL
    with pytest.raises(ValueError, match="everything"):
        WorldConfig(categories="everything")


def test_ground_truth_of_a_world_with_everything_stays_in_range():
    """test that the top-down ground truth of a small world with the 30 categories and clutter
    holds class ids within 0..30, each instance's cells its category, and void cells under
    clutter on a host."""
    cfg = WorldConfig(width=160, height=120, house=SMALL.house, categories="all", clutter=True)
    w = generate_world(4, "train", cfg)
    with Renderer(cfg.intrinsics) as r:
        r.set_scene(w.objects, w.lighting)
        inst, top = r.render_topdown(w.geom, cfg.house.wall_height_m - 0.05)
    cats = {k: category_id(v) for k, v in w.instance_categories.items()}
    sem = semantic_from_instances(inst, cats)
    assert sem.max() < NUM_CLASSES and sem.dtype == np.uint8
    assert set(np.unique(inst).tolist()) - {0} <= set(cats)
    for iid in np.unique(inst):
        if iid:
            assert (sem[inst == iid] == cats[int(iid)]).all()
    present = {CATEGORIES[c - 1] for c in np.unique(sem) if c}
    assert len(present & set(ADDED)) >= 6, present
    # a clutter piece standing on a host: the cells at its centre are void, higher than the host
    on_hosts = [p for p in w.clutter if p.z > 0.3 and p.category == "clutter"]
    assert on_hosts
    xy = np.array([(p.x, p.y) for p in on_hosts])
    rows, cols = w.geom.cells_of(xy[:, 0], xy[:, 1])
    assert (inst[rows, cols] == 0).mean() > 0.5
    assert (top[rows, cols] > np.array([p.z for p in on_hosts]) - 0.01).mean() > 0.5


def test_questions_cover_the_added_categories():
    """test that the question engine asks spatial, first and last questions about the added
    categories as about the paper's."""
    cats = {1: "tv", 2: "fridge", 3: "fridge", 4: "washing_machine", 5: "chair"}
    seen = {1: np.array([3, 4]), 2: np.array([1, 2]), 3: np.array([5]), 4: np.array([0]),
            5: np.array([7])}  # fmt: skip
    qs = generate_questions(seen, cats)
    got = {(q["type"], q["category"]): q["answer_instances"] for q in qs}
    assert got[("spatial", "tv")] == [1] and got[("spatial", "fridge")] == [2, 3]
    assert got[("first", "fridge")] == [2] and got[("last", "fridge")] == [3]
    assert got[("spatial", "washing_machine")] == [4]
    assert [q["category"] for q in qs if q["type"] == "spatial"] == [
        "chair", "tv", "fridge", "washing_machine"]  # fmt: skip
    assert "where did you see the washing machine?" in {q["question"] for q in qs}
