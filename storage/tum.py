"""TUM RGB-D sequences (Sturm et al. 2012) to tours, with the paper's preprocessing.

A sequence folder holds ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` lines, ``#``
comments), the PNGs they name (depth 16-bit, metres x 5000) and ``groundtruth.txt``
(``timestamp tx ty tz qx qy qz qw``: the colour camera's optical frame in the world). Each colour
frame is paired with the nearest depth frame within ``max_dt`` seconds, its pose interpolated
at its stamp (linear position, slerp rotation; none when the ground truth has a gap over
``max_pose_gap`` s around it); then every ``every``-th pair is kept, blurry frames (variance of
the Laplacian below ``blur_threshold``) dropped, and valid depth eroded by a disc of
``erode_px`` pixels (depth edges are unreliable). The world's up axis is made +z: ``up="z"``
keeps the poses, ``"y"`` / ``"-y"`` turn a y-up / y-down world, ``"auto"`` finds the floor in the
depth of a first pass over a sample of the kept frames, chosen and checked by the cameras and by
the Kinect's accelerometer where the folder has ``accelerometer.txt`` (``storage._up``; an
``UpNotFound`` naming the candidates when the evidence is weak or disagrees).

``accelerometer.txt`` (``timestamp ax ay az``, m/s²) is the specific force (up at rest) in the
Kinect's accelerometer frame, whose axes are the optical frame's -x, -y and +z: found from
``rgbd_dataset_freiburg1_rpy``, where gravity so turned by the ground-truth poses lies 3.7° from
the motion-capture +z over 239 frames (mean resultant length 0.994), and every other of the 48
signed axis permutations 63° or more from it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from storage._geometry import interpolate_pose, quaternion_to_matrix
from storage._up import DepthEvidence, UpEstimate, find_up, rotation_to_z_up, up_rotation
from storage.conventions import Intrinsics
from storage.exceptions import UpNotFound
from storage.tourfile import TourFrame, TourWriter

__all__ = [
    "CAMERAS", "TumOptions", "estimate_up", "import_tum", "parse_camera", "quat_to_matrix",
]  # fmt: skip

CAMERAS = {  # fx, fy, cx, cy of the TUM Kinects (the dataset's page)
    "fr1": (517.3, 516.5, 318.6, 255.3),
    "fr2": (520.9, 521.0, 325.1, 249.7),
    "fr3": (535.4, 539.2, 320.1, 247.6),
}
DEPTH_SCALE = 5000.0
ACCEL_AXES = np.array([-1.0, -1.0, 1.0])  # the accelerometer's axes in the optical frame
G = 9.81  # m/s²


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
    up_axis: list[float] | None = None  # up=auto: the up found, in the sequence's world
    up_evidence: dict[str, str] = field(default_factory=dict)  # up=auto: what it rests on
    floor_z_m: float | None = None  # up=auto: the floor's height in the tour's world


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


def _depth(folder: Path, name: str, disc: np.ndarray | None) -> np.ndarray:
    """(H, W) float32 metres of a depth PNG, 0 where none (eroded by ``disc``)."""
    raw = cv2.imread(str(folder / name), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError(f"cannot read {folder / name}")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"{folder / name}: depth must be 16-bit one-channel PNG")
    d = raw.astype(np.float32) / DEPTH_SCALE
    if disc is not None:
        valid = cv2.erode((raw > 0).astype(np.uint8), disc, borderValue=1)
        d[valid == 0] = 0.0
    return d


def _gravity_up(folder: Path, picked: list, max_dt: float) -> np.ndarray | None:
    """(K, 3) unit world up measured by the accelerometer at the picked frames (the module
    docstring), None without ``accelerometer.txt``; readings far from 1 g (the camera
    accelerating) are left out."""
    path = folder / "accelerometer.txt"
    if not path.is_file():
        return None
    rows = _list(path)
    try:
        acc = np.array([[float(v) for v in r[1][:3]] for r in rows], np.float64)  # (A, 3)
    except ValueError:
        raise ValueError(f"{path}: readings must be 'timestamp ax ay az'") from None
    if not len(acc) or acc.shape[1] != 3:
        raise ValueError(f"{path}: readings must be 'timestamp ax ay az'")
    t = np.array([r[0] for r in rows])
    out = []
    for stamp, _, _, c2w in picked:
        j = int(np.argmin(np.abs(t - stamp)))
        a = acc[j] * ACCEL_AXES
        norm = float(np.linalg.norm(a))
        if abs(t[j] - stamp) <= max_dt and 0.8 * G < norm < 1.2 * G:
            out.append(c2w[:3, :3] @ (a / norm))
    return np.array(out) if out else None


def _find_up(folder: Path, opts: TumOptions, picked: list, disc: np.ndarray | None) -> UpEstimate:
    """``storage._up.find_up`` over a sample of the picked frames' depth and the accelerometer."""
    fx, fy, cx, cy = opts.camera
    depth = DepthEvidence()
    sample = np.linspace(0, len(picked) - 1, min(len(picked), depth.cfg.max_frames))
    for k in np.unique(sample.round().astype(int)):
        d = _depth(folder, picked[k][2], disc)
        h, w = d.shape
        depth.offer(d, Intrinsics(fx, fy, cx, cy, w, h), picked[k][3])
    return find_up([p[3] for p in picked], depth, _gravity_up(folder, picked, opts.max_dt))


def _pick(
    folder: Path, opts: TumOptions, s: TumSummary
) -> list[tuple[float, str, str, np.ndarray]]:
    """(stamp s, colour file, depth file, (4, 4) c2w) of the frames kept before the blur test."""
    rgb = _list(folder / "rgb.txt")
    depth = _list(folder / "depth.txt")
    traj = _Trajectory(_list(folder / "groundtruth.txt"), folder / "groundtruth.txt")
    s.frames_read = len(rgb)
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
    return picked


def _disc(opts: TumOptions) -> np.ndarray | None:
    if not opts.erode_px:
        return None
    k = 2 * opts.erode_px + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))


def estimate_up(folder: str | Path, opts: TumOptions | None = None) -> UpEstimate:
    """What ``up="auto"`` finds for the sequence in ``folder`` (its world's up, the floor and the
    evidence), without writing a tour; ``UpNotFound`` as ``import_tum`` raises it."""
    opts, folder = opts or TumOptions(), Path(folder)
    picked = _pick(folder, opts, TumSummary())
    if not picked:
        raise UpNotFound("up=auto: no frame with depth and a pose to find the floor in")
    return _find_up(folder, opts, picked, _disc(opts))


def import_tum(
    folder: str | Path, out: str | Path, opts: TumOptions | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> TumSummary:  # fmt: skip
    """Write the sequence in ``folder`` as a tour file ``out``; returns what was kept and why
    frames were dropped (and, for ``up="auto"``, the up found and its evidence)."""
    opts, folder = opts or TumOptions(), Path(folder)
    s = TumSummary()
    picked = _pick(folder, opts, s)
    disc = _disc(opts)
    up = np.eye(4)
    if picked and opts.up == "auto":
        est = _find_up(folder, opts, picked, disc)
        s.up_axis = [round(float(v), 4) for v in est.up]
        s.up_evidence = est.evidence
        s.floor_z_m = round(est.floor.height_m, 4)
        up[:3, :3] = rotation_to_z_up(-est.up)
    elif picked:
        up[:3, :3] = up_rotation(opts.up, [p[3] for p in picked])
    fx, fy, cx, cy = opts.camera
    with TourWriter(out) as w:
        for i, (t, rgb_name, depth_name, c2w) in enumerate(picked):
            if progress is not None:
                progress(i + 1, len(picked))
            bgr = cv2.imread(str(folder / rgb_name), cv2.IMREAD_COLOR)
            if bgr is None:
                raise ValueError(f"cannot read {folder / rgb_name}")
            d = _depth(folder, depth_name, disc)
            if d.shape != bgr.shape[:2]:
                raise ValueError(f"{rgb_name} and {depth_name} differ in size")
            gray = cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY)
            if cv2.Laplacian(gray, cv2.CV_64F).var() < opts.blur_threshold:
                s.dropped_blur += 1
                continue
            h, wd = d.shape
            w.write_frame(TourFrame(
                index=s.kept, stamp_ns=round(t * 1e9), rgb=bgr[..., ::-1].copy(), depth_m=d,
                intr=Intrinsics(fx, fy, cx, cy, wd, h), c2w=up @ c2w,
            ))  # fmt: skip
            s.kept += 1
    if not s.kept:
        s.notes.append("no frame kept: check --max-dt, --blur-threshold and the ground truth")
    return s
