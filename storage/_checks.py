"""Checks that a recording's conventions were understood, from its data.

A recording can be read without error and still be garbage: depth in millimetres labelled as
metres, poses given world-to-camera, quaternions in (w, x, y, z) order, the wrong camera frame.
``ConventionCheck`` sees every frame of a part (on a subsampled pixel grid) and says which of
these the data shows:

- **depth units**: the median valid depth of indoor RGB-D is 0.5-10 m; above 20 it is
  millimetres (or another unit) read as metres, below 0.05 metres written as millimetres;
- **pose consistency**: the points of a frame, carried to the next frame's camera by the two
  poses, must land where that camera saw the same surface (same depth within 3 cm + 3 %, same
  brightness relative to each frame's median within 20 %). A pose that is inverted, a
  quaternion in the wrong order, a camera frame that is not the optical one, or poses of
  another sensor make consecutive frames disagree. The check needs frames that overlap (a
  camera that moves less than its field of view between frames).

What the data cannot show is documented in docs/tour-format.md ("Ambiguities").
"""

from __future__ import annotations

import math

import numpy as np

from storage.conventions import Intrinsics

__all__ = ["ConventionCheck"]

_MAX_MEDIAN_DEPTH_M = 20.0
_MIN_MEDIAN_DEPTH_M = 0.05
_MIN_POINTS = 50  # carried points in view for a pair to count
_MIN_PAIRS = 3
_MIN_AGREEMENT = 0.5  # median agreeing fraction over pairs (measured: 0.99 right, <= 0.24 wrong)


class _Sample:
    """A frame on a pixel grid: camera points, grey values, pose and depth."""

    def __init__(self, depth_m: np.ndarray, grey: np.ndarray, intr: Intrinsics, c2w: np.ndarray,
                 stride: int) -> None:  # fmt: skip
        self.intr, self.c2w, self.stride = intr, c2w, stride
        self.depth = depth_m  # (H, W) metres
        self.grey = grey  # (H, W) float32
        v, u = np.mgrid[
            stride // 2 : depth_m.shape[0] : stride, stride // 2 : depth_m.shape[1] : stride
        ]
        z = depth_m[v, u]
        ok = z > 0
        u, v, z = u[ok], v[ok], z[ok]
        cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], 1)
        self.world = cam @ c2w[:3, :3].T + c2w[:3, 3]  # (N, 3)
        self.values = grey[v, u]  # (N,)
        self.grey_median = max(float(np.median(grey)), 1.0)


def _agreement(a: _Sample, b: _Sample) -> float | None:
    """Fraction of a's points that b's camera sees at the same depth (3 cm + 3 %) and
    brightness (within 20 %, each frame's grey divided by its median: exposure may change)."""
    w2c = np.linalg.inv(b.c2w)
    cam = a.world @ w2c[:3, :3].T + w2c[:3, 3]  # (N, 3) in b's optical frame
    z = cam[:, 2]
    front = z > 0.05
    u = np.rint(cam[front, 0] / z[front] * b.intr.fx + b.intr.cx).astype(np.int64)
    v = np.rint(cam[front, 1] / z[front] * b.intr.fy + b.intr.cy).astype(np.int64)
    inside = (u >= 0) & (u < b.intr.width) & (v >= 0) & (v < b.intr.height)
    if inside.sum() < _MIN_POINTS:
        return None
    zp, u, v = z[front][inside], u[inside], v[inside]
    seen = b.depth[v, u]
    has = seen > 0
    if has.sum() < _MIN_POINTS:
        return None
    depth_ok = np.abs(seen[has] - zp[has]) < 0.03 + 0.03 * zp[has]
    grey_a = a.values[front][inside][has] / a.grey_median
    grey_b = b.grey[v[has], u[has]] / b.grey_median
    return float(np.mean(depth_ok & (np.abs(grey_a - grey_b) < 0.2)))


class ConventionCheck:
    """Feed every frame with ``add``; ``problems`` lists what the data shows (sentences)."""

    def __init__(self, stride: int = 8) -> None:
        self.stride = stride
        self.medians: list[float] = []
        self.agreements: list[float] = []
        self._prev: _Sample | None = None

    def add(self, rgb: np.ndarray, depth_m: np.ndarray, intr: Intrinsics, c2w: np.ndarray) -> None:
        valid = depth_m[depth_m > 0]
        if valid.size:
            self.medians.append(float(np.median(valid)))
        grey = rgb.astype(np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)  # (H, W)
        cur = _Sample(depth_m, grey, intr, c2w, self.stride)
        if self._prev is not None:
            a = _agreement(self._prev, cur)
            if a is not None:
                self.agreements.append(a)
        self._prev = cur

    def problems(self) -> list[str]:
        out = []
        if self.medians:
            med = float(np.median(self.medians))
            if med > _MAX_MEDIAN_DEPTH_M:
                out.append(
                    f"the median depth is {med:.4g} m, not an indoor scene: the depth is likely "
                    "in millimetres (or another unit) but labelled metres (32FC1 must be metres, "
                    "16UC1/mono16 millimetres)"
                )
            elif med < _MIN_MEDIAN_DEPTH_M:
                out.append(
                    f"the median depth is {med:.4g} m: the depth is likely metres written as "
                    "16UC1/mono16, which must be millimetres"
                )
        if len(self.agreements) >= _MIN_PAIRS and not out:
            med = float(np.median(self.agreements))
            if med < _MIN_AGREEMENT:
                out.append(
                    f"consecutive frames do not agree: carried by their poses, a median "
                    f"{100 * med:.0f}% of one frame's points land where the next camera saw the "
                    f"same surface (over {len(self.agreements)} pairs; a consistent recording "
                    "has most). The pose is likely inverted (world-to-camera given where "
                    "camera-to-world is meant), its quaternion in (w, x, y, z) order instead of "
                    "(x, y, z, w), or of another frame than the camera's optical frame "
                    "(x right, y down, z forward; see camera_frame)"
                )
        return out

    @property
    def agreement(self) -> float:
        return float(np.median(self.agreements)) if self.agreements else math.nan
