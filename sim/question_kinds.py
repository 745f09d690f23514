"""Ground truth for the answer kinds beyond the paper's templates: counting and "when".

Built on the question engine's rule (`sim.questions`): an instance is *seen* at a step when that
step observes more than 10% of its top-down footprint (`seen_steps`).

- Counting, "how many <Xs> did you see?", for each category with a seen instance: the number of
  its seen instances (``count``) and their ids. A category placed in the house but never seen
  has no question (the tour cannot tell it from one that is not there).
- "when did you first (last) see the <X>?" for each category with a seen instance: the step at
  which the first (last) of its instances was first (last) seen (``step``), the instances seen
  then (``answer_instances``) and the runs of steps at which those were seen (``seen``).

The question texts parse to their kind and category with `models.phrasing.parse_question`
(tests/sim/test_question_kinds.py checks it). `count_scores` and `when_scores` are the kinds'
metrics: exact count accuracy and mean absolute error; the mean absolute step error and the
share within a tolerance. Pure numpy, as `sim.questions`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from sim.groundtruth import observed_cells
from sim.questions import intervals, seen_steps
from storage.conventions import CATEGORIES, Intrinsics, MapGeometry

__all__ = [
    "count_questions",
    "count_scores",
    "kind_questions",
    "observed_steps",
    "plural",
    "when_questions",
    "when_scores",
]


def plural(category: str) -> str:
    """The words of a category in the plural ("washing_machine" -> "washing machines")."""
    words = category.replace("_", " ")
    if words.endswith("s"):
        return words
    return words + ("es" if words.endswith(("sh", "ch", "x")) else "s")


def _by_category(seen: dict[int, np.ndarray], categories: dict[int, str]) -> dict[str, list[int]]:
    by: dict[str, list[int]] = {}
    for iid in sorted(seen):
        by.setdefault(categories[iid], []).append(iid)
    return {c: by[c] for c in CATEGORIES if c in by}


def count_questions(seen: dict[int, np.ndarray], categories: dict[int, str]) -> list[dict]:
    """One counting question per category with a seen instance: kind, category, question,
    count and answer_instances (ids)."""
    return [
        {"kind": "count", "category": c, "question": f"how many {plural(c)} did you see?",
         "count": len(ids), "answer_instances": ids}
        for c, ids in _by_category(seen, categories).items()
    ]  # fmt: skip


def when_questions(seen: dict[int, np.ndarray], categories: dict[int, str]) -> list[dict]:
    """Per category with a seen instance, "when did you first / last see the X?": kind,
    type, category, question, step (the answer), answer_instances and, for each answer
    instance, the runs of steps at which it was seen."""
    out = []
    for c, ids in _by_category(seen, categories).items():
        for kind in ("first", "last"):
            ends = {i: int(seen[i][0] if kind == "first" else seen[i][-1]) for i in ids}
            step = min(ends.values()) if kind == "first" else max(ends.values())
            answer = [i for i in ids if ends[i] == step]
            out.append({
                "kind": "when", "type": kind, "category": c,
                "question": f"when did you {kind} see the {c.replace('_', ' ')}?", "step": step,
                "answer_instances": answer, "seen": {str(i): intervals(seen[i]) for i in answer},
            })  # fmt: skip
    return out


def observed_steps(
    frames: Iterable[tuple[np.ndarray, Intrinsics, np.ndarray]], geom: MapGeometry
) -> list[np.ndarray]:
    """Per step, the flat cells its depth observes (`sim.groundtruth.observed_cells`), from
    (depth_m (H, W) float32, intrinsics, c2w (4, 4)) of each frame in order."""
    return [observed_cells(d, intr, c2w, geom) for d, intr, c2w in frames]


def kind_questions(
    observed: list[np.ndarray], instance_map: np.ndarray, categories: dict[int, str]
) -> list[dict]:
    """Counting and when-questions of a tour from its per-step observed cells, top-down
    instance map ((rows, cols) uint16) and ``{instance id: category}``."""
    seen = seen_steps(observed, instance_map)
    seen = {i: s for i, s in seen.items() if i in categories}
    return count_questions(seen, categories) + when_questions(seen, categories)


def count_scores(predicted: Sequence[int], truth: Sequence[int]) -> dict[str, float]:
    """Exact-count accuracy and mean absolute error of predicted counts (same order)."""
    if len(predicted) != len(truth):
        raise ValueError(f"{len(predicted)} predicted counts for {len(truth)} questions")
    if not truth:
        raise ValueError("no counting questions to score")
    p, t = np.asarray(predicted, np.float64), np.asarray(truth, np.float64)
    return {"exact": float((p == t).mean()), "mae": float(np.abs(p - t).mean()), "n": len(t)}


def when_scores(
    predicted: Sequence[int | None], truth: Sequence[int], within: int = 10
) -> dict[str, float]:
    """The mean absolute step error over the answered questions (a prediction of None: no
    answer), the share of all questions answered within ``within`` steps of the truth, and
    the share answered."""
    if len(predicted) != len(truth):
        raise ValueError(f"{len(predicted)} predicted steps for {len(truth)} questions")
    if not truth:
        raise ValueError("no when-questions to score")
    pairs = [(p, t) for p, t in zip(predicted, truth, strict=True) if p is not None]
    err = np.array([abs(p - t) for p, t in pairs], np.float64)
    return {
        "answered": len(pairs) / len(truth),
        "mae_steps": float(err.mean()) if err.size else float("nan"),
        f"within_{within}": float((err <= within).sum() / len(truth)),
        "n": len(truth),
    }
