"""What answers built from top-down semantics could reach at best: the ceilings of Table 1.

Each ceiling answers a question with the cells of the asked category on some map built from the
*ground truth*, so that it measures what is lost before any learnt model errs:

- ``gt-category``: the ground-truth top-down semantic map (spatial questions score about 1; a
  first/last question is scored against one instance, so any category-only answer is capped by
  the instance's share of its category's cells);
- ``projected-latest@S``: every frame's ground-truth pixel classes (from its instance image)
  projected as the memory projects features, at 1/S of the frame's resolution, the latest frame
  winning each cell (`EgoSemSegMap`): what perfect egocentric perception would give with our
  projection;
- ``projected-highest@S``: the same, the highest point seen in a cell winning across frames
  (the height gate's idea, `PipelineConfig.height_gate_m`).

`emqa ceilings` prints them by question type (docs/models.md, "What limits the answers").
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from lab.data import class_lut
from lab.metrics import mask_scores
from models.projection import project
from storage.conventions import category_id
from storage.tourfile import read_frames, read_ground_truth

__all__ = ["format_ceilings", "summarise", "tour_ceilings"]

HIGHEST_TOLERANCE_M = 0.03  # a point this close below a cell's highest still relabels it


def tour_ceilings(
    path: str | Path, strides: Sequence[int] = (1, 2), batch: int = 16
) -> dict[str, dict[str, list[float]]]:
    """{ceiling: {question type: [IoU per question]}} for one tour file with ground truth."""
    gt = read_ground_truth(path)
    if gt is None or gt.observed_map is None:
        raise ValueError(f"{path} holds no ground truth (emqa.map and gt/observed_map)")
    geom, observed = gt.geom, gt.observed_map.astype(bool)
    n = geom.rows * geom.cols
    lut = class_lut(gt.instances)
    latest = {s: torch.zeros(n, dtype=torch.int64) for s in strides}
    highest = {s: torch.zeros(n, dtype=torch.int64) for s in strides}
    top = {s: torch.full((n,), -np.inf, dtype=torch.float64) for s in strides}

    def add(frames: list) -> None:
        labels = torch.from_numpy(np.stack([lut[f.instances.astype(np.int64)] for f in frames]))
        depth = torch.from_numpy(np.stack([f.depth_m for f in frames]))[:, None]
        c2w = torch.from_numpy(np.stack([f.c2w for f in frames]))
        for s in strides:
            lab = labels[:, None, ::s, ::s].to(torch.float64)  # nearest: a label is a label
            proj = project(lab, depth, frames[0].intr, c2w, geom)
            bounds = proj.frame_bounds().tolist()
            for i in range(proj.n_frames):
                lo, hi = bounds[i], bounds[i + 1]
                cell, lab_i, h = proj.cell[lo:hi], proj.feats[lo:hi, 0].long(), proj.height_m[lo:hi]
                latest[s][cell] = lab_i
                up = h >= top[s][cell] - HIGHEST_TOLERANCE_M
                top[s][cell[up]] = torch.maximum(h[up], top[s][cell[up]])
                highest[s][cell[up]] = lab_i[up]

    pending: list = []
    for frame in read_frames(path):
        if frame.instances is None:
            raise ValueError(f"{path}: frame {frame.index} has no instance image")
        pending.append(frame)
        if len(pending) == batch:
            add(pending)
            pending = []
    if pending:
        add(pending)
    maps = {"gt-category": torch.from_numpy(gt.semantic_map.astype(np.int64).reshape(-1))}
    for s in strides:
        maps[f"projected-latest@{s}"] = latest[s]
        maps[f"projected-highest@{s}"] = highest[s]
    out: dict[str, dict[str, list[float]]] = {k: {} for k in maps}
    for q in gt.questions:
        truth = np.isin(gt.instance_map, q["answer_instances"]) & observed
        c = category_id(q["category"])
        for name, labels in maps.items():
            pred = (labels == c).reshape(geom.rows, geom.cols).numpy() & observed
            out[name].setdefault(q["type"], []).append(mask_scores(pred, truth, observed).iou)
    return out


def summarise(per_tour: Sequence[dict[str, dict[str, list[float]]]]) -> dict[str, dict]:
    """Mean IoU per ceiling, overall and by question type, over every tour's questions."""
    out: dict[str, dict] = {}
    for name in per_tour[0] if per_tour else []:
        by_type: dict[str, list[float]] = {}
        for t in per_tour:
            for kind, v in t[name].items():
                by_type.setdefault(kind, []).extend(v)
        every = [x for v in by_type.values() for x in v]
        out[name] = {
            "iou": float(np.mean(every)) if every else 0.0,
            "questions": len(every),
            "by_type": {k: float(np.mean(v)) for k, v in sorted(by_type.items())},
        }
    return out


def format_ceilings(summary: dict[str, dict]) -> str:
    kinds = ("spatial", "first", "last")
    lines = [f"{'ceiling':<22} {'iou':>6} " + " ".join(f"{k:>7}" for k in kinds)]
    for name, r in summary.items():
        cells = " ".join(f"{100 * r['by_type'].get(k, float('nan')):7.2f}" for k in kinds)
        lines.append(f"{name:<22} {100 * r['iou']:6.2f} {cells}")
    return "\n".join(lines)
