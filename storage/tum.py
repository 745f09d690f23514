"""TUM RGB-D sequences (Sturm et al. 2012) to tours, with the paper's preprocessing.

A sequence folder holds ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` lines, ``#``
comments), the PNGs they name (depth 16-bit, metres x 5000) and ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``: the colour camera's optical frame in the world). Each colour
frame is paired with the nearest depth frame within ``max_dt`` seconds, its pose interpolated
at its stamp (linear position, slerp rotation; none when the ground truth has a gap over
``max_pose_gap`` s around it); then every ``every``-th pair is kept, blurry frames (variance of
the Laplacian below ``blur_threshold``) dropped, and valid depth eroded by a disc of
``erode_px`` pixels (depth edges are unreliable). The world's up axis is made +z: ``up="z"``
keeps the poses, ``"y"`` / ``"-y"`` turn a y-up / y-down world, ``"auto"`` finds up as the direction
normal to every camera's image +x (horizontal for a camera without roll, whatever its pitch;
the tour must turn), for held or robot-mounted cameras that stay level (``storage._up``, which
the MCAP ingest refines with the floor plane).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from storage._geometry import interpolate_pose, quaternion_to_matrix
from storage._up import up_rotation
from storage.conventions import Intrinsics
from storage.tourfile import TourFrame, TourWriter

__all__ = ["CAMERAS", "TumOptions", "import_tum", "parse_camera", "quat_to_matrix"]

CAMERAS = {  # fx, fy, cx, cy of the TUM Kinects (the dataset's page)
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
DEPTH_SCALE = 5000.0


@dataclass(frozen=True)
class TumOptions:
    camera: tuple[float, float, float, float] = CAMERAS["fr1"]
    every: int = 10
    blur_threshold: float = 100.0
    max_dt: float = 0.02
    erode_px: int = 20
    max_pose_gap: float = 0.1
    up: str = "z"

    def __post_init__(self) -> None:
        if self.up not in ("z", "y", "-y", "auto"):
            raise ValueError(f"up must be z, y, -y or auto, not {self.up!r}")
        if self.every < 1 or self.erode_px < 0 or self.max_dt <= 0 or self.blur_threshold < 0:
            raise ValueError("every >= 1, erode_px >= 0, max_dt > 0, blur_threshold >= 0")


@dataclass
class TumSummary:
    frames_read: int = 0  # colour frames listed
    kept: int = 0
    dropped_association: int = 0  # no depth within max_dt
    dropped_pose: int = 0  # no ground truth around the stamp
    dropped_blur: int = 0
    dropped_every: int = 0
    notes: list[str] = field(default_factory=list)


def parse_camera(text: str) -> tuple[float, float, float, float]:
    """``fr1``/``fr2``/``fr3`` or ``FX,FY,CX,CY``; ValueError naming the problem."""
    if text in CAMERAS:
        return CAMERAS[text]
    parts = text.split(",")
    try:
        vals = tuple(float(p) for p in parts)
    except ValueError:
        vals = ()
    if len(vals) != 4 or not all(math.isfinite(v) and v > 0 for v in vals):
        raise ValueError(f"camera {text!r}: expected fr1, fr2, fr3 or FX,FY,CX,CY (positive)")
    return vals  # type: ignore[return-value]


def _list(path: Path) -> list[tuple[float, list[str]]]:
    if not path.is_file():
        raise FileNotFoundError(f"{path} is missing: not a TUM RGB-D sequence folder")
    out = []
    for n, line in enumerate(path.read_text().splitlines(), start=1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        fields = line.split()
        try:
            out.append((float(fields[0]), fields[1:]))
        except (ValueError, IndexError):
            raise ValueError(f"{path}:{n}: cannot read {line!r}") from None
    return out


def quat_to_matrix(qx: float, qy: float, qz: float, qw: float) -> np.ndarray:
    """(3, 3) rotation of a TUM quaternion; ValueError when it is far from unit norm."""
    q = np.array([qx, qy, qz, qw], np.float64)
    if not 0.5 < np.linalg.norm(q) < 1.5:
        raise ValueError(f"quaternion (x, y, z, w) = {(qx, qy, qz, qw)} is not a rotation")
    return quaternion_to_matrix(q)


class _Trajectory:
    def __init__(self, rows: list[tuple[float, list[str]]], path: Path) -> None:
        if not rows:
            raise ValueError(f"{path} holds no poses")
        self.t = np.array([r[0] for r in rows])
        try:
            vals = np.array([[float(v) for v in r[1][:7]] for r in rows])
        except ValueError:
            raise ValueError(f"{path}: poses must be 'timestamp tx ty tz qx qy qz qw'") from None
        if vals.shape[1] != 7:
            raise ValueError(f"{path}: poses must be 'timestamp tx ty tz qx qy qz qw'")
        order = np.argsort(self.t)
        self.t, self.p = self.t[order], vals[order, :3]
        q = vals[order, 3:]  # x, y, z, w
        self.q = q / np.linalg.norm(q, axis=1, keepdims=True)

    def at(self, t: float, max_gap: float) -> np.ndarray | None:
        i = int(np.searchsorted(self.t, t))
        if i < len(self.t) and abs(self.t[i] - t) < 1e-6:  # a pose at that very stamp
            i0 = i1 = i
            a = 0.0
        elif i == 0 or i == len(self.t):
            k = 0 if i == 0 else len(self.t) - 1
            if abs(self.t[k] - t) > 1e-3:
                return None
            i0 = i1 = k
            a = 0.0
        else:
            i0, i1 = i - 1, i
            if self.t[i1] - self.t[i0] > max_gap:
                return None
            a = (t - self.t[i0]) / (self.t[i1] - self.t[i0])
        return interpolate_pose(self.p[i0], self.q[i0], self.p[i1], self.q[i1], a)


def _up_rotation(up: str, c2ws: list[np.ndarray]) -> np.ndarray:
    """(4, 4) world rotation making +z up, from the cameras alone (``storage._up``)."""
    r = np.eye(4)
    r[:3, :3] = up_rotation(up, c2ws)
    return r


def import_tum(
    folder: str | Path, out: str | Path, opts: TumOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> TumSummary:  # fmt: skip
    """Write the sequence in ``folder`` as a tour file ``out``; returns what was kept and why
    frames were dropped."""
    opts, folder = opts or TumOptions(), Path(folder)
    rgb = _list(folder / "rgb.txt")
    depth = _list(folder / "depth.txt")
    traj = _Trajectory(_list(folder / "groundtruth.txt"), folder / "groundtruth.txt")
    s = TumSummary(frames_read=len(rgb))
    if not depth:
        raise ValueError(f"{folder / 'depth.txt'} lists no depth images")
    dt = np.array([d[0] for d in depth])
    pairs = []
    for t, names in rgb:
        j = int(np.argmin(np.abs(dt - t)))
        if abs(dt[j] - t) > opts.max_dt:
            s.dropped_association += 1
            continue
        c2w = traj.at(t, opts.max_pose_gap)
        if c2w is None:
            s.dropped_pose += 1
            continue
        pairs.append((t, names[0], depth[j][1][0], c2w))
    picked = pairs[:: opts.every]
    s.dropped_every = len(pairs) - len(picked)
    up = _up_rotation(opts.up, [p[3] for p in picked]) if picked else np.eye(4)
    disc = None
    if opts.erode_px:
        k = 2 * opts.erode_px + 1
        disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    fx, fy, cx, cy = opts.camera
    with TourWriter(out) as w:
        for i, (t, rgb_name, depth_name, c2w) in enumerate(picked):
            if progress is not None:
                progress(i + 1, len(picked))
            bgr = cv2.imread(str(folder / rgb_name), cv2.IMREAD_COLOR)
            raw = cv2.imread(str(folder / depth_name), cv2.IMREAD_UNCHANGED)
            if bgr is None or raw is None:
                raise ValueError(f"cannot read {folder / rgb_name} or {folder / depth_name}")
            if raw.dtype != np.uint16 or raw.ndim != 2:
                raise ValueError(f"{folder / depth_name}: depth must be 16-bit one-channel PNG")
            if raw.shape != bgr.shape[:2]:
                raise ValueError(f"{rgb_name} and {depth_name} differ in size")
            gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            if cv2.Laplacian(gray, cv2.CV_64F).var() < opts.blur_threshold:
                s.dropped_blur += 1
                continue
            d = raw.astype(np.float32) / DEPTH_SCALE
            if disc is not None:
                valid = cv2.erode((raw > 0).astype(np.uint8), disc, borderValue=1)
                d[valid == 0] = 0.0
            h, wd = raw.shape
            w.write_frame(TourFrame(
                index=s.kept, stamp_ns=round(t * 1e9), rgb=bgr[..., ::-1].copy(), depth_m=d,
                intr=Intrinsics(fx, fy, cx, cy, wd, h), c2w=up @ c2w,
            ))  # fmt: skip
            s.kept += 1
    if not s.kept:
        s.notes.append("no frame kept: check --max-dt, --blur-threshold and the ground truth")
    return s
