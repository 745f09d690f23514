"""The working resolution at 640x480: ingest speed with and without it, and the answers of one
tour rendered at 640x480 against the same tour at 320x240.

    python3 docs/experiments/working_resolution.py [--frames 48] [--http]

Renders house 3's test tour (its first ``--frames`` frames) at both sizes, builds the memory
of each with the shipped weights in process (640x480 at the sensor's resolution, and read at
the 320-pixel working width), times the stages, and compares every "where did you see the X?"
answer of the 640x480 tour (working width) with the 320x240 tour's: the IoU of their masks at
the shipped threshold and the largest probability difference. ``--http``: also the ingest over
HTTP of the 640x480 tour (`service.bench.ingest_http`, the shipped settings). Prints JSON.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from models.pipeline import Pipeline
from service.bench import ingest_http
from service.engine import _frames
from sim.world import WorldConfig, write_tour
from storage.tourfile import read_frames


def _ingest(pipe: Pipeline, frames: list) -> tuple[object, float]:
    state = pipe.new_state()
    t0 = time.perf_counter()
    for lo in range(0, len(frames), 16):
        pipe.update_memory(state, _frames(frames[lo : lo + 16]))
    return state, (time.perf_counter() - t0) / len(frames)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=48)
    ap.add_argument("--http", action="store_true")
    args = ap.parse_args()
    shipped = Pipeline.from_dir("weights")
    native = Pipeline(shipped.encoder, shipped.memory_model, shipped.lingunet,
                      shipped.question_encoder,
                      dataclasses.replace(shipped.cfg, working_width=None))  # fmt: skip
    out: dict = {"frames": args.frames, "torch_threads": torch.get_num_threads()}
    with tempfile.TemporaryDirectory() as tmp:
        tours = {}
        for w, h in ((320, 240), (640, 480)):
            path = Path(tmp) / f"tour{w}.mcap"
            write_tour(3, path, "test", WorldConfig(width=w, height=h), max_frames=args.frames)
            t0 = time.perf_counter()
            tours[w] = list(read_frames(path))
            out[f"decode_ms_{w}x{h}"] = round(1000 * (time.perf_counter() - t0) / args.frames, 1)
        s320, t320 = _ingest(shipped, tours[320])
        s640, t640 = _ingest(shipped, tours[640])
        _, t640n = _ingest(native, tours[640])
        out["model_ms_per_frame"] = {
            "320x240": round(1000 * t320, 1),
            "640x480 at working width 320": round(1000 * t640, 1),
            "640x480 at 640 (no working width)": round(1000 * t640n, 1),
        }
        thr = shipped.cfg.answer_threshold
        qs = [f"where did you see the {c}?" for c in shipped.categories]
        a = shipped.answer_many(s320, qs).numpy()
        b = shipped.answer_many(s640, qs).numpy()
        same_grid = s320.geom == s640.geom
        out["same_map_geometry"] = same_grid
        rows = {}
        if same_grid:
            for q, pa, pb in zip(qs, a, b, strict=True):
                ma, mb = pa >= thr, pb >= thr
                union = int((ma | mb).sum())
                rows[q] = {"iou": round(float((ma & mb).sum() / union), 3) if union else None,
                           "cells_320": int(ma.sum()), "cells_640": int(mb.sum()),
                           "max_abs_diff": round(float(np.abs(pa - pb).max()), 3)}  # fmt: skip
            ious = [r["iou"] for r in rows.values() if r["iou"] is not None]
            out["mean_mask_iou_640_vs_320"] = round(float(np.mean(ious)), 3)
        out["answers"] = rows
        if args.http:
            work = Path(tmp) / "http"
            work.mkdir()
            out["http_640x480"] = ingest_http(tours[640], Path("weights"), 16, work)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
