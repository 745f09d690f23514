"""emqa eval kinds (`lab.kinds`): counting, when- and room answers scored through the service
(tiny untrained models on the service tests' tiny tour)."""

from __future__ import annotations

import json
import subprocess
import sys

from lab.kinds import evaluate_kinds, format_kinds
from sim.question_kinds import kind_questions, observed_steps
from storage.tourfile import read_frames, read_ground_truth
from tests.service._helpers import make_settings
from tests.service._tours import SMALL


def test_every_kind_is_asked_and_scored_against_the_question_engine(tmp_path, tour) -> None:
    """test that every counting and when-question of the tour's ground truth is asked with its
    truth, room questions too, and that the scores are shares in [0, 1] over those rows."""
    result = evaluate_kinds([tour.whole], None, SMALL.house,
                            settings=make_settings(tmp_path / "data"))  # fmt: skip
    json.dumps(result, allow_nan=False)
    gt = read_ground_truth(tour.whole)
    frames = [(f.depth_m, f.intr, f.c2w) for f in read_frames(tour.whole)]
    cats = {i: v["category"] for i, v in gt.instances.items()}
    want = kind_questions(observed_steps(frames, gt.geom), gt.instance_map, cats)
    rows = [r for r in result["rows"] if r["kind"] in ("count", "when")]
    assert [(r["question"], r["truth"]) for r in rows] == [
        (q["question"], q["count"] if q["kind"] == "count" else q["step"]) for q in want
    ]
    s = result["scores"]
    assert s["count"]["n"] == sum(r["kind"] == "count" for r in rows) > 0
    assert 0.0 <= s["count"]["exact"] <= 1.0 and s["count"]["mae"] >= 0.0
    assert s["count"]["exact"] == sum(r["answer"] == r["truth"] for r in rows
                                      if r["kind"] == "count") / s["count"]["n"]  # fmt: skip
    assert 0.0 <= s["when"]["within"] <= s["when"]["answered"] <= 1.0
    assert s["room_of"]["n"] == sum(r["kind"] == "room_of" for r in result["rows"]) > 0
    assert "count          exact" in format_kinds(result)


def test_the_command_refuses_what_it_cannot_score(tmp_path) -> None:
    """test that emqa eval kinds exits 2 with a sentence for no houses and for a missing
    weights folder."""

    def emqa(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "service.cli", "eval", "kinds", *args],
                              capture_output=True, text=True)  # fmt: skip

    r = emqa("--houses", "0")
    assert r.returncode == 2 and "--houses must be at least 1" in r.stderr
    r = emqa("--houses", "1", "--weights-dir", str(tmp_path / "none"))
    assert r.returncode == 2 and "is not a folder" in r.stderr
