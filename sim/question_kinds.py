"""Ground truth for the answer kinds beyond the paper's templates: counting, "when" and rooms.

Built on the question engine's rule (`sim.questions`): an instance is *seen* at a step when that
step observes more than 10% of its top-down footprint (`seen_steps`).

- Counting, "how many <Xs> did you see?", for each category with a seen instance: the number of
  its seen instances (``count``) and their ids. A category placed in the house but never seen
  has no question (the tour cannot tell it from one that is not there).
- "when did you first (last) see the <X>?" for each category with a seen instance: the step at
  which the first (last) of its instances was first (last) seen (``step``), the instances seen
  then (``answer_instances``) and the runs of steps at which those were seen (``seen``).

- Rooms, from the house plan (`sim.house`: each room a rectangle and a `RoomType`): the room map
  (`room_map`: each cell whose centre lies inside a room's rectangle, less half a wall, labelled
  with the room's index + 1); "which room is the <X> in?" for each category with a seen
  instance (``room_types``: the types of the rooms its seen instances stand in, any of them a
  right answer; ``ambiguous`` when there are several); "what is in the <room>?" for each room
  type with a seen instance (``contents``: the categories seen there).

The question texts parse to their kind and category with `models.phrasing.parse_question`
(tests/sim/test_question_kinds.py checks it). `count_scores` and `when_scores` are the kinds'
metrics: exact count accuracy and mean absolute error; the mean absolute step error and the
share within a tolerance; `room_scores`: each observed room's best IoU with a predicted room
(over the observed cells) and the share of rooms matched (IoU >= 0.5) with the right type;
`room_of_scores`: the share of room_of questions answered with a right type. Pure numpy, as
`sim.questions`.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence

import numpy as np

from sim.groundtruth import observed_cells
from sim.house import House
from sim.questions import intervals, seen_steps
from storage.conventions import CATEGORIES, Intrinsics, MapGeometry

__all__ = [
    "count_questions",
    "count_scores",
    "kind_questions",
    "observed_steps",
    "plural",
    "room_map",
    "room_of_scores",
    "room_questions",
    "room_scores",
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


# -- rooms ------------------------------------------------------------------------------------
def room_map(house: House, geom: MapGeometry) -> np.ndarray:
    """(rows, cols) int32: room index + 1 on the cells whose centre lies inside the room's
    rectangle less half a wall (``house.config.wall_thickness_m``), 0 elsewhere (walls, out)."""
    half = house.config.wall_thickness_m / 2
    xs = geom.origin_x + (np.arange(geom.cols) + 0.5) * geom.cell_m  # (cols,) cell centres
    ys = geom.origin_y + (np.arange(geom.rows) + 0.5) * geom.cell_m  # (rows,)
    out = np.zeros((geom.rows, geom.cols), np.int32)
    for room in house.rooms:
        r = room.rect.shrink(half)
        inside_y = (ys >= r.y0) & (ys < r.y1)
        inside_x = (xs >= r.x0) & (xs < r.x1)
        out[np.ix_(inside_y, inside_x)] = room.index + 1
    return out


def room_questions(
    seen: dict[int, np.ndarray], categories: dict[int, str], rooms: dict[int, int], house: House
) -> list[dict]:
    """room_of questions per category with a seen instance and room_contents questions per
    room type with a seen instance; ``rooms``: {instance id: room index} (the placements')."""
    types = {r.index: r.type.value for r in house.rooms}
    out = []
    for c, ids in _by_category(seen, categories).items():
        idx = sorted({rooms[i] for i in ids if i in rooms})
        found = sorted({types[i] for i in idx})
        if found:
            out.append({"kind": "room_of", "category": c, "rooms": idx, "room_types": found,
                        "ambiguous": len(found) > 1,
                        "question": f"which room is the {c.replace('_', ' ')} in?"})  # fmt: skip
    held: dict[str, set[str]] = {}
    for i in seen:
        if i in rooms and i in categories:
            held.setdefault(types[rooms[i]], set()).add(categories[i])
    for t in sorted(held):
        out.append({"kind": "room_contents", "room": t, "contents": sorted(held[t]),
                    "question": f"what is in the {t.replace('_', ' ')}?"})  # fmt: skip
    return out


def room_scores(
    predicted: np.ndarray, predicted_types: dict[int, str | None], truth: np.ndarray,
    truth_types: dict[int, str], observed: np.ndarray, min_m2: float, cell_m: float,
) -> dict[str, float]:  # fmt: skip
    """Room segmentation against the house's rooms, over the ``observed`` cells only: for each
    true room with at least ``min_m2`` observed, the IoU with the predicted room overlapping it
    most; ``type_accuracy``: the share of those rooms whose best match has IoU >= 0.5 and
    their type. predicted / truth: (rows, cols) labels (0 = no room)."""
    if predicted.shape != truth.shape or observed.shape != truth.shape:
        raise ValueError(f"maps of shapes {predicted.shape}, {truth.shape}, {observed.shape}")
    p, t = predicted * observed, truth * observed
    ious, typed, rows = [], [], []
    for lab in np.unique(t[t > 0]):
        tm = t == lab
        if tm.sum() * cell_m**2 < min_m2:
            continue
        overlap = np.bincount(p[tm], minlength=int(p.max()) + 1)
        overlap[0] = 0
        best = int(overlap.argmax())
        iou = 0.0
        if best:
            pm = p == best
            iou = float((tm & pm).sum() / (tm | pm).sum())
        ious.append(iou)
        ok = iou >= 0.5 and predicted_types.get(best) == truth_types[int(lab)]
        typed.append(ok)
        rows.append({"room": int(lab), "type": truth_types[int(lab)], "iou": round(iou, 4),
                     "predicted_type": predicted_types.get(best) if best else None})
    if not ious:
        raise ValueError(f"no room with {min_m2} m² observed to score")
    return {"mean_iou": float(np.mean(ious)), "matched": float(np.mean([i >= 0.5 for i in ious])),
            "type_accuracy": float(np.mean(typed)), "n": len(ious), "rooms": rows}  # fmt: skip


def room_of_scores(predicted: Sequence[str | None], truth: Sequence[Sequence[str]]) -> dict:
    """The share of room_of questions whose predicted room type is one of the true ones (a
    prediction of None: no room named), and the share answered with a room."""
    if len(predicted) != len(truth):
        raise ValueError(f"{len(predicted)} predicted rooms for {len(truth)} questions")
    if not truth:
        raise ValueError("no room_of questions to score")
    right = [p is not None and p in t for p, t in zip(predicted, truth, strict=True)]
    return {"accuracy": float(np.mean(right)),
            "answered": float(np.mean([p is not None for p in predicted])), "n": len(truth)}
