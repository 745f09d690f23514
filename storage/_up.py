"""The world's up axis: a rotation of the world that makes it +z (REP 103), written once.

``z`` keeps the world, ``y`` / ``-y`` turn a y-up / y-down world; ``auto`` estimates up:

1. from the cameras: a level camera's image +x is horizontal whatever its pitch, so up is the
   direction normal to every camera's +x (this needs the tour to turn; on a straight walk the
   mean image-down direction is taken), its sign putting the images' +y (down) below;
2. then, when depth points are given (world points of the lower half of the images), from the
   floor: the plane found by RANSAC with the most points among those whose normal is within 30°
   of the cameras' estimate and that lies below the cameras; its least-squares normal is up.
   Without such a plane (no floor in view) the camera estimate stands.

The TUM importer uses the cameras alone (it writes frames as it reads them); the MCAP ingest
uses both.
"""

from __future__ import annotations

import numpy as np

from storage.sources import Up

__all__ = ["camera_down", "floor_down", "rotation_to_z_up", "up_rotation"]

_Y_UP = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # (x, y, z) -> (x, -z, y)
_NEG_Y_UP = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64)


def camera_down(c2ws: list[np.ndarray]) -> np.ndarray:
    """(3,) unit world direction of down from the cameras' orientations (step 1 above)."""
    right = np.array([c[:3, 0] for c in c2ws])
    evals, evecs = np.linalg.eigh(right.T @ right)
    mean_down = np.mean([c[:3, 1] for c in c2ws], axis=0)
    if evals[1] > 0.01 * evals[2]:
        down = -evecs[:, 0] if np.dot(evecs[:, 0], mean_down) < 0 else evecs[:, 0]
    else:  # a straight walk: the mean down direction
        down = mean_down
    return down / np.linalg.norm(down)


def floor_down(
    points: np.ndarray, prior_down: np.ndarray, centres: np.ndarray, *, iters: int = 300,
    inlier_m: float = 0.03, max_angle_deg: float = 30.0, seed: int = 0,
) -> np.ndarray | None:  # fmt: skip
    """(3,) unit down direction normal to the floor seen in ``points`` (N, 3), or None.

    centres: (M, 3) camera positions (the floor lies below them along ``prior_down``).
    """
    if len(points) < 100:
        return None
    rng = np.random.default_rng(seed)
    cos_max = np.cos(np.radians(max_angle_deg))
    below = float(np.median(centres @ prior_down))
    best, best_n = None, 0
    for _ in range(iters):
        a, b, c = points[rng.choice(len(points), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-9:
            continue
        n = n / norm
        if np.dot(n, prior_down) < 0:
            n = -n
        if np.dot(n, prior_down) < cos_max or np.dot(a, n) < below:  # steep, or above cameras
            continue
        inl = np.abs(points @ n - np.dot(a, n)) < inlier_m
        if inl.sum() > best_n:
            best, best_n = inl, int(inl.sum())
    if best is None or best_n < 0.1 * len(points):
        return None
    p = points[best]
    _, _, vt = np.linalg.svd(p - p.mean(0), full_matrices=False)
    n = vt[2]
    return n if np.dot(n, prior_down) > 0 else -n


def rotation_to_z_up(down: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking the world direction ``down`` to -z."""
    target = np.array([0.0, 0.0, -1.0])
    v, c = np.cross(down, target), float(np.dot(down, target))
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def up_rotation(
    up: Up | str, c2ws: list[np.ndarray], floor_points: np.ndarray | None = None
) -> np.ndarray:
    """(3, 3) world rotation making +z up (see the module docstring)."""
    up = Up(up)
    if up is Up.Z:
        return np.eye(3)
    if up is Up.Y:
        return _Y_UP.copy()
    if up is Up.NEG_Y:
        return _NEG_Y_UP.copy()
    down = camera_down(c2ws)
    if floor_points is not None:
        centres = np.array([c[:3, 3] for c in c2ws])
        floor = floor_down(floor_points, down, centres)
        if floor is not None:
            down = floor
    return rotation_to_z_up(down)
