"""Ground truth of the counting and when-questions, on hand-built scenes and a written tour."""

import numpy as np
import pytest

from models.phrasing import QuestionKind, parse_question
from sim.question_kinds import (
    count_questions,
    count_scores,
    kind_questions,
    observed_steps,
    plural,
    when_questions,
    when_scores,
)
from sim.questions import seen_steps
from storage.conventions import CATEGORIES
from storage.tourfile import read_frames, read_ground_truth


def test_counts_are_the_seen_instances_of_each_category():
    """test that a category's count is its seen instances, unseen ones not counted."""
    seen = {1: np.array([0, 1]), 2: np.array([3]), 4: np.array([2])}
    cats = {1: "chair", 2: "chair", 3: "chair", 4: "sofa"}
    qs = {q["category"]: q for q in count_questions(seen, cats)}
    assert qs["chair"]["count"] == 2 and qs["chair"]["answer_instances"] == [1, 2]
    assert qs["sofa"]["count"] == 1 and set(qs) == {"chair", "sofa"}
    assert qs["chair"]["question"] == "how many chairs did you see?"


def test_when_answers_are_the_first_and_last_sighting_of_the_category():
    """test that 'first' answers the earliest first sighting and 'last' the latest last one,
    with the answer instances' runs of steps."""
    seen = {1: np.array([2, 3, 4, 9]), 2: np.array([5, 6]), 3: np.array([2, 12])}
    cats = {1: "bed", 2: "bed", 3: "bed"}
    first, last = when_questions(seen, cats)
    assert (first["type"], first["step"], first["answer_instances"]) == ("first", 2, [1, 3])
    assert (last["type"], last["step"], last["answer_instances"]) == ("last", 12, [3])
    assert first["seen"] == {"1": [[2, 4], [9, 9]], "3": [[2, 2], [12, 12]]}


@pytest.mark.parametrize("category", CATEGORIES)
def test_the_questions_parse_to_their_kind_and_category(category):
    """test that the generated questions of every category parse to the kind and category
    they are ground truth for."""
    assert plural("washing_machine") == "washing machines" and plural("drawers") == "drawers"
    seen, cats = {1: np.array([0])}, {1: category}
    for q in count_questions(seen, cats) + when_questions(seen, cats):
        p = parse_question(q["question"])
        assert (p.kind.value, p.category) == (q["kind"], category)
        if q["kind"] == QuestionKind.WHEN:
            assert p.type.value == q["type"]


def test_a_tours_kind_questions_come_from_its_frames_and_instance_map(small_tour):
    """test that counts and when-answers from a written tour's frames agree with its stored
    spatial questions' sightings (the same seen rule)."""
    path, _ = small_tour
    gt = read_ground_truth(path)
    assert gt is not None
    frames = [(f.depth_m, f.intr, f.c2w) for f in read_frames(path)]
    observed = observed_steps(frames, gt.geom)
    cats = {i: v["category"] for i, v in gt.instances.items()}
    qs = kind_questions(observed, gt.instance_map, cats)
    seen = seen_steps(observed, gt.instance_map)
    counts = {q["category"]: q["count"] for q in qs if q["kind"] == "count"}
    assert counts and sum(counts.values()) == len([i for i in seen if i in cats])
    for q in gt.questions:
        if q["type"] == "spatial":  # every seen instance of the category is its answer
            assert counts[q["category"]] == len(q["answer_instances"])
        else:
            (w,) = [k for k in qs if k["kind"] == "when" and k["type"] == q["type"]
                    and k["category"] == q["category"]]  # fmt: skip
            assert w["answer_instances"] == q["answer_instances"]


def test_the_scores_of_counts_and_times():
    """test count accuracy and error, and step errors with unanswered questions."""
    assert count_scores([2, 1, 0], [2, 3, 0]) == {"exact": 2 / 3, "mae": 2 / 3, "n": 3}
    s = when_scores([10, None, 40], [12, 5, 20], within=5)
    assert s == {"answered": 2 / 3, "mae_steps": 11.0, "within_5": 1 / 3, "n": 3}
    with pytest.raises(ValueError, match="2 predicted counts for 1"):
        count_scores([1, 2], [1])
