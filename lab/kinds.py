"""The answer kinds beyond a mask, scored through the service: counting, when, and rooms.

`evaluate_kinds` uploads each generated tour (a simulator tour file with its ground truth) to
the service in-process (`fastapi.testclient.TestClient`, storage in a temporary folder, the
weights' calibrated settings) and asks, as the question engine words them:

- every counting and when-question of the tour's ground truth (`sim.question_kinds`, on the
  frames' own depth): ``count`` is the exact share and the mean absolute error, ``when`` the
  mean absolute frame error over the answered questions, the share within 10 frames and the
  share answered;
- every room_of and room_contents question (`sim.question_kinds.room_questions`, the house
  plan being the generator's for the tour's seed, checked against the placements' rooms):
  ``room_of`` scores the first room named (all questions, and the unambiguous ones: the
  category in rooms of one type only), ``room_contents`` the categories named against those
  seen in rooms of that type (precision, recall);
- ``rooms``: the memory's room segmentation (`service.answers.room_map`) against the plan's
  rooms over the cells the memory observed (`sim.question_kinds.room_scores`, rooms with at
  least 2 m² observed): mean IoU, the share matched, the type accuracy.

``emqa eval kinds`` is the command.
"""

from __future__ import annotations

import math
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = ["MIN_ROOM_M2", "evaluate_kinds", "format_kinds"]

MIN_ROOM_M2 = 2.0  # rooms with less observed are not scored
WHEN_WITHIN = 10  # frames: a when-answer this near the truth counts as right


class _Asker:
    def __init__(self, client: Any, tour_id: str) -> None:
        self.client, self.tour_id = client, tour_id

    def __call__(self, question: str) -> dict:
        r = self.client.post(f"/tours/{self.tour_id}/ask", json={"question": question})
        if r.status_code != 200:
            raise RuntimeError(f"{question!r}: HTTP {r.status_code} {r.text}")
        return r.json()


def _house(gt: Any, house_config: Any) -> Any:
    """The tour's house plan, checked: every placement's position lies in its room."""
    from sim.house import generate_house

    house = generate_house(int(gt.tour_meta["seed"]), house_config)
    for iid, inst in gt.instances.items():
        r = house.rooms[inst["room"]].rect
        x, y = inst["position_m"][:2]
        if not (r.x0 - 0.05 <= x <= r.x1 + 0.05 and r.y0 - 0.05 <= y <= r.y1 + 0.05):
            raise ValueError(f"instance {iid} is not in room {inst['room']}: the tour was not "
                             "made with this house configuration")  # fmt: skip
    return house


def _tour_rows(path: Path, ask: _Asker, gt: Any, frames: list, house: Any) -> list[dict]:
    from sim.question_kinds import kind_questions, observed_steps, room_questions
    from sim.questions import seen_steps

    cats = {i: v["category"] for i, v in gt.instances.items()}
    observed = observed_steps(frames, gt.geom)
    rows = []
    for q in kind_questions(observed, gt.instance_map, cats):
        a = ask(q["question"])
        if q["kind"] == "count":
            got, want = a["count"]["count"], q["count"]
        else:
            ans = a["when"]["answer"]
            got, want = (None if ans is None else ans["index"]), q["step"]
        rows.append({"tour": path.name, "question": q["question"], "kind": q["kind"],
                     "truth": want, "answer": got})  # fmt: skip
    seen = {i: s for i, s in seen_steps(observed, gt.instance_map).items() if i in cats}
    rooms_of = {i: v["room"] for i, v in gt.instances.items()}
    for q in room_questions(seen, cats, rooms_of, house):
        a = ask(q["question"])
        got = a["rooms"]["rooms"]
        if q["kind"] == "room_of":
            rows.append({"tour": path.name, "question": q["question"], "kind": "room_of",
                         "truth": q["room_types"], "ambiguous": q["ambiguous"],
                         "answer": got[0]["type"] if got else None,
                         "rooms": [r["name"] for r in got]})  # fmt: skip
        else:
            rows.append({"tour": path.name, "question": q["question"], "kind": "room_contents",
                         "truth": q["contents"], "answer": a["rooms"]["contents"]})  # fmt: skip
    return rows


def _segmentation(ctx: Any, tour_id: str, house: Any) -> dict:
    from service.answers import room_map
    from sim.question_kinds import room_map as true_room_map
    from sim.question_kinds import room_scores

    state = ctx.memories.snapshot(tour_id).state
    rm = room_map(ctx, state)
    try:
        seg = room_scores(rm.labels, {r.label: r.type for r in rm.rooms},
                          true_room_map(house, state.geom),
                          {r.index + 1: r.type.value for r in house.rooms},
                          state.observed_map().cpu().numpy(), MIN_ROOM_M2,
                          state.geom.cell_m)  # fmt: skip
    except ValueError as exc:  # no room observed enough to score
        seg = {"n": 0, "why": str(exc)}
    seg["predicted"] = [{"name": r.name, "area_m2": r.area_m2, "contents": list(r.contents)}
                        for r in rm.rooms]  # fmt: skip
    return seg


def _contents_scores(rows: list[dict]) -> dict:
    tp = sum(len(set(r["answer"]) & set(r["truth"])) for r in rows)
    named = sum(len(r["answer"]) for r in rows)
    true = sum(len(r["truth"]) for r in rows)
    found = sum(bool(r["answer"]) for r in rows) / len(rows) if rows else None
    return {"precision": tp / named if named else None, "recall": tp / true if true else None,
            "n": len(rows), "room_found": found}  # fmt: skip


def _scores(rows: list[dict], segs: dict[str, dict]) -> dict[str, Any]:
    from sim.question_kinds import count_scores, room_of_scores, when_scores

    of = lambda kind: [r for r in rows if r["kind"] == kind]  # noqa: E731
    out: dict[str, Any] = {}
    if count := of("count"):
        out["count"] = count_scores([r["answer"] for r in count], [r["truth"] for r in count])
    if when := of("when"):
        w = when_scores([r["answer"] for r in when], [r["truth"] for r in when], WHEN_WITHIN)
        out["when"] = {"answered": w["answered"], "within": w[f"within_{WHEN_WITHIN}"],
                       "mae": None if math.isnan(w["mae_steps"]) else w["mae_steps"],
                       "n": w["n"]}  # fmt: skip
    if room_of := of("room_of"):
        out["room_of"] = room_of_scores([r["answer"] for r in room_of],
                                        [r["truth"] for r in room_of])  # fmt: skip
        if plain := [r for r in room_of if not r["ambiguous"]]:
            out["room_of_unambiguous"] = room_of_scores([r["answer"] for r in plain],
                                                        [r["truth"] for r in plain])  # fmt: skip
    if contents := of("room_contents"):
        out["room_contents"] = _contents_scores(contents)
    scored = [s for s in segs.values() if s.get("n")]
    if scored:
        n = sum(s["n"] for s in scored)
        out["rooms"] = {"mean_iou": sum(s["mean_iou"] * s["n"] for s in scored) / n,
                        "type_accuracy": sum(s["type_accuracy"] * s["n"] for s in scored)
                        / n, "n": n}  # fmt: skip
    return out


def evaluate_kinds(
    tours: Sequence[str | Path],
    weights: str | Path,
    house_config: Any = None,
    say: Callable[[str], None] | None = None,
    settings: Any = None,
) -> dict[str, Any]:
    """Counting, when- and room answers on the tour files (module doc); ``settings``: the
    service's `Settings` to start from (default: the weights' own; the data folder is always a
    temporary one). Returns ``{"tours",
    "weights", "scores": {kind: figures}, "rooms": {tour: segmentation}, "rows": [{"tour",
    "question", "kind", "truth", "answer", ...}], "wall_s"}``."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings
    from storage.tourfile import read_frames, read_ground_truth

    t0 = time.perf_counter()
    rows: list[dict] = []
    segs: dict[str, dict] = {}
    for k, tour in enumerate(Path(t) for t in tours):
        gt = read_ground_truth(tour)
        if gt is None:
            raise ValueError(f"{tour} has no ground truth (not a simulator tour)")
        house = _house(gt, house_config)
        frames = [(f.depth_m, f.intr, f.c2w) for f in read_frames(tour)]
        if say:
            say(f"kinds: {tour.name} ({k + 1}/{len(tours)})")
        with tempfile.TemporaryDirectory(prefix="emqa-kinds-") as tmp:
            data = Path(tmp) / "data"
            run = (Settings(data_dir=data, weights_dir=Path(weights)) if settings is None
                   else settings.model_copy(update={"data_dir": data}))  # fmt: skip
            with TestClient(create_app(run)) as c:
                r = c.post("/tours", content=tour.read_bytes(),
                           headers={"content-type": "application/octet-stream"})  # fmt: skip
                if r.status_code not in (200, 201, 202):
                    raise RuntimeError(f"{tour}: upload answered HTTP {r.status_code} {r.text}")
                tour_id = r.json()["id"]
                while (status := c.get(f"/tours/{tour_id}").json()["status"]) not in (
                    "ready", "failed", "empty"):  # fmt: skip
                    time.sleep(0.2)
                if status != "ready":
                    raise RuntimeError(f"{tour}: the service's tour is {status}")
                rows += _tour_rows(tour, _Asker(c, tour_id), gt, frames, house)
                segs[tour.name] = _segmentation(c.app.state.ctx, tour_id, house)
    return {"tours": [Path(t).name for t in tours], "weights": str(weights),
            "scores": _scores(rows, segs), "rooms": segs, "rows": rows,
            "wall_s": round(time.perf_counter() - t0, 1)}  # fmt: skip


def format_kinds(result: dict[str, Any]) -> str:
    """The scores of `evaluate_kinds` as text (percent where a share)."""
    s = result["scores"]
    pct = lambda v: "-" if v is None else f"{100 * v:.1f}%"  # noqa: E731
    lines = [f"{len(result['tours'])} tours"]
    if "count" in s:
        c = s["count"]
        lines.append(f"count          exact {pct(c['exact'])}, mean absolute error "
                     f"{c['mae']:.2f} ({c['n']} questions)")  # fmt: skip
    if "when" in s:
        w = s["when"]
        mae = "-" if w["mae"] is None else f"{w['mae']:.1f}"
        lines.append(f"when           within {WHEN_WITHIN} frames {pct(w['within'])}, mean "
                     f"absolute error {mae} frames, answered {pct(w['answered'])} "
                     f"({w['n']} questions)")  # fmt: skip
    for key, label in (("room_of", "room of"), ("room_of_unambiguous", "  unambiguous")):
        if key in s:
            r = s[key]
            lines.append(f"{label:<15}right {pct(r['accuracy'])}, answered "
                         f"{pct(r['answered'])} ({r['n']} questions)")  # fmt: skip
    if "room_contents" in s:
        r = s["room_contents"]
        lines.append(f"room contents  precision {pct(r['precision'])}, recall "
                     f"{pct(r['recall'])} ({r['n']} questions)")  # fmt: skip
    if "rooms" in s:
        r = s["rooms"]
        lines.append(f"rooms          mean IoU {pct(r['mean_iou'])}, type right "
                     f"{pct(r['type_accuracy'])} ({r['n']} rooms)")  # fmt: skip
    return "\n".join(lines)
