"""End to end: the real `emqa serve` (uvicorn) on a free port, driven with httpx: a generated
tour streamed in parts, its ground-truth questions asked, the server restarted, same answers."""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import httpx
import pytest

from service._local_server import local_server
from service.settings import DEFAULT_WEIGHTS_DIR
from storage.tourfile import read_ground_truth
from tests.service._helpers import MCAP

ROOT = Path(__file__).resolve().parents[2]
# With the shipped weights the answers must reach this mean top-down IoU on the ground-truth
# questions of a held-out 200-frame tour (test split, seed 1001) served over HTTP; the shipped
# weights measured 0.311 over its 17 questions (one tour: a small sample, so a wide margin).
MIN_MEAN_IOU = 0.28


@contextmanager
def serve(
    data_dir: Path, weights_dir: Path, threshold: float | None = 1e-4
) -> Iterator[httpx.Client]:
    """`emqa serve` in a subprocess; yields a client once /health answers. Without weights
    the tiny untrained models answer; the low threshold keeps the masks non-empty (None: the
    threshold calibrated with the weights)."""
    args = ["--data-dir", str(data_dir), "--weights-dir", str(weights_dir),
            "--allow-untrained", "--random-init-preset", "tiny"]  # fmt: skip
    if threshold is not None:
        args += ["--answer-threshold", str(threshold)]
    data_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with local_server(args, data_dir.parent / f"{data_dir.name}-server.log", 60.0, ROOT,
                      env) as client:  # fmt: skip
        yield client


def _wait_ready(client: httpx.Client, tour_id: str) -> dict:
    deadline = time.monotonic() + 120
    while True:
        body = client.get(f"/tours/{tour_id}").json()
        if body["status"] != "ingesting" or time.monotonic() > deadline:
            return body
        time.sleep(0.1)


def _some_of_each_type(questions: list[dict], n: int) -> list[dict]:
    """The first ``n`` ground-truth questions of each type (spatial, first, last)."""
    out: list[dict] = []
    for kind in ("spatial", "first", "last"):
        out += [q for q in questions if q["type"] == kind][:n]
    return out


@pytest.mark.slow
def test_a_tour_in_parts_answers_the_same_after_a_restart(tmp_path, tour):
    """test that a tour streamed in parts to the real server answers its ground-truth
    questions, and answers them identically after a restart without re-ingesting."""
    gt = read_ground_truth(tour.whole)
    assert gt is not None and gt.questions
    asked = _some_of_each_type(gt.questions, 2)
    questions = [q["question"] for q in asked]
    data, weights = tmp_path / "data", tmp_path / "no-weights"
    with serve(data, weights) as client:
        tour_id = client.post("/tours", json={"name": "e2e"}).json()["id"]
        for k, part in enumerate(tour.parts, start=1):
            with open(part, "rb") as f:  # streamed from the file
                r = client.post(f"/tours/{tour_id}/frames", params={"part": k}, content=f,
                                headers=MCAP)  # fmt: skip
            assert r.status_code == 201, r.text
        assert _wait_ready(client, tour_id)["frames_in_memory"] == 48
        first = [client.post(f"/tours/{tour_id}/ask", json={"question": q}).json()
                 for q in questions]  # fmt: skip
        assert all(a["parsed"]["category"] == q["category"] and a["parsed"]["type"] == q["type"]
                   for a, q in zip(first, asked, strict=True))  # fmt: skip
    with serve(data, weights) as client:
        body = client.get(f"/tours/{tour_id}").json()
        assert body["status"] == "ready" and body["ingest"]["running"] is False
        again = [client.post(f"/tours/{tour_id}/ask", json={"question": q}).json()
                 for q in questions]  # fmt: skip
        assert client.get(f"/tours/{tour_id}/tour.mcap").status_code == 200
    for a, b in zip(first, again, strict=True):
        assert (a["topdown"], a["instances"]) == (b["topdown"], b["instances"])
    if (DEFAULT_WEIGHTS_DIR / "pipeline.json").is_file():
        _check_iou_with_shipped_weights(tmp_path)


def _check_iou_with_shipped_weights(tmp_path: Path) -> None:
    """With the repository's trained weights, at their calibrated threshold: the mean IoU of
    the top-down answers on a held-out 320x240 tour (the weights' frame size)."""
    from sim.world import WorldConfig, write_tour

    whole = tmp_path / "heldout.mcap"
    write_tour(1001, whole, "test", WorldConfig(), max_frames=200)
    gt = read_ground_truth(whole)
    assert gt is not None and gt.questions
    import base64

    import cv2
    import numpy as np

    from storage.conventions import MapGeometry
    from tests.service._tours import iou_on_grid

    port_data = tmp_path / "trained"
    with serve(port_data, DEFAULT_WEIGHTS_DIR, threshold=None) as client:
        tour_id = client.post("/tours", content=whole.read_bytes(), headers=MCAP).json()["id"]
        _wait_ready(client, tour_id)
        ious = []
        for q in gt.questions:
            td = client.post(f"/tours/{tour_id}/ask", json={"question": q["question"]}).json()
            td = td["topdown"]
            png = base64.b64decode(td["png_base64"])
            pred = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED) > 0
            geom = MapGeometry(*td["origin_m"], td["cell_m"], td["rows"], td["cols"])
            truth = np.isin(gt.instance_map, q["answer_instances"]) & gt.observed_map
            ious.append(iou_on_grid(pred, geom, truth, gt.geom))
    print(f"mean top-down IoU with the shipped weights: {np.mean(ious):.4f} over {len(ious)}")
    assert float(np.mean(ious)) >= MIN_MEAN_IOU, ious
