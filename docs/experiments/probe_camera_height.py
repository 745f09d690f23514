"""Ours+temporal's top-down IoU on one generated val house toured at several camera heights,
with the encoder's height channel above the frame's own camera (as trained) and above a
virtual camera 1.5 m over the floor (`PipelineConfig.encoder_camera_height_m`).

    PYTHONPATH=. python3 docs/experiments/probe_camera_height.py --heights 1.5,1.0,0.5 \
        --seed 502 --max-frames 400 --json docs/experiments/camera_height_val502.json

About ten CPU minutes a height on 2 cores. Val houses only: this probe chooses a design.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
from pathlib import Path

import lab._evalmodels as evalmodels
from lab.evaluate import evaluate, tour_files
from lab.ingest import EvalConfig
from models.pipeline import PipelineConfig
from sim.tour import CameraConfig, TourConfig
from sim.world import WorldConfig


def _score(weights: Path, tours: list[Path], virtual: float | None) -> dict:
    load = evalmodels.config_from_dict

    def with_height(cls, d):  # the weights' pipeline.json with the one field set
        cfg = load(cls, d)
        if cls is PipelineConfig:
            cfg = dataclasses.replace(cfg, encoder_camera_height_m=virtual)
        return cfg

    evalmodels.config_from_dict = with_height
    try:
        r = evaluate(tours, weights, methods=["Ours+temporal"], config=EvalConfig())
    finally:
        evalmodels.config_from_dict = load
    m = r["methods"]["Ours+temporal"]["topdown"]
    return {"iou": round(m["iou"], 4), "questions": r["questions"]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--heights", default="1.5,1.0,0.5")
    ap.add_argument("--seed", type=int, default=502)
    ap.add_argument("--max-frames", type=int, default=400)
    ap.add_argument("--weights", default="weights")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    out: dict[str, dict] = {}
    with tempfile.TemporaryDirectory() as cache:
        for h in (float(v) for v in args.heights.split(",")):
            cam = CameraConfig(height_m=(h, h))
            world = WorldConfig(tour=TourConfig(camera=cam))
            tours = tour_files("val", 1, args.seed, Path(cache), args.max_frames, world=world)
            out[str(h)] = {"own camera": _score(Path(args.weights), tours, None),
                           "virtual 1.5 m": _score(Path(args.weights), tours, 1.5)}  # fmt: skip
            print(h, out[str(h)], flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
