"""The question engine's rules on small hand-built scenes."""

import numpy as np

from sim.questions import (
    egocentric_answer_mask,
    generate_questions,
    intervals,
    seen_steps,
    topdown_answer_mask,
)


def _scene() -> np.ndarray:
    """A 10x10 instance map: instance 1 (10 cells) row 0, instance 2 (10 cells) row 5."""
    m = np.zeros((10, 10), np.uint16)
    m[0, :] = 1
    m[5, :] = 2
    return m


def _cells(m: np.ndarray, rows: int, cols: range) -> np.ndarray:
    return np.array([rows * m.shape[1] + c for c in cols], np.int64)


def test_seen_needs_more_than_ten_percent_of_the_footprint():
    """test that an instance is seen only when a step covers more than 10% of its footprint."""
    m = _scene()
    one_cell = _cells(m, 0, range(1))  # 10% exactly: not seen
    two_cells = _cells(m, 0, range(2))  # 20%: seen
    seen = seen_steps([one_cell, two_cells, one_cell], m)
    assert list(seen) == [1]
    assert seen[1].tolist() == [1]


def test_spatial_question_for_one_to_five_instances():
    """test that spatial questions exist for categories with 1..5 seen instances, not 6."""
    seen = {i: np.array([i]) for i in range(1, 8)}
    cats = {1: "bed", 2: "sofa", 3: "sofa"} | {i: "chair" for i in range(4, 10)}
    # chairs 4..7 seen = 4 instances -> spatial; add two more chairs to reach 6 -> no spatial
    qs = generate_questions(seen, cats)
    kinds = {(q["type"], q["category"]) for q in qs}
    assert ("spatial", "bed") in kinds and ("spatial", "sofa") in kinds
    assert ("spatial", "chair") in kinds
    seen6 = seen | {8: np.array([8]), 9: np.array([9])}
    kinds6 = {(q["type"], q["category"]) for q in generate_questions(seen6, cats)}
    assert ("spatial", "chair") not in kinds6
    assert ("first", "chair") in kinds6


def test_first_last_need_two_instances_and_pick_as_the_paper():
    """test that first/last need >= 2 seen instances and pick earliest first / latest last."""
    seen = {
        1: np.array([5, 6, 40]),  # first seen at 5, last at 40
        2: np.array([2, 3]),  # first seen at 2 -> the first; last at 3
        3: np.array([30, 31]),  # last at 31
        4: np.array([10]),  # the only bed
    }
    cats = {1: "plant", 2: "plant", 3: "plant", 4: "bed"}
    qs = {(q["type"], q["category"]): q for q in generate_questions(seen, cats)}
    assert qs[("first", "plant")]["answer_instances"] == [2]
    assert qs[("last", "plant")]["answer_instances"] == [1]  # 40 is the latest last sighting
    assert qs[("spatial", "plant")]["answer_instances"] == [1, 2, 3]
    assert ("first", "bed") not in qs and ("last", "bed") not in qs
    assert qs[("last", "plant")]["seen"]["1"] == [[5, 6], [40, 40]]
    assert qs[("first", "plant")]["question"] == "where did you first see the plant?"


def test_first_and_last_may_coincide():
    """test that one instance can be both the first and the last seen (a loop)."""
    seen = {1: np.array([0, 50]), 2: np.array([10, 20])}
    qs = {q["type"]: q for q in generate_questions(seen, {1: "sofa", 2: "sofa"})}
    assert qs["first"]["answer_instances"] == qs["last"]["answer_instances"] == [1]


def test_answer_masks_cover_observed_answer_cells_only():
    """test that the top-down answer mask is the answer instances within the observed cells."""
    m = _scene()
    observed = np.zeros_like(m, bool)
    observed[:, :5] = True
    mask = topdown_answer_mask(m, observed, [2])
    assert mask.sum() == 5 and mask[5, :5].all() and not mask[0].any()
    ego = egocentric_answer_mask(np.array([[0, 1], [2, 2]], np.uint16), [2])
    assert ego.tolist() == [[False, False], [True, True]]


def test_intervals_are_inclusive_runs():
    """test that sorted steps become inclusive runs."""
    assert intervals(np.array([1, 2, 3, 7, 9, 10])) == [[1, 3], [7, 7], [9, 10]]
    assert intervals(np.array([], np.int64)) == []


def test_short_tours_crop_the_map_and_keep_step_windows():
    """test that a short tour is a window of steps on a crop centred on what it observed."""
    from sim.short_tours import cut_short_tours
    from storage.conventions import MapGeometry

    geom = MapGeometry(0.0, 0.0, 0.02, 400, 500)
    inst = np.zeros((400, 500), np.uint16)
    inst[300:310, 400:410] = 1  # a plant far from everything else
    inst[10:20, 10:20] = 2
    cells = [np.array([r * 500 + c for r in range(300, 310) for c in range(400, 410)])] * 30
    tours = cut_short_tours(
        cells, inst, geom, {1: "plant", 2: "bed"}, np.random.default_rng(0), count=3, length=20
    )
    assert len(tours) == 3
    for t in tours:
        assert t.instance_map.shape == (250, 250) and len(t.observed) == 20
        assert (t.instance_map == 1).sum() == 100 and (t.instance_map == 2).sum() == 0
        assert abs(t.geom.origin_x - t.col0 * 0.02) < 1e-9
        assert [q["category"] for q in t.questions] == ["plant"]
        assert t.questions[0]["seen"]["1"] == [[0, 19]]
