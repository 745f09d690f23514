"""The paper's short tours as tour files: Table 1 on 20-step windows as well as on whole tours.

The paper reports its methods on "short" tours (20 steps, a 250x250-cell map) and on full
tours. `short_tour_files` cuts windows from whole tour files with `sim.short_tours` (the same
cut the training stages use) and writes each window that has questions as a tour file of its
own: its frames (colour stored losslessly, so the frames are the full tour's), the crop's
semantic and instance maps, the cells its frames observe and its questions, with steps counted
from the window's start. `lab.evaluate.evaluate` then scores them as any tour;
``emqa eval --short N`` is the command.

The crop's observed cells are the window's depth's (`sim.question_kinds.observed_steps` on the
stored frames), as the questions' sightings are.
"""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["SHORT_CROP", "SHORT_STEPS", "short_tour_files"]

log = logging.getLogger(__name__)

SHORT_STEPS = 20  # the paper's short tours: 20 steps
SHORT_CROP = 250  # on a 250x250-cell map (5 m at 2 cm)


def _crop(grid: np.ndarray, row0: int, col0: int, size: int) -> np.ndarray:
    padded = np.zeros((max(grid.shape[0], row0 + size), max(grid.shape[1], col0 + size)),
                      grid.dtype)  # fmt: skip
    padded[: grid.shape[0], : grid.shape[1]] = grid
    return padded[row0 : row0 + size, col0 : col0 + size].copy()


def short_tour_files(
    tours: Sequence[str | Path],
    out_dir: str | Path,
    per_tour: int,
    seed: int = 0,
    steps: int = SHORT_STEPS,
    size: int = SHORT_CROP,
) -> list[Path]:
    """Up to ``per_tour`` short tours with questions from each tour file (windows drawn with a
    generator seeded by ``seed`` and the house's seed), written under ``out_dir`` as
    ``TOUR-short-START.mcap`` and reused when there; returns their paths in order."""
    from sim.question_kinds import observed_steps
    from sim.short_tours import cut_short_tours
    from storage.tourfile import (
        ColorFormat,
        GroundTruth,
        TourWriter,
        read_frames,
        read_ground_truth,
    )

    if per_tour < 1:
        raise ValueError(f"short tours per tour must be at least 1, not {per_tour}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    for tour in (Path(t) for t in tours):
        gt = read_ground_truth(tour)
        if gt is None:
            raise ValueError(f"{tour} has no ground truth (not a simulator tour)")
        frames = list(read_frames(tour))
        observed = observed_steps([(f.depth_m, f.intr, f.c2w) for f in frames], gt.geom)
        cats = {i: v["category"] for i, v in gt.instances.items()}
        rng = np.random.default_rng([seed, int(gt.tour_meta.get("seed", 0))])
        shorts = [s for s in cut_short_tours(observed, gt.instance_map, gt.geom, cats, rng,
                                             per_tour, steps, size) if s.questions]  # fmt: skip
        log.info("%s: %d short tours with questions", tour.name, len(shorts))
        for st in shorts:
            path = out / f"{tour.stem}-short-{st.start:05d}.mcap"
            paths.append(path)
            if path.is_file():
                continue
            seen = np.zeros(size * size, bool)
            for cells in st.observed:
                seen[cells] = True
            tmp = path.with_suffix(".mcap.tmp")
            with TourWriter(tmp, color_format=ColorFormat.PNG) as w:
                meta = {"generator": "emqa.lab.short", "short_of": tour.name,
                        "start": str(st.start), "steps": str(steps)}  # fmt: skip
                w.write_metadata("emqa.tour", meta)
                t0 = frames[st.start].stamp_ns
                for j, f in enumerate(frames[st.start : st.start + steps]):
                    w.write_frame(dataclasses.replace(f, index=j, stamp_ns=f.stamp_ns - t0))
                w.write_ground_truth(GroundTruth(
                    st.geom, _crop(gt.semantic_map, st.row0, st.col0, size), st.instance_map,
                    gt.instances, st.questions, dict(gt.tour_meta),
                    observed_map=seen.reshape(size, size)))  # fmt: skip
            tmp.rename(path)
    return paths
