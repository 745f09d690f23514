"""Rotation helpers for poses on the wire: quaternions in Foxglove's (x, y, z, w) order."""

from __future__ import annotations

import numpy as np

__all__ = ["interpolate_pose", "matrix_to_quaternion", "pose_matrix", "quaternion_to_matrix"]


def matrix_to_quaternion(rot: np.ndarray) -> np.ndarray:
    """Unit quaternion (4,) float64 (x, y, z, w), w >= 0, of a (3, 3) rotation matrix."""
    m = np.asarray(rot, np.float64)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    # Shepperd: divide by the largest of the four candidates for numerical stability
    if tr > max(m[0, 0], m[1, 1], m[2, 2]):
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [(m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, s / 4]
    elif m[0, 0] >= m[1, 1] and m[0, 0] >= m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = [s / 4, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s, (m[2, 1] - m[1, 2]) / s]
    elif m[1, 1] >= m[2, 2]:
        s = 2.0 * np.sqrt(1.0 - m[0, 0] + m[1, 1] - m[2, 2])
        q = [(m[0, 1] + m[1, 0]) / s, s / 4, (m[1, 2] + m[2, 1]) / s, (m[0, 2] - m[2, 0]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 - m[0, 0] - m[1, 1] + m[2, 2])
        q = [(m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, s / 4, (m[1, 0] - m[0, 1]) / s]
    quat = np.asarray(q, np.float64)
    quat /= np.linalg.norm(quat)
    return -quat if quat[3] < 0 else quat


def quaternion_to_matrix(quat: np.ndarray) -> np.ndarray:
    """(3, 3) float64 rotation of a quaternion (x, y, z, w); normalised first.

    Raises ValueError for a quaternion of (near) zero norm.
    """
    q = np.asarray(quat, np.float64)
    n = float(np.linalg.norm(q))
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has no direction")
    x, y, z, w = q / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def pose_matrix(translation: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """(4, 4) float64 rigid transform from a translation (3,) and a quaternion (x, y, z, w)."""
    t = np.eye(4)
    t[:3, :3] = quaternion_to_matrix(quat)
    t[:3, 3] = np.asarray(translation, np.float64)
    return t


def _slerp(q0: np.ndarray, q1: np.ndarray, a: float) -> np.ndarray:
    q0 = q0 / np.linalg.norm(q0)
    q1 = q1 / np.linalg.norm(q1)
    dot = float(np.dot(q0, q1))
    if dot < 0:  # take the short way round
        q1, dot = -q1, -dot
    if dot > 0.9995:  # nearly parallel: lerp is exact enough and stable
        q = q0 + a * (q1 - q0)
        return q / np.linalg.norm(q)
    theta = np.arccos(dot)
    return (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)


def interpolate_pose(
    t0: np.ndarray, q0: np.ndarray, t1: np.ndarray, q1: np.ndarray, a: float
) -> np.ndarray:
    """(4, 4) pose a fraction ``a`` in [0, 1] of the way from (t0, q0) to (t1, q1).

    Translation is interpolated linearly, rotation by slerp.
    """
    t = (1 - a) * np.asarray(t0, np.float64) + a * np.asarray(t1, np.float64)
    return pose_matrix(t, _slerp(np.asarray(q0, np.float64), np.asarray(q1, np.float64), a))
