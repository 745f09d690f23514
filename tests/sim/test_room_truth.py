"""Ground truth and scores of the room questions (`sim.question_kinds`)."""

from __future__ import annotations

import numpy as np
import pytest

from models.phrasing import QuestionKind, parse_question
from sim.house import generate_house
from sim.question_kinds import room_map, room_of_scores, room_questions, room_scores
from storage.conventions import MapGeometry

CELL = 0.05


def _geom(house) -> MapGeometry:
    return MapGeometry.covering(-0.1, -0.1, house.width + 0.1, house.depth + 0.1, CELL)


def test_the_room_map_labels_each_room_rectangle_less_half_a_wall():
    """test that each room's cells cover its rectangle less half a wall, and walls no room."""
    house = generate_house(7)
    geom = _geom(house)
    labels = room_map(house, geom)
    half = house.config.wall_thickness_m / 2
    for room in house.rooms:
        r = room.rect.shrink(half)
        assert (labels == room.index + 1).sum() * CELL**2 == pytest.approx(r.area, rel=0.05)
        row, col = geom.cells_of(np.array([r.centre[0]]), np.array([r.centre[1]]))
        assert labels[row[0], col[0]] == room.index + 1
    assert set(np.unique(labels)) == {0, *(r.index + 1 for r in house.rooms)}


def test_a_perfect_segmentation_scores_one_and_a_wrong_type_zero():
    """test that the true rooms as prediction score IoU 1 and type accuracy 1, that wrong
    types lose the type accuracy only, and that an empty prediction scores 0."""
    house = generate_house(7)
    geom = _geom(house)
    truth = room_map(house, geom)
    types = {r.index + 1: r.type.value for r in house.rooms}
    observed = np.ones_like(truth, bool)
    s = room_scores(truth, types, truth, types, observed, 2.0, CELL)
    assert (s["mean_iou"], s["matched"], s["type_accuracy"]) == (1.0, 1.0, 1.0)
    wrong = {k: "hall" if v != "hall" else "bedroom" for k, v in types.items()}
    s = room_scores(truth, wrong, truth, types, observed, 2.0, CELL)
    assert (s["mean_iou"], s["type_accuracy"]) == (1.0, 0.0)
    s = room_scores(np.zeros_like(truth), {}, truth, types, observed, 2.0, CELL)
    assert (s["mean_iou"], s["matched"]) == (0.0, 0.0)


def test_room_questions_follow_the_rooms_of_the_seen_instances():
    """test that room_of names the types of the rooms the seen instances stand in (ambiguous
    with several), room_contents what was seen in each type, and that the texts parse."""
    house = generate_house(7)
    a, b = house.rooms[0], house.rooms[1]
    seen = {1: np.array([0]), 2: np.array([3]), 3: np.array([5])}
    cats = {1: "bed", 2: "chair", 3: "chair"}
    qs = room_questions(seen, cats, {1: a.index, 2: a.index, 3: b.index}, house)
    of = {q["category"]: q for q in qs if q["kind"] == "room_of"}
    assert of["bed"]["room_types"] == [a.type.value] and not of["bed"]["ambiguous"]
    assert of["chair"]["room_types"] == sorted({a.type.value, b.type.value})
    contents = {q["room"]: q["contents"] for q in qs if q["kind"] == "room_contents"}
    assert "bed" in contents[a.type.value] and "chair" in contents[b.type.value]
    for q in qs:
        assert parse_question(q["question"]).kind is QuestionKind(q["kind"])


def test_room_of_scores_count_any_true_type_and_no_answer_as_wrong():
    """test that room_of accuracy accepts any of the true types and counts None wrong."""
    s = room_of_scores(["bedroom", None, "kitchen"], [["bedroom"], ["hall"], ["office", "kitchen"]])
    assert s["accuracy"] == pytest.approx(2 / 3) and s["answered"] == pytest.approx(2 / 3)
    with pytest.raises(ValueError, match="2 predicted"):
        room_of_scores(["a", "b"], [["a"]])
