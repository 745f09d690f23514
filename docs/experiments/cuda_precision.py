"""The fast path's precision on a device against the fp32 reference: do the answers hold?

    python3 docs/experiments/cuda_precision.py [--device cuda] [--frames 200] [--house 3]

Renders one held-out tour (house ``--house`` of the test split, its first ``--frames`` frames),
builds its memory with the shipped weights on the CPU reference path (fp32, frame by frame: the
answers every other figure is compared with) and with the fast path on ``--device`` at each
`CudaPrecision` (bf16, fp16, fp32; on the CPU: its own `native_bf16` choice), and for every
category's "where / first / last" question gives the IoU of each answer mask with the
reference's at the shipped threshold, the largest probability difference, the share of the
memory's features that differ (on the int8 grid, any difference is at least 1/127), and the
ingest and ask times. Prints JSON; on a machine without CUDA, ``--device cuda`` exits 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from models.device import describe_device, resolve_device
from models.pipeline import CudaPrecision, Pipeline
from service.engine import _frames
from sim.world import WorldConfig, write_tour
from storage.tourfile import read_frames

FORMS = ("where did you see the {}?", "where did you first see the {}?",
         "where did you last see the {}?")  # fmt: skip


def _sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def _build(pipe: Pipeline, frames: list, batch: int) -> tuple[object, float]:
    state = pipe.new_state()
    t0 = time.perf_counter()
    for lo in range(0, len(frames), batch):
        pipe.update_memory(state, _frames(frames[lo : lo + batch]))
    _sync(pipe.device)
    return pipe.memory_on(state, "cpu"), (time.perf_counter() - t0) / len(frames)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--house", type=int, default=3)
    args = ap.parse_args()
    try:
        dev = resolve_device(args.device)
    except ValueError as e:
        sys.stderr.write(f"cuda_precision: {e}\n")
        return 2
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tour.mcap"
        write_tour(args.house, path, "test", WorldConfig(), max_frames=args.frames)
        frames = list(read_frames(path))
    ref = Pipeline.from_dir("weights").set_fast(False)
    qs = [f.format(c) for c in ref.categories for f in FORMS]
    thr = ref.cfg.answer_threshold
    ref_state, ref_s = _build(ref, frames, 1)
    want = ref.answer_many(ref_state, qs).numpy()
    out: dict = {"device": describe_device(dev), "torch": torch.__version__,
                 "frames": len(frames), "questions": len(qs), "threshold": thr,
                 "reference_cpu_ms_per_frame": round(1000 * ref_s, 1), "fast": {}}  # fmt: skip
    precisions = list(CudaPrecision) if dev.type == "cuda" else [CudaPrecision.FP32]
    for prec in precisions:
        pipe = Pipeline.from_dir("weights", device=dev, cuda_precision=prec)
        state, ingest_s = _build(pipe, frames, 16)
        if state.geom != ref_state.geom:
            out["fast"][prec.value] = {"geometry": "differs from the reference's"}
            continue
        pipe.answer_many(state, qs[:1])  # the shared encoding, once
        t0 = time.perf_counter()
        got = pipe.answer_many(state, qs).numpy()
        ask_ms = 1000 * (time.perf_counter() - t0) / len(qs)
        ious = []
        for a, b in zip(want, got, strict=True):
            ma, mb = a >= thr, b >= thr
            union = (ma | mb).sum()
            if union:
                ious.append(float((ma & mb).sum() / union))
        feat_diff = (state.features != ref_state.features).any(1)[state.observed]
        out["fast"][prec.value] = {
            "autocast": str(pipe.autocast_dtype).removeprefix("torch."),
            "mask_iou_mean": round(float(np.mean(ious)), 4) if ious else None,
            "mask_iou_min": round(float(np.min(ious)), 4) if ious else None,
            "max_abs_prob_diff": round(float(np.abs(want - got).max()), 4),
            "cells_with_other_features": round(float(feat_diff.float().mean()), 4),
            "ingest_ms_per_frame": round(1000 * ingest_s, 2),
            "ask_ms_per_question": round(ask_ms, 2),
        }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
