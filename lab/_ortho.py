"""Top-down orthophotos of a recording from its own depth and poses, on the memory's lattice.

Every valid depth pixel is lifted to the world (`storage.conventions.backproject`) and binned in
``cell_m`` cells of the lattice of world (0, 0), the lattice the memory grows on
(`SceneMemory.grow_to_include`): the highest point of a cell wins, as our ground truth is made
(the top surface seen from above), and gives the cell its colour and height. Points further
than ``max_depth_m`` or more than ``max_above_camera_m`` above their camera are dropped, as the
memory's projection drops them (`models.projection`), so ceilings do not cover the rooms.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

import cv2
import numpy as np

from models.projection import MAX_ABOVE_CAMERA_M
from storage.conventions import CELL_M, MapGeometry, backproject, map_to_image
from storage.tourfile import TourFrame

__all__ = [
    "Orthophoto",
    "build_orthophoto",
    "height_image",
    "inside_polygon",
    "polygon_mask",
    "prism_pixels",
    "project_prism",
]


@dataclass(frozen=True)
class Orthophoto:
    """The top surface of a recording. rgb: (rows, cols, 3) uint8; height_m: (rows, cols)
    float32 world z of the highest point, NaN where no point fell; rows along world +y."""

    geom: MapGeometry
    rgb: np.ndarray
    height_m: np.ndarray

    @property
    def observed(self) -> np.ndarray:
        """(rows, cols) bool: cells some point fell in."""
        return np.isfinite(self.height_m)

    def image(self) -> np.ndarray:
        """(rows, cols, 3) uint8 RGB, north up (world +y at the top), unobserved cells black."""
        return map_to_image(self.rgb)


def _top_per_cell(flat: np.ndarray, z: np.ndarray) -> np.ndarray:
    """Indices of the highest point of each distinct value of ``flat`` (both (N,))."""
    order = np.lexsort((z, flat))  # by cell, then height
    last = np.ones(order.size, bool)
    last[:-1] = flat[order][1:] != flat[order][:-1]
    return order[last]


def build_orthophoto(
    frames: Iterable[TourFrame],
    cell_m: float = CELL_M,
    max_depth_m: float = 10.0,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
) -> Orthophoto:
    """The orthophoto of ``frames`` (see the module docstring); ValueError when no frame has
    a valid point."""
    keys: list[np.ndarray] = []  # per frame: (n, 2) int64 (row, col) on the lattice
    zs: list[np.ndarray] = []
    cols: list[np.ndarray] = []
    for f in frames:
        pts = backproject(f.depth_m, f.intr, f.c2w).reshape(-1, 3)  # (H*W, 3)
        d = f.depth_m.reshape(-1)
        ok = (d > 0) & np.isfinite(d) & (d <= max_depth_m)
        ok &= pts[:, 2] <= f.c2w[2, 3] + max_above_camera_m
        p, rgb = pts[ok], f.rgb.reshape(-1, 3)[ok]
        rc = np.floor(p[:, [1, 0]] / cell_m).astype(np.int64)  # (n, 2) row, col
        flat = rc[:, 0] * (1 << 32) + rc[:, 1]
        top = _top_per_cell(flat, p[:, 2])  # one point per cell and frame
        keys.append(rc[top])
        zs.append(p[top, 2])
        cols.append(rgb[top])
    if not keys or not sum(len(k) for k in keys):
        raise ValueError("no frame has a valid depth point: no orthophoto")
    rc, z, rgb = np.concatenate(keys), np.concatenate(zs), np.concatenate(cols)
    r0, c0 = rc.min(0)
    r1, c1 = rc.max(0)
    geom = MapGeometry(float(c0 * cell_m), float(r0 * cell_m), cell_m,
                       int(r1 - r0 + 1), int(c1 - c0 + 1))  # fmt: skip
    flat = (rc[:, 0] - r0) * geom.cols + (rc[:, 1] - c0)
    top = _top_per_cell(flat, z)
    height = np.full(geom.rows * geom.cols, np.nan, np.float32)
    image = np.zeros((geom.rows * geom.cols, 3), np.uint8)
    height[flat[top]] = z[top]
    image[flat[top]] = rgb[top]
    return Orthophoto(geom, image.reshape(geom.rows, geom.cols, 3),
                      height.reshape(geom.rows, geom.cols))  # fmt: skip


def height_image(
    ortho: Orthophoto, lo_m: float | None = None, hi_m: float | None = None
) -> np.ndarray:
    """(rows, cols, 3) uint8 RGB of the heights, north up: a colour ramp from ``lo_m`` (the
    2nd percentile by default) to ``hi_m`` (the 98th), unobserved cells black."""
    h = ortho.height_m
    seen = np.isfinite(h)
    lo = float(np.percentile(h[seen], 2)) if lo_m is None else lo_m
    hi = float(np.percentile(h[seen], 98)) if hi_m is None else hi_m
    t = np.clip((np.nan_to_num(h, nan=lo) - lo) / max(hi - lo, 1e-6), 0, 1)
    ramp = cv2.applyColorMap((t * 255).astype(np.uint8), cv2.COLORMAP_TURBO)[..., ::-1]
    ramp = ramp.copy()
    ramp[~seen] = 0
    return map_to_image(ramp)


def inside_polygon(x: np.ndarray, y: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Bool of the shape of ``x``: the points strictly inside ``poly`` (N, 2) (even-odd rule;
    a point on an edge may fall either way)."""
    inside = np.zeros(np.shape(x), bool)
    for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, 0), strict=True):
        crosses = (y0 > y) != (y1 > y)
        with np.errstate(divide="ignore", invalid="ignore"):
            at = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
        inside ^= crosses & (x < at)
    return inside


def polygon_mask(polygons_xy: Iterable[np.ndarray], geom: MapGeometry) -> np.ndarray:
    """(rows, cols) bool: the cells of ``geom`` whose centre lies inside any of the polygons
    (each (N, 2) world x, y metres)."""
    mask = np.zeros((geom.rows, geom.cols), bool)
    for poly in polygons_xy:
        p = np.asarray(poly, np.float64)
        row, col = geom.cells_of(p[:, 0], p[:, 1])  # the polygon's bounding cells
        r0, c0 = max(int(row.min()), 0), max(int(col.min()), 0)
        r1, c1 = min(int(row.max()) + 1, geom.rows), min(int(col.max()) + 1, geom.cols)
        if r0 >= r1 or c0 >= c1:
            continue
        x, y = geom.cell_centre(*np.meshgrid(np.arange(r0, r1), np.arange(c0, c1), indexing="ij"))
        mask[r0:r1, c0:c1] |= inside_polygon(x, y, p)
    return mask


def prism_pixels(
    frame: TourFrame, poly_xy: np.ndarray, z_lo: float, z_hi: float, geom: MapGeometry
) -> np.ndarray:
    """(H, W) bool: the pixels of ``frame`` whose depth point lies in the vertical prism over
    ``poly_xy (N, 2)`` between ``z_lo`` and ``z_hi`` (world metres; the polygon rasterised on
    ``geom``'s cells)."""
    inside = polygon_mask([poly_xy], geom)
    pts = backproject(frame.depth_m, frame.intr, frame.c2w)  # (H, W, 3)
    row, col = geom.cells_of(pts[..., 0], pts[..., 1])
    ok = (frame.depth_m > 0) & geom.inside(row, col)
    ok &= (pts[..., 2] >= z_lo) & (pts[..., 2] <= z_hi)
    out = np.zeros(ok.shape, bool)
    out[ok] = inside[row[ok], col[ok]]
    return out


def project_prism(
    poly_xy: np.ndarray, z_lo: float, z_hi: float, c2w: np.ndarray, k: np.ndarray,
    step_m: float = 0.02,
) -> np.ndarray | None:  # fmt: skip
    """The pixels (N, 2) float (u, v) of a vertical prism over ``poly_xy (N, 2)`` from ``z_lo``
    to ``z_hi`` seen by a camera (``c2w (4, 4)``, ``k (3, 3)``), its surface sampled every
    ``step_m``; None when no sample lies in front of the camera."""
    p = np.asarray(poly_xy, np.float64)
    edges = []
    for a, b in zip(p, np.roll(p, -1, 0), strict=True):
        n = max(2, math.ceil(np.linalg.norm(b - a) / step_m) + 1)
        edges.append(a + np.linspace(0, 1, n)[:, None] * (b - a))
    ring = np.concatenate(edges)  # (M, 2) the outline
    zz = np.arange(z_lo, z_hi + step_m / 2, step_m)
    side = np.concatenate([np.c_[ring, np.full(len(ring), z)] for z in zz])
    # the top: the outline shrunk towards the centroid
    c = p.mean(0)
    top = np.concatenate([np.c_[c + s * (ring - c), np.full(len(ring), z_hi)]
                          for s in np.linspace(0, 1, 12)])  # fmt: skip
    pts = np.concatenate([side, top])  # (S, 3) world
    w2c = np.linalg.inv(c2w)
    cam = pts @ w2c[:3, :3].T + w2c[:3, 3]  # (S, 3) optical frame
    cam = cam[cam[:, 2] > 0.05]
    if not len(cam):
        return None
    uv = cam @ k.T
    return uv[:, :2] / uv[:, 2:3]
