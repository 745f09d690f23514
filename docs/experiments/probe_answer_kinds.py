"""Counting, when- and room answers of `POST /tours/{id}/ask` against `sim.question_kinds`.

    python3 docs/experiments/probe_answer_kinds.py WEIGHTS OUT.json TOUR.mcap [TOUR.mcap ...]

``answer_kinds_test1000.json``: ``emqa sim tour --seed 1000 --split test --max-frames 300 --out
test1000.mcap``, then ``probe_answer_kinds.py weights answer_kinds_test1000.json test1000.mcap``
(the shipped 12-category weights; one held-out house, so a small sample).
``answer_kinds_test1000_1001.json``: the same with test house 1001 too (``emqa sim tour --seed
1001 --split test --max-frames 300``), both tours on the command line.

Each tour (a simulator tour file with its ground truth, e.g. ``emqa sim tour --split test``) is
uploaded to the service in-process (`TestClient`, storage in a temporary folder, the weights'
calibrated threshold), and every counting and when-question of its ground truth
(`sim.question_kinds.kind_questions` on the frames' own depth) is asked as the question engine
words it. Prints each question with the truth and the answer, and the scores
(`count_scores`: exact share and mean absolute error; `when_scores`: mean absolute frame error
over the answered questions, the share within 10 frames, the share answered); writes the rows
and the scores to OUT.json.

Rooms: the house plan is the generator's for the tour's seed (`sim.house.generate_house` with
the default `HouseConfig`, checked against the placements' rooms). Every room_of and
room_contents question (`room_questions`) is asked; ``room_of`` scores the first room named
(`room_of_scores`, all questions and the unambiguous ones), ``room_contents`` the categories
named against those seen in rooms of that type (precision and recall over all questions);
``rooms`` the memory's segmentation (`service.answers.room_map`, read in-process) against the
plan's rooms over the cells the memory observed (`room_scores`, rooms with >= 2 m² observed).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient

from service.answers import room_map
from service.app import create_app
from service.settings import Settings
from sim.house import generate_house
from sim.question_kinds import (
    count_scores,
    kind_questions,
    observed_steps,
    room_of_scores,
    room_questions,
    room_scores,
    when_scores,
)
from sim.question_kinds import room_map as true_room_map
from sim.questions import seen_steps
from storage.tourfile import read_frames, read_ground_truth

MIN_ROOM_M2 = 2.0  # rooms with less observed are not scored


def _ready(client: TestClient, tour_id: str) -> None:
    while client.get(f"/tours/{tour_id}").json()["status"] not in ("ready", "failed", "empty"):
        time.sleep(0.5)


def _house(gt):
    """The tour's house plan, checked: every placement's position lies in its room."""
    house = generate_house(int(gt.tour_meta["seed"]))
    for iid, inst in gt.instances.items():
        r = house.rooms[inst["room"]].rect
        x, y = inst["position_m"][:2]
        if not (r.x0 - 0.05 <= x <= r.x1 + 0.05 and r.y0 - 0.05 <= y <= r.y1 + 0.05):
            raise SystemExit(f"instance {iid} is not in room {inst['room']}: not the default "
                             "house config")  # fmt: skip
    return house


def _rooms(c, tour, gt, frames, tour_id) -> tuple[list[dict], dict]:
    house = _house(gt)
    cats = {i: v["category"] for i, v in gt.instances.items()}
    seen = seen_steps(observed_steps(frames, gt.geom), gt.instance_map)
    seen = {i: s for i, s in seen.items() if i in cats}
    rooms_of = {i: v["room"] for i, v in gt.instances.items()}
    rows = []
    for q in room_questions(seen, cats, rooms_of, house):
        r = c.post(f"/tours/{tour_id}/ask", json={"question": q["question"]})
        if r.status_code != 200:
            raise SystemExit(f"{q['question']!r}: {r.status_code} {r.text}")
        a = r.json()
        got = a["rooms"]["rooms"]
        if q["kind"] == "room_of":
            ans = got[0]["type"] if got else None
            rows.append({"tour": tour.name, "question": q["question"], "kind": "room_of",
                         "truth": q["room_types"], "ambiguous": q["ambiguous"], "answer": ans,
                         "rooms": [r["name"] for r in got]})  # fmt: skip
            want = q["room_types"]
        else:
            ans = a["rooms"]["contents"]
            rows.append({"tour": tour.name, "question": q["question"], "kind": "room_contents",
                         "truth": q["contents"], "answer": ans})  # fmt: skip
            want = q["contents"]
        print(f"{tour.name}  {q['question']:<45} truth {want}  answer {ans}")
    ctx = c.app.state.ctx
    state = ctx.memories.snapshot(tour_id).state
    rm = room_map(ctx, state)
    truth = true_room_map(house, state.geom)
    seg = room_scores(rm.labels, {r.label: r.type for r in rm.rooms}, truth,
                      {r.index + 1: r.type.value for r in house.rooms},
                      state.observed_map().cpu().numpy(), MIN_ROOM_M2, state.geom.cell_m)
    seg["predicted"] = [{"name": r.name, "area_m2": r.area_m2, "contents": list(r.contents)}
                        for r in rm.rooms]  # fmt: skip
    print(tour.name, json.dumps(seg))
    return rows, seg


def _contents_scores(rows: list[dict]) -> dict:
    tp = sum(len(set(r["answer"]) & set(r["truth"])) for r in rows)
    named = sum(len(r["answer"]) for r in rows)
    true = sum(len(r["truth"]) for r in rows)
    return {"precision": tp / named if named else float("nan"),
            "recall": tp / true if true else float("nan"), "n": len(rows),
            "room_found": sum(bool(r["answer"]) for r in rows) / len(rows) if rows else 0.0}


def main(weights: Path, out: Path, tours: list[Path]) -> None:
    rows: list[dict] = []
    segs: dict[str, dict] = {}
    for tour in tours:
        gt = read_ground_truth(tour)
        if gt is None:
            raise SystemExit(f"{tour} has no ground truth")
        frames = [(f.depth_m, f.intr, f.c2w) for f in read_frames(tour)]
        cats = {i: v["category"] for i, v in gt.instances.items()}
        questions = kind_questions(observed_steps(frames, gt.geom), gt.instance_map, cats)
        with tempfile.TemporaryDirectory() as tmp:
            settings = Settings(data_dir=Path(tmp) / "data", weights_dir=weights)
            with TestClient(create_app(settings)) as c:
                r = c.post("/tours", content=tour.read_bytes(),
                           headers={"content-type": "application/octet-stream"})  # fmt: skip
                tour_id = r.json()["id"]
                _ready(c, tour_id)
                for q in questions:
                    a = c.post(f"/tours/{tour_id}/ask", json={"question": q["question"]}).json()
                    if q["kind"] == "count":
                        got, want = a["count"]["count"], q["count"]
                    else:
                        ans = a["when"]["answer"]
                        got, want = (None if ans is None else ans["index"]), q["step"]
                    rows.append({"tour": tour.name, "question": q["question"], "kind": q["kind"],
                                 "truth": want, "answer": got})  # fmt: skip
                    print(f"{tour.name}  {q['question']:<45} truth {want!s:>4}  answer {got}")
                more, segs[tour.name] = _rooms(c, tour, gt, frames, tour_id)
                rows += more
    count = [r for r in rows if r["kind"] == "count"]
    when = [r for r in rows if r["kind"] == "when"]
    scores = {
        "count": count_scores([r["answer"] for r in count], [r["truth"] for r in count]),
        "when": when_scores([r["answer"] for r in when], [r["truth"] for r in when], within=10),
    }
    room_of = [r for r in rows if r["kind"] == "room_of"]
    if room_of:
        plain = [r for r in room_of if not r["ambiguous"]]
        scores["room_of"] = room_of_scores([r["answer"] for r in room_of],
                                           [r["truth"] for r in room_of])  # fmt: skip
        if plain:
            scores["room_of_unambiguous"] = room_of_scores([r["answer"] for r in plain],
                                                           [r["truth"] for r in plain])  # fmt: skip
        scores["room_contents"] = _contents_scores([r for r in rows
                                                    if r["kind"] == "room_contents"])  # fmt: skip
        scores["rooms"] = {k: {m: v[m] for m in ("mean_iou", "matched", "type_accuracy", "n")}
                           for k, v in segs.items()}  # fmt: skip
    print(json.dumps(scores))
    out.write_text(json.dumps({"tours": [t.name for t in tours], "scores": scores,
                               "rooms": segs, "rows": rows}, indent=1) + "\n")  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) < 4:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), [Path(p) for p in sys.argv[3:]])
