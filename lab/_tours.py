"""Tours written side by side: one process a tour, each written whole or not at all.

Rendering a tour is one core's work (about 9 frames/s for a 320x240 Kinect-modelled tour on a
2-core AVX2 CPU), so a recipe's or an evaluation's tours go in parallel, ``workers`` at a time
(default: every core)."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["TourJob", "write_tour_file", "write_tours"]


@dataclass(frozen=True)
class TourJob:
    """One tour to write: house ``seed`` of ``split``'s pool, rendered with ``world``."""

    seed: int
    path: Path
    split: str
    world: Any
    max_frames: int | None


def write_tour_file(job: TourJob, progress: Callable[[int, int], None] | None = None) -> Path:
    """Write one job's tour to ``job.path``, whole or not at all (through ``.mcap.tmp``);
    ``progress(done, total)`` after each frame."""
    from sim.world import write_tour

    tmp = job.path.with_suffix(".mcap.tmp")
    try:
        write_tour(job.seed, tmp, job.split, job.world, job.max_frames, progress)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    tmp.rename(job.path)  # a tour is there whole or not at all
    return job.path


def write_tours(
    jobs: Sequence[TourJob],
    workers: int | None = None,
    say: Callable[[str], None] | None = None,
) -> None:
    """Write every job's tour whose file is missing, ``workers`` processes at a time."""
    todo = [j for j in jobs if not j.path.is_file()]
    if not todo:
        return
    n = max(1, min(workers or os.cpu_count() or 1, len(todo)))
    if n == 1:
        for k, job in enumerate(todo):
            if say:
                say(f"tour {job.split} {job.seed} ({k + 1}/{len(todo)})")
            write_tour_file(job)
        return
    # spawned, not forked: a fork of a process that has run torch's threads or the renderer's EGL
    # context can hang in the child
    with ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(write_tour_file, job): job for job in todo}
        for k, done in enumerate(as_completed(futures)):
            job = futures[done]
            done.result()  # a failed tour stops the whole: its error, not a missing file later
            if say:
                say(f"tour {job.split} {job.seed} written ({k + 1}/{len(todo)})")
