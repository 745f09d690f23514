"""``emqa bench``: what a user waits for, measured on a generated tour and synthetic memories.

- ingest: in process (decode, prepare: the frames at the working resolution on the models'
  device, encoder, projection, memory update, temporal, persist per frame) and over HTTP
  against the real server on localhost on the same device, parts of ``part_frames`` frames; the
  tour rendered at ``size`` (320x240 by default; 640x480 as a Kinect's frames);
- ask: one question on a warm memory of 250x250, 500x500 and 1000x1000 cells (answer, mask,
  regions, PNG: everything of ``POST /ask`` but HTTP), p50 / p99; 8 questions together against
  8 one by one;
- the memory's size per 100 m² of observed floor, in RAM and on disk;
- the same on the reference path (`Pipeline.set_fast(False)`: fp32, frame by frame, the whole
  map through the LingUNet for each question), and the speedups over it.

Wall-clock times: a shared machine gives noisy figures; the JSON says the machine, threads and
device (on CUDA each stage's time ends with a synchronize, so the stages add up to the wall).
"""

from __future__ import annotations

import contextlib
import functools
import json
import os
import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from models.device import describe_device
from models.memory import SceneMemory, quantise_probs
from models.pipeline import Pipeline
from models.temporal import TemporalState
from service._allocator import tune_allocator
from service._local_server import local_server
from service._plot import line_chart
from service.answers import png_base64, regions
from service.engine import MemoryEngine, _frames
from sim.world import WorldConfig, write_tour
from storage.conventions import MapGeometry
from storage.tourfile import TourFrame, TourWriter, read_frames

__all__ = ["run_bench", "write_plots"]

SIZES = (250, 500, 1000)
FORMS = ("where did you see the {}?", "where did you first see the {}?",
         "where did you last see the {}?")  # fmt: skip
STAGES = ("decode", "prepare", "encoder", "projection", "memory_update", "temporal", "persist")


def _sync(pipe: Pipeline) -> Callable[[], None]:
    """A function that waits for the pipeline's device to finish its queued work (nothing to
    wait for on the CPU), so that a stage's time is its own."""
    if pipe.device.type == "cuda":
        return functools.partial(torch.cuda.synchronize, pipe.device)
    return lambda: None


def _machine() -> dict:
    model = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    return {"cpu": model, "cpus": os.cpu_count(), "torch_threads": torch.get_num_threads(),
            "torch": torch.__version__, "python": platform.python_version(),
            "malloc_tuned": tune_allocator()}  # fmt: skip


def _questions(pipe: Pipeline) -> list[str]:
    """The templates about every category the pipeline's model knows (`Pipeline.categories`)."""
    return [form.format(c.replace("_", " ")) for c in pipe.categories for form in FORMS]


def _pct(xs: list[float]) -> dict[str, float]:
    return {"p50": round(float(np.percentile(xs, 50)), 2),
            "p99": round(float(np.percentile(xs, 99)), 2), "n": len(xs)}  # fmt: skip


# --- ingest ----------------------------------------------------------------------------------


def _decode(tour: Path) -> tuple[list[TourFrame], float]:
    t0 = time.perf_counter()
    frames = list(read_frames(tour))
    return frames, (time.perf_counter() - t0) / len(frames)


def _rss_mb() -> float:
    """This process's resident memory now (Linux), MB."""
    with contextlib.suppress(OSError, ValueError, IndexError):
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return round(int(line.split()[1]) / 1024, 1)
    return float("nan")


def ingest_in_process(
    pipe: Pipeline, frames: list[TourFrame], decode_s: float, part_frames: int, out_dir: Path,
    batch: int | None = None, walks: int = 1,
) -> dict:  # fmt: skip
    """The service's ingest stages, timed one by one; the memory saved after every part.
    ``batch``: frames encoded together, by default the pipeline's ``encode_batch`` (the
    service's: `Pipeline.update_memory`).

    ``walks`` > 1: the tour walked again (the same frames, later), so the tour grows longer
    while the house does not: time against length, and the memory's size and the process's
    RSS at the end of each walk."""
    batch = batch or pipe.cfg.encode_batch
    sync = _sync(pipe)
    t = dict.fromkeys(STAGES, 0.0)
    per_walk: list[dict] = []
    frames = list(frames) * walks
    state = pipe.new_state()
    curve: list[tuple[int, float]] = []
    quant = pipe.cfg.memory_quant
    done = 0
    with torch.no_grad():
        for lo in range(0, len(frames), batch):
            t0 = time.perf_counter()
            f = _frames(frames[lo : lo + batch])
            t1 = time.perf_counter()
            f = pipe.prepare_frames(f)  # as `Pipeline.update_memory`
            sync()
            t2 = time.perf_counter()
            logits, feats = pipe.encode_for_memory(f)
            sync()
            t3 = time.perf_counter()
            proj = pipe.grow_and_project(state, feats, f)  # as `Pipeline.add_encoded`
            sync()
            t4 = time.perf_counter()
            probs = None if state.evidence is None else quantise_probs(proj.at_winners(logits))
            new = pipe.memory_model.update(state.features, proj, quant, state.observed,
                                           state.top_mm, pipe.cfg.height_gate_m, state.evidence,
                                           probs)  # fmt: skip
            sync()
            t5 = time.perf_counter()
            state.record(proj, new)
            sync()
            t6 = time.perf_counter()
            t["decode"] += t1 - t0 + decode_s * len(f)  # file decoding + tensors
            t["prepare"] += t2 - t1
            t["encoder"] += t3 - t2
            t["projection"] += t4 - t3
            t["memory_update"] += t5 - t4
            t["temporal"] += t6 - t5
            done += len(f)
            if done % part_frames < batch or done == len(frames):  # a part ends: persist
                t0 = time.perf_counter()
                path = out_dir / "memory.safetensors"
                state.save(path, quant=quant)
                with open(path, "rb+") as fh:
                    os.fsync(fh.fileno())
                t["persist"] += time.perf_counter() - t0
            curve.append((done, sum(t.values())))
            if done % (len(frames) // walks) < batch and done >= len(frames) // walks:
                per_walk.append({"frames": done, "seconds": round(sum(t.values()), 2),
                                 "memory_mb": round(MemoryEngine.nbytes(state) / 2**20, 2),
                                 "rss_mb": _rss_mb()})  # fmt: skip
    total = sum(t.values())
    return {
        "fps": round(len(frames) / total, 2),
        "stages_ms": {k: round(1000 * v / len(frames), 2) for k, v in t.items()},
        "curve": curve,
        "walks": per_walk,
        "state": state,
    }


def ingest_reference(pipe: Pipeline, frames: list[TourFrame], decode_s: float) -> dict:
    """Frame by frame on the reference path (fp32 eager, no batching)."""
    pipe.set_fast(False)
    sync = _sync(pipe)
    try:
        state = pipe.new_state()
        t_model, curve = 0.0, []
        for i, frame in enumerate(frames, start=1):
            t0 = time.perf_counter()
            pipe.update_memory(state, _frames([frame]))
            sync()
            t_model += time.perf_counter() - t0
            curve.append((i, t_model + decode_s * i))
    finally:
        pipe.set_fast(True)
    total = t_model + decode_s * len(frames)
    return {"fps": round(len(frames) / total, 2), "curve": curve, "state": state,
            "model_ms": round(1000 * t_model / len(frames), 2)}  # fmt: skip


def write_parts(frames: list[TourFrame], part_frames: int, work: Path) -> list[Path]:
    """The frames as MCAP parts of ``part_frames`` each, ``work/part0001.mcap`` on."""
    parts = []
    for k, lo in enumerate(range(0, len(frames), part_frames), start=1):
        path = work / f"part{k:04d}.mcap"
        with TourWriter(path) as w:
            for f in frames[lo : lo + part_frames]:
                w.write_frame(f)
        parts.append(path)
    return parts


def ingest_http(
    frames: list[TourFrame], weights_dir: Path | None, part_frames: int, work: Path,
    device: str = "cpu",
) -> dict:  # fmt: skip
    """Parts POSTed in order to `emqa serve --device device` on localhost while it ingests;
    frames / (first byte sent to the memory holding every frame)."""
    parts = write_parts(frames, part_frames, work)
    args = ["--data-dir", str(work / "data"), "--device", device]
    if weights_dir is not None:
        args += ["--weights-dir", str(weights_dir)]
    with local_server(args, work / "server.log") as client:
        tid = client.post("/tours", json={"name": "bench"}).json()["id"]
        t0 = time.perf_counter()
        for k, path in enumerate(parts, start=1):
            with open(path, "rb") as fh:
                r = client.post(f"/tours/{tid}/frames", params={"part": k}, content=fh,
                                headers={"content-type": "application/octet-stream"})  # fmt: skip
            r.raise_for_status()
        while True:
            body = client.get(f"/tours/{tid}").json()
            if body["status"] != "ingesting" and not body["ingest"]["running"]:
                break
            time.sleep(0.05)
        elapsed = time.perf_counter() - t0
    if body["frames_in_memory"] != len(frames):
        raise RuntimeError(f"the server ingested {body['frames_in_memory']} of {len(frames)}")
    return {"fps": round(len(frames) / elapsed, 2), "parts": len(parts), "seconds": elapsed}


# --- ask -------------------------------------------------------------------------------------


def synthetic_memory(pipe: Pipeline, side: int, seed: int = 0) -> SceneMemory:
    """A side x side memory, an observed ellipse over ~60% of it, states on the int8 grid,
    a 1,000-frame history in the time bins, and class evidence when the pipeline keeps it."""
    rng = np.random.default_rng(seed)
    mem_dim = pipe.memory_model.config.mem_dim
    classes = pipe.memory_model.config.num_classes if pipe.cfg.evidence_weight > 0 else 0
    state = SceneMemory.create(mem_dim, MapGeometry(0.0, 0.0, pipe.cfg.cell_m, side, side),
                               pipe.cfg.temporal_bins, evidence_classes=classes)  # fmt: skip
    r, c = np.mgrid[:side, :side]
    obs = ((r - side / 2) / (0.48 * side)) ** 2 + ((c - side / 2) / (0.42 * side)) ** 2 < 1
    obs_t = torch.from_numpy(obs.reshape(-1))
    n = int(obs_t.sum())
    q = pipe.cfg.memory_quant or 127
    feats = torch.from_numpy(rng.integers(-q, q + 1, (n, mem_dim)).astype(np.float32)) / q
    state.features[obs_t] = feats
    state.observed[obs_t] = True
    nbytes = pipe.cfg.temporal_bins // 8
    bits = (rng.random((n, nbytes * 8)) < 0.03).astype(np.uint8)
    packed = torch.from_numpy(np.packbits(bits, axis=1, bitorder="little"))
    all_bits = torch.zeros(side * side, nbytes, dtype=torch.uint8)
    all_bits[obs_t] = packed
    state.temporal = TemporalState(all_bits, 2, 1000)
    if state.evidence is not None:  # votes as a tour's: a few hundred, one class leading
        votes = rng.integers(0, 40, (n, classes)).astype(np.int32)
        votes[np.arange(n), rng.integers(0, classes, n)] += 300
        state.evidence[obs_t] = torch.from_numpy(votes).to(state.evidence.dtype)
    return state


def _ask_once(pipe: Pipeline, state: SceneMemory, question: str, threshold: float = 0.5) -> float:
    t0 = time.perf_counter()
    probs = pipe.answer_many(state, [question])[0].numpy()
    mask = probs >= threshold
    regions(mask, state.geom, 100, 32)
    png_base64(mask)
    return 1000 * (time.perf_counter() - t0)


def bench_ask(pipe: Pipeline, sizes: tuple[int, ...], reps: int) -> dict:
    """p50/p99 of one question on a warm memory per map size, the cold first question after
    the memory changed, and 8 questions together against one by one."""
    qs = _questions(pipe)
    out: dict[str, dict] = {}
    for side in sizes:
        state = synthetic_memory(pipe, side)
        cold = []
        for k in range(3 if pipe.fast else 1):
            state.cache.clear()
            cold.append(_ask_once(pipe, state, qs[k]))
        times = [_ask_once(pipe, state, qs[k % len(qs)]) for k in range(reps)]
        eight = qs[:8]
        singles, together = [], []
        for _ in range(2 if side < 1000 else 1):
            t0 = time.perf_counter()
            for q in eight:
                pipe.answer_many(state, [q])
            singles.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            pipe.answer_many(state, eight)
            together.append(time.perf_counter() - t0)
        out[str(side)] = {**_pct(times), "cold_ms": round(float(np.median(cold)), 2),
                          "batch8_speedup": round(min(singles) / min(together), 2)}  # fmt: skip
    return out


def memory_size(state: SceneMemory, work: Path, quant: int) -> dict:
    """RAM and disk MB per 100 m² of observed floor (the file written with ``quant``)."""
    area_m2 = float(state.observed.sum()) * state.geom.cell_m**2
    ram = MemoryEngine.nbytes(state)
    path = work / "size.safetensors"
    state.save(path, quant=quant)
    disk = path.stat().st_size
    k = 100.0 / area_m2 / 2**20
    return {"observed_m2": round(area_m2, 1), "ram": round(ram * k, 2), "disk": round(disk * k, 2)}


# --- all of it -------------------------------------------------------------------------------


def run_bench(
    pipe: Pipeline, weights_dir: Path | None, quick: bool, say: Callable[[str], None],
    size: tuple[int, int] = (320, 240),
) -> dict:  # fmt: skip
    """Everything of the module docstring on ``pipe``'s device (the server of the HTTP ingest
    too), the tour rendered at ``size`` = (width, height)."""
    n_frames = 160 if quick else 1000
    part_frames = 40 if quick else 100
    reps = 8 if quick else 40
    sizes = SIZES[:2] if quick else SIZES
    walks = 1 if quick else 2  # the full run: 2,000 frames in process, the tour walked twice
    with tempfile.TemporaryDirectory(prefix="emqa-bench-") as tmp:
        work = Path(tmp)
        say(f"rendering a {n_frames}-frame tour at {size[0]}x{size[1]}")
        tour = work / "tour.mcap"
        write_tour(3, tour, "test", WorldConfig(width=size[0], height=size[1]),
                   max_frames=n_frames)  # fmt: skip
        frames, decode_s = _decode(tour)
        say("ingest, in process")
        fast = ingest_in_process(pipe, frames, decode_s, part_frames, work, walks=walks)
        say("ingest, reference path")
        ref_frames = frames[: min(len(frames), 120 if quick else 400)]
        ref = ingest_reference(pipe, ref_frames, decode_s)
        say("ingest over HTTP")
        http = ingest_http(frames, weights_dir, part_frames, work, str(pipe.device))
        say("ask")
        ask = bench_ask(pipe, sizes, reps)
        say("ask, reference path")
        pipe.set_fast(False)
        try:
            ask_ref = bench_ask(pipe, sizes, 3 if quick else 6)
        finally:
            pipe.set_fast(True)
        mem = memory_size(fast["state"], work, pipe.cfg.memory_quant)
        mem_ref = memory_size(fast["state"], work, quant=0)  # the fp32 file
    n_in = fast["curve"][-1][0]
    half = next(s for n, s in fast["curve"] if n >= n_in // 2)
    fast_dtype = str(pipe.autocast_dtype).removeprefix("torch.")
    if fast_dtype != "float32":
        fast_dtype += " autocast"
    width, height = frames[0].intr.width, frames[0].intr.height
    machine = {**_machine(), **describe_device(pipe.device)}
    result = {
        "machine": {**machine, "dtype": f"{fast_dtype} (fast), float32 (reference)"},
        "tour": {
            "frames": len(frames),
            "width": width,
            "height": height,
            "working_size": list(pipe.cfg.working_size(width, height)),
            "part_frames": part_frames,
        },
        "ingest_fps": fast["fps"],
        "ingest_http_fps": http["fps"],
        "stages_ms": fast["stages_ms"],
        "ingest_frames_in_process": n_in,
        "ingest_2x_over_1x": round(fast["curve"][-1][1] / half, 2),
        "ingest_walks": fast["walks"],
        "ask_ms": {k: {"p50": v["p50"], "p99": v["p99"]} for k, v in ask.items()},
        "ask_cold_ms": {k: v["cold_ms"] for k, v in ask.items()},
        "ask_batch8_speedup": ask["500"]["batch8_speedup"],
        "memory_mb_per_100m2": mem,
        "reference": {
            "ingest_fps": ref["fps"],
            "ask_ms": {k: {"p50": v["p50"], "p99": v["p99"]} for k, v in ask_ref.items()},
            "ask_batch8_speedup": ask_ref["500"]["batch8_speedup"],
            "memory_mb_per_100m2": mem_ref,
        },
        "speedup": {
            "ingest": round(fast["fps"] / ref["fps"], 2),
            **{f"ask_{k}_p50": round(ask_ref[k]["p50"] / ask[k]["p50"], 2) for k in ask},
        },
        "curves": {"ingest_fast": fast["curve"], "ingest_reference": ref["curve"]},
    }
    return result


def write_plots(result: dict, out_dir: Path) -> list[Path]:
    """Ingest time against tour length and ask latency against map size, fast and reference."""
    out_dir.mkdir(parents=True, exist_ok=True)
    c = result["curves"]
    ingest = line_chart(
        {"fast path": ([n for n, _ in c["ingest_fast"]], [s for _, s in c["ingest_fast"]]),
         "reference": ([n for n, _ in c["ingest_reference"]],
                       [s for _, s in c["ingest_reference"]])},
        "in-process ingest time against tour length", "frames", "seconds",
    )  # fmt: skip
    sizes = sorted(result["ask_ms"], key=int)
    ask = line_chart(
        {"fast path p50": ([int(s) for s in sizes], [result["ask_ms"][s]["p50"] for s in sizes]),
         "reference p50": ([int(s) for s in sizes],
                           [result["reference"]["ask_ms"][s]["p50"] for s in sizes])},
        "one question on a warm memory", "map side (cells)", "ms",
    )  # fmt: skip
    paths = [out_dir / "bench_ingest.png", out_dir / "bench_ask.png"]
    paths[0].write_bytes(ingest)
    paths[1].write_bytes(ask)
    return paths


def summary_table(result: dict) -> str:
    r, ref = result, result["reference"]
    rows = [("ingest in process (frames/s)", r["ingest_fps"], ref["ingest_fps"]),
            ("ingest over HTTP (frames/s)", r["ingest_http_fps"], "")]  # fmt: skip
    for k in r["ask_ms"]:
        rows.append((f"ask {k}x{k} p50 / p99 (ms)", f"{r['ask_ms'][k]['p50']} / "
                     f"{r['ask_ms'][k]['p99']}",
                     f"{ref['ask_ms'][k]['p50']} / {ref['ask_ms'][k]['p99']}"))  # fmt: skip
    rows.append(("8 questions together vs one by one", r["ask_batch8_speedup"],
                 ref["ask_batch8_speedup"]))  # fmt: skip
    m, mr = r["memory_mb_per_100m2"], ref["memory_mb_per_100m2"]
    rows.append(("memory MB / 100 m² RAM, disk", f"{m['ram']}, {m['disk']}",
                 f"{mr['ram']}, {mr['disk']}"))  # fmt: skip
    lines = [f"{'':40s} {'fast':>16s} {'reference':>16s}"]
    lines += [f"{a:40s} {b!s:>16s} {c!s:>16s}" for a, b, c in rows]
    lines.append("stages (ms/frame): " + ", ".join(f"{k} {v}" for k, v in r["stages_ms"].items()))
    return "\n".join(lines)


def to_json(result: dict) -> str:
    return json.dumps(result, indent=1)
