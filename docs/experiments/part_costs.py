"""Where a part's ingest time goes (docs/performance.md, "Where a part's time goes"), between
receiving it and publishing the memory that holds it, with the service's own components.

    python3 docs/experiments/part_costs.py TOUR.mcap [PART_FRAMES ...]

``TOUR.mcap`` is written first if missing (test house 3, 400 frames, as `emqa bench` renders).
For each part size, the tour is cut into parts, each stored through
`ServiceContext.append_part` (the validating scan and the durable store, as
``POST /tours/{id}/frames`` does after receiving the body), and then ingested by the service's
`MemoryManager` on one worker with the shipped weights. Prints per part: the scan and store,
and in the ingest the memory's copy, the frames' decode, each `update_memory` batch, the save
and the progress record. Run it with nothing else on the CPU.
"""

import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from service.bench import write_parts
from service.context import ServiceContext
from service.settings import Settings
from sim.world import WorldConfig, write_tour
from storage.tourfile import read_frames


def _timed(costs: dict, key: str, fn):
    def wrapper(*a, **k):
        t0 = time.perf_counter()
        try:
            return fn(*a, **k)
        finally:
            costs[key].append(time.perf_counter() - t0)

    return wrapper


def _timed_iter(costs: dict, key: str, fn):
    def wrapper(*a, **k):
        it = fn(*a, **k)
        total = 0.0
        while True:
            t0 = time.perf_counter()
            try:
                x = next(it)
            except StopIteration:
                break
            finally:
                total += time.perf_counter() - t0
            yield x
        costs[key].append(total)

    return wrapper


def run(frames: list, part_frames: int, work: Path) -> None:
    paths = write_parts(frames, part_frames, work)
    settings = Settings(data_dir=work / "data", ingest_workers=1, ingest_nice=0)
    ctx = ServiceContext(settings)
    try:
        costs: dict[str, list[float]] = defaultdict(list)
        mm, eng, store = ctx.memories, ctx.engine, ctx.store
        schedule, mm.schedule = mm.schedule, lambda tour_id: None  # ingest after the uploads
        tid = store.create("bench").id
        for k, path in enumerate(paths, start=1):
            tmp = store.incoming_path(tid)
            tmp.write_bytes(path.read_bytes())
            t0 = time.perf_counter()
            ctx.append_part(tid, k, tmp)
            costs["upload: scan + store"].append(time.perf_counter() - t0)
        mm.schedule = schedule
        eng.clone = _timed(costs, "copy", eng.clone)
        eng.pipeline.update_memory = _timed(costs, "update_memory", eng.pipeline.update_memory)
        store.iter_part_frames = _timed_iter(costs, "decode", store.iter_part_frames)
        mm.memories.save = _timed(costs, "save", mm.memories.save)
        store.set_memory_progress = _timed(costs, "progress", store.set_memory_progress)
        t0 = time.perf_counter()
        mm.schedule(tid)  # marks the tour running before it returns
        mm.wait_idle(tid, 3600)
        total = time.perf_counter() - t0
        n_parts = len(paths)
        print(f"\n{len(frames)} frames in {n_parts} parts of {part_frames}: ingest {total:.2f} s "
              f"({len(frames) / total:.1f} frames/s); per part, mean [first, last]:")  # fmt: skip
        for key, xs in costs.items():
            if key == "update_memory":
                print(f"  {key}: {len(xs)} batches, mean {1e3 * sum(xs) / len(xs):.0f} ms, "
                      f"first {1e3 * xs[0]:.0f} ms, total {sum(xs):.2f} s")  # fmt: skip
                continue
            print(f"  {key}: {1e3 * sum(xs) / len(xs):.0f} ms [{1e3 * xs[0]:.0f}, "
                  f"{1e3 * xs[-1]:.0f}], total {sum(xs):.2f} s")  # fmt: skip
        size = sum(p.stat().st_size for p in (work / "data").rglob("memory-*.safetensors"))
        print(f"  memory file at the end: {size / 1e6:.1f} MB")
    finally:
        ctx.close()


def main(tour: Path, sizes: list[int]) -> None:
    if not tour.exists():
        write_tour(3, tour, "test", WorldConfig(), max_frames=400)
    frames = list(read_frames(tour))
    for part_frames in sizes or [40, 100]:
        with tempfile.TemporaryDirectory() as d:
            run(frames, part_frames, Path(d))


if __name__ == "__main__":
    main(Path(sys.argv[1]), [int(a) for a in sys.argv[2:]])
