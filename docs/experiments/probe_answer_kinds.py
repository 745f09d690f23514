"""Counting and when-answers of `POST /tours/{id}/ask` against `sim.question_kinds`.

    python3 docs/experiments/probe_answer_kinds.py WEIGHTS OUT.json TOUR.mcap [TOUR.mcap ...]

``answer_kinds_test1000.json``: ``emqa sim tour --seed 1000 --split test --max-frames 300 --out
test1000.mcap``, then ``probe_answer_kinds.py weights answer_kinds_test1000.json test1000.mcap``
(the shipped 12-category weights; one held-out house, so a small sample).

Each tour (a simulator tour file with its ground truth, e.g. ``emqa sim tour --split test``) is
uploaded to the service in-process (`TestClient`, storage in a temporary folder, the weights'
calibrated threshold), and every counting and when-question of its ground truth
(`sim.question_kinds.kind_questions` on the frames' own depth) is asked as the question engine
words it. Prints each question with the truth and the answer, and the scores
(`count_scores`: exact share and mean absolute error; `when_scores`: mean absolute frame error
over the answered questions, the share within 10 frames, the share answered); writes the rows
and the scores to OUT.json.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from sim.question_kinds import count_scores, kind_questions, observed_steps, when_scores
from storage.tourfile import read_frames, read_ground_truth


def _ready(client: TestClient, tour_id: str) -> None:
    while client.get(f"/tours/{tour_id}").json()["status"] not in ("ready", "failed", "empty"):
        time.sleep(0.5)


def main(weights: Path, out: Path, tours: list[Path]) -> None:
    rows: list[dict] = []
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
    count = [r for r in rows if r["kind"] == "count"]
    when = [r for r in rows if r["kind"] == "when"]
    scores = {
        "count": count_scores([r["answer"] for r in count], [r["truth"] for r in count]),
        "when": when_scores([r["answer"] for r in when], [r["truth"] for r in when], within=10),
    }
    print(json.dumps(scores))
    out.write_text(json.dumps({"tours": [t.name for t in tours], "scores": scores,
                               "rows": rows}, indent=1) + "\n")  # fmt: skip


if __name__ == "__main__":
    if len(sys.argv) < 4:
        raise SystemExit(__doc__)
    main(Path(sys.argv[1]), Path(sys.argv[2]), [Path(p) for p in sys.argv[3:]])
