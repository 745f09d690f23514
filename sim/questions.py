"""The question engine of the paper (Sec. 3, "Questions Grounded in Tours").

- An instance is *seen* at a step when that step's observed cells cover more than 10% of its
  top-down footprint.
- Spatial questions "where did you see the <X>?" for each category with 1 to 5 seen instances; the
  answer is every seen instance of the category. The categories are the 30 of
  ``storage.conventions.CATEGORIES`` (a world of the paper's 12 gives questions about those
  only), named in the text with spaces ("washing machine").
- "where did you first see the <X>?" / "... last see ..." for each category with at least 2 seen
  instances; the answer is the instance with the earliest first (latest last) seen step. Instances
  tied on that step are all answers.
- The top-down answer mask is the answer instances' cells within the cells observed during the
  tour; a frame's egocentric answer mask is its pixels of answer instances.

Pure numpy: the service and the evaluator use it without the renderer.
"""

from __future__ import annotations

import numpy as np

from storage.conventions import CATEGORIES, SEEN_FRACTION, intervals

__all__ = [
    "SEEN_FRACTION",
    "egocentric_answer_mask",
    "generate_questions",
    "intervals",
    "seen_steps",
    "topdown_answer_mask",
]

MAX_SPATIAL_INSTANCES = 5


def seen_steps(
    observed: list[np.ndarray], instance_map: np.ndarray, fraction: float = SEEN_FRACTION
) -> dict[int, np.ndarray]:
    """Steps at which each instance is seen.

    observed: per step, flat indices of the observed cells; instance_map: (rows, cols) uint16,
    0 = no instance. Returns {instance id: (S,) int64 sorted steps}, only for seen instances.
    """
    flat = instance_map.reshape(-1).astype(np.int64)
    n = int(flat.max()) + 1 if flat.size else 1
    footprint = np.bincount(flat, minlength=n)
    hits: dict[int, list[int]] = {}
    for step, cells in enumerate(observed):
        counts = np.bincount(flat[cells], minlength=n)
        frac = np.divide(counts, footprint, out=np.zeros(n), where=footprint > 0)
        for iid in np.nonzero(frac > fraction)[0]:
            if iid != 0:
                hits.setdefault(int(iid), []).append(step)
    return {k: np.asarray(v, np.int64) for k, v in sorted(hits.items())}


def _question(
    kind: str, category: str, answers: list[int], seen: dict[int, np.ndarray], candidates: list[int]
) -> dict:
    name = category.replace("_", " ")  # washing_machine: "washing machine"
    text = {
        "spatial": f"where did you see the {name}?",
        "first": f"where did you first see the {name}?",
        "last": f"where did you last see the {name}?",
    }[kind]
    return {
        "type": kind,
        "category": category,
        "question": text,
        "answer_instances": answers,
        "seen": {str(i): intervals(seen[i]) for i in candidates},
    }


def generate_questions(seen: dict[int, np.ndarray], categories: dict[int, str]) -> list[dict]:
    """Questions for a tour from its seen steps and ``{instance id: category name}``.

    Each question: type, category, question text, answer_instances (ids) and, for every seen
    instance of the category, the runs of steps at which it was seen.
    """
    by_cat: dict[str, list[int]] = {}
    for iid in seen:
        by_cat.setdefault(categories[iid], []).append(iid)
    out: list[dict] = []
    for cat in CATEGORIES:
        inst = sorted(by_cat.get(cat, []))
        if not inst:
            continue
        if len(inst) <= MAX_SPATIAL_INSTANCES:
            out.append(_question("spatial", cat, inst, seen, inst))
        if len(inst) >= 2:
            first = min(int(seen[i][0]) for i in inst)
            last = max(int(seen[i][-1]) for i in inst)
            out.append(
                _question("first", cat, [i for i in inst if seen[i][0] == first], seen, inst)
            )
            out.append(_question("last", cat, [i for i in inst if seen[i][-1] == last], seen, inst))
    for k, q in enumerate(out):
        q["id"] = k
    return out


def topdown_answer_mask(
    instance_map: np.ndarray, observed_map: np.ndarray, answer_instances: list[int]
) -> np.ndarray:
    """(rows, cols) bool: answer instances' cells that were observed during the tour."""
    return np.isin(instance_map, answer_instances) & observed_map.astype(bool)


def egocentric_answer_mask(instances: np.ndarray, answer_instances: list[int]) -> np.ndarray:
    """(H, W) bool: a frame's pixels of answer instances (``instances``: (H, W) uint16)."""
    return np.isin(instances, answer_instances)
