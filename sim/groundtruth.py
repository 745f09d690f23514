"""Ground truth as the paper builds it (Sec. 3): top-down maps and per-step observed cells.

- The top-down instance map is the orthographic projection of the labelled scene from above at
  ``cell_m`` cells: the top surface of each cell wins (rendered by ``Renderer.render_topdown``).
  Clutter (``sim.extras``: cups, books, ... on tables) is void, instance 0, as walls are, so the
  cells under a cup on a table are void; a piece of one of the world's categories standing on a
  host (a laptop on a desk) labels the cells under it with its own category.
- A step's observed cells are the cells hit by its depth pixels, projected with its pose; points
  more than 0.5 m above the camera (ceiling) are dropped, as in SMNet.
"""

from __future__ import annotations

import numpy as np

from storage.conventions import Intrinsics, MapGeometry, backproject

__all__ = ["MAX_ABOVE_CAMERA_M", "observed_cells", "semantic_from_instances"]

MAX_ABOVE_CAMERA_M = 0.5


def observed_cells(
    depth_m: np.ndarray,
    intr: Intrinsics,
    c2w: np.ndarray,
    geom: MapGeometry,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
) -> np.ndarray:
    """Sorted unique flat cell indices (row * cols + col) hit by a frame's valid depth.

    depth_m: (H, W) float32 metres, 0 = invalid; c2w: (4, 4); returns (K,) int64.
    """
    pts = backproject(depth_m, intr, c2w).reshape(-1, 3)  # (H*W, 3) world
    valid = depth_m.reshape(-1) > 0
    valid &= pts[:, 2] <= c2w[2, 3] + max_above_camera_m
    row, col = geom.cells_of(pts[valid, 0], pts[valid, 1])
    keep = geom.inside(row, col)
    return np.unique(row[keep] * geom.cols + col[keep])


def semantic_from_instances(instance_map: np.ndarray, categories: dict[int, int]) -> np.ndarray:
    """(rows, cols) uint8 class ids from an instance map and ``{instance id: class id}``."""
    lut = np.zeros(int(instance_map.max()) + 1, np.uint8)
    for iid, cls in categories.items():
        if iid < len(lut):
            lut[iid] = cls
    return lut[instance_map]
