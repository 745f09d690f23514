"""The paper's 20-step "short" tours with 250x250-cell maps, cut from full tours (Sec. 3).

A short tour is a window of consecutive steps of a full tour; its map is the 250x250 crop of the
full map centred on the cells the window observed; its questions come from the same engine,
restricted to the window's steps and the crop.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.questions import generate_questions, seen_steps
from storage.conventions import MapGeometry

__all__ = ["ShortTour", "cut_short_tours"]


@dataclass
class ShortTour:
    """Steps [start, start + length) of a full tour, on the crop ``geom`` of its map.

    row0, col0: the crop's cell (0, 0) in the full map; observed: per step, flat indices in the
    crop; instance_map: (crop, crop) uint16; questions as ``generate_questions`` gives them, with
    steps counted from the window's start.
    """

    start: int
    length: int
    row0: int
    col0: int
    geom: MapGeometry
    observed: list[np.ndarray]
    instance_map: np.ndarray
    questions: list[dict]


def _crop_cells(
    cells: np.ndarray, full: MapGeometry, row0: int, col0: int, size: int
) -> np.ndarray:
    r, c = np.divmod(cells, full.cols)
    r, c = r - row0, c - col0
    keep = (r >= 0) & (r < size) & (c >= 0) & (c < size)
    return r[keep] * size + c[keep]


def cut_short_tours(
    observed: list[np.ndarray],
    instance_map: np.ndarray,
    geom: MapGeometry,
    categories: dict[int, str],
    rng: np.random.Generator,
    count: int,
    length: int = 20,
    size: int = 250,
    starts: np.ndarray | None = None,
) -> list[ShortTour]:
    """``count`` random windows of ``length`` steps, each with its ``size`` x ``size`` crop.

    observed: per full-tour step, flat indices into ``geom``; instance_map: (rows, cols) uint16.
    Windows whose crop sees no instance are kept (questions may be empty): the caller filters.
    ``starts`` fixes the windows' first steps instead of drawing them (then only the windows'
    steps of ``observed`` are read).
    """
    if len(observed) < length:
        return []
    padded = np.zeros((max(geom.rows, size), max(geom.cols, size)), instance_map.dtype)
    padded[: geom.rows, : geom.cols] = instance_map
    if starts is None:
        n = len(observed) - length + 1
        starts = rng.choice(n, size=min(count, n), replace=False)
    out = []
    for s in sorted(int(v) for v in starts):
        cells = np.concatenate(observed[s : s + length])
        if cells.size == 0:
            continue
        r, c = np.divmod(cells, geom.cols)
        rc, cc = (int(r.min()) + int(r.max())) // 2, (int(c.min()) + int(c.max())) // 2
        row0 = int(np.clip(rc - size // 2, 0, padded.shape[0] - size))
        col0 = int(np.clip(cc - size // 2, 0, padded.shape[1] - size))
        crop = padded[row0 : row0 + size, col0 : col0 + size]
        obs = [_crop_cells(o, geom, row0, col0, size) for o in observed[s : s + length]]
        sub = MapGeometry(
            geom.origin_x + col0 * geom.cell_m,
            geom.origin_y + row0 * geom.cell_m,
            geom.cell_m,
            size,
            size,
        )
        seen = seen_steps(obs, crop)
        out.append(
            ShortTour(
                s, length, row0, col0, sub, obs, crop.copy(), generate_questions(seen, categories)
            )
        )
    return out
