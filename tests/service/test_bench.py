"""The benchmark's parts on tiny inputs: they run and report what they claim (no timing is
asserted: speed is for `emqa bench`, never for tests)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import torch

from models.pipeline import Pipeline
from service.bench import (
    bench_ask,
    ingest_in_process,
    ingest_reference,
    memory_size,
    synthetic_memory,
    write_plots,
)
from service.engine import _TINY_ENCODER, _TINY_LINGUNET_WIDTH, _TINY_MEMORY, _frames
from storage.tourfile import read_frames


def _pipe() -> Pipeline:
    return Pipeline.random_init(_TINY_ENCODER, _TINY_MEMORY, _TINY_LINGUNET_WIDTH, seed=0)


def test_synthetic_memory_is_on_the_int8_grid_and_answers() -> None:
    pipe = _pipe()
    state = synthetic_memory(pipe, 64)
    frac = float(state.observed.float().mean())
    assert 0.5 < frac < 0.7
    q = state.features * 127
    assert torch.equal(q, torch.round(q)) and (state.features[~state.observed] == 0).all()
    assert state.temporal.segments().any()
    probs = pipe.answer_many(state, ["where did you last see the sofa?"])
    assert probs.shape == (1, 64, 64) and (probs[0][~state.observed_map()] == 0).all()


@pytest.mark.slow
def test_ask_and_memory_figures(tmp_path) -> None:
    pipe = _pipe()
    out = bench_ask(pipe, (48, 64), reps=3)
    assert set(out) == {"48", "64"}
    for v in out.values():
        assert v["n"] == 3 and 0 < v["p50"] <= v["p99"] and v["cold_ms"] > 0
        assert v["batch8_speedup"] > 0
    state = synthetic_memory(pipe, 64)
    mem = memory_size(state, tmp_path, pipe.cfg.memory_quant)
    assert mem["observed_m2"] == round(float(state.observed.sum()) * 0.02**2, 1)
    assert 0 < mem["disk"] < mem["ram"]


@pytest.mark.slow
def test_ingest_stages_and_plots(tour, tmp_path) -> None:
    pipe = _pipe()
    frames = [f for p in tour.parts for f in read_frames(p)][:20]
    fast = ingest_in_process(pipe, frames, 0.001, part_frames=10, out_dir=tmp_path)
    assert set(fast["stages_ms"]) == {"decode", "prepare", "encoder", "projection",
                                      "memory_update", "temporal", "persist"}  # fmt: skip
    assert fast["curve"][-1][0] == 20 and fast["fps"] > 0
    assert fast["state"].n_frames == 20 and (tmp_path / "memory.safetensors").exists()
    assert [w["frames"] for w in fast["walks"]] == [20]
    twice = ingest_in_process(pipe, frames, 0.001, part_frames=10, out_dir=tmp_path, batch=8,
                              walks=2)  # fmt: skip
    assert twice["state"].n_frames == 40 and [w["frames"] for w in twice["walks"]] == [24, 40]
    # the same house walked again: a longer tour, a memory no bigger
    assert twice["walks"][0]["memory_mb"] == twice["walks"][1]["memory_mb"] > 0
    assert twice["walks"][1]["rss_mb"] > 0
    ref = ingest_reference(pipe, frames[:6], 0.001)
    assert ref["state"].n_frames == 6 and pipe.fast  # the fast path is back on
    result = {"curves": {"ingest_fast": fast["curve"], "ingest_reference": ref["curve"]},
              "ask_ms": {"48": {"p50": 3.0}, "64": {"p50": 5.0}},
              "reference": {"ask_ms": {"48": {"p50": 6.0}, "64": {"p50": 11.0}}}}  # fmt: skip
    for p in write_plots(json.loads(json.dumps(result)), tmp_path / "plots"):
        img = cv2.imread(str(p))
        assert img is not None and img.shape[0] > 100 and np.ptp(img) > 0


def test_the_in_process_ingest_reads_large_frames_at_the_working_width(
    tour, tmp_path, device: torch.device
) -> None:
    """test that the bench's in-process ingest, on the pipeline's device, reads frames wider
    than ``working_width`` as `Pipeline.update_memory` does: the same memory."""
    from dataclasses import replace

    pipe = _pipe()
    pipe = Pipeline(pipe.encoder, pipe.memory_model, pipe.lingunet, pipe.question_encoder,
                    replace(pipe.cfg, working_width=80), device=device)  # fmt: skip
    frames = [f for p in tour.parts for f in read_frames(p)][:12]
    assert frames[0].intr.width == 160
    got = ingest_in_process(pipe, frames, 0.001, part_frames=6, out_dir=tmp_path)["state"]
    assert got.features.device.type == device.type
    want = pipe.update_memory(pipe.new_state(), _frames(frames))
    assert got.geom == want.geom and torch.equal(got.features, want.features)
    assert pipe.prepare_frames(_frames(frames[:2])).rgb.shape[-2:] == (60, 80)
