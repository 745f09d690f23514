"""The world's up axis: a rotation of the world that makes it +z (REP 103), written once.

``z`` keeps the world, ``y`` / ``-y`` turn a y-up / y-down world; ``auto`` finds up from the
recording itself, from three kinds of evidence:

1. the floor, from the depth (the measurement up is taken from): the frames' depth, averaged
   over cells (about 64 across an image, at most ``max_range_m`` away), is lifted into the world
   with each cell's surface normal (central differences of the neighbouring cells). The dominant
   normal directions are found (greedy: the direction most normals lie within ``normal_deg`` of,
   its members removed, again). For each direction and its opposite taken as up, the points
   facing up are histogrammed by height; a peak is a plane, refined by least squares over its
   inliers. The floor is the largest plane with almost nothing below it (at most ``max_below``
   of all points more than ``below_m`` under it) and the cameras above it: for a turned
   direction that plane is the farthest wall or the ceiling, which the evidence below rules out;
2. the accelerometer, where the recording has one: gravity's direction in each camera frame,
   turned to the world by that frame's pose (a measurement, good to a few degrees);
3. the cameras: a camera held level has its image +x horizontal whatever its pitch, so up is
   the direction normal to every camera's +x (this needs the tour to turn), signed so that the
   images' +y (down) points below. How far that plane of +x directions can tilt (the residual
   of the fit over the spread along it, as an angle) says how level the cameras are; beyond
   ``max_tilt_deg`` (a camera rolling in place), or when the tour never turns, the cameras
   give only their mean image-down direction, which says where down is to within
   ``select_deg`` and chooses the plane when nothing better does, but refutes nothing.

The floor is the plane chosen by the most precise evidence there is (the accelerometer, else
level cameras, else the mean image-down), within that evidence's tolerance; the accelerometer
and level cameras must each agree with it within their own tolerance. Otherwise ``UpNotFound``
names the candidates and why (the HTTP layer answers 422, the CLI exits 2): up is never guessed.

The tolerances are set by what the sensors can do, not by the recordings: walls are 90° from the
floor, so no evidence may choose beyond 45°; a consumer MEMS accelerometer is off by up to
0.1 g (6°) plus the hand's accelerations, hence 10°; level cameras' estimate is off by about
its tilt, hence three times it, at least 10° (cameras that could tilt more than 15° are not
level: 3 x 15° = 45°); a structured-light sensor's depth error at 4 m is about 5 cm, hence
``below_m`` = 0.1 m. A floor holds at least ``min_floor`` (5%) of the points seen: a smaller
plane is one surface among many (a shelf, a table top), not what the recording stands on.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np

from storage.conventions import Intrinsics
from storage.exceptions import UpNotFound
from storage.sources import Up

__all__ = [
    "DepthEvidence",
    "FloorPlane",
    "UpConfig",
    "UpEstimate",
    "camera_down",
    "find_up",
    "rotation_to_z_up",
    "up_rotation",
]

log = logging.getLogger(__name__)

_Y_UP = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], np.float64)  # (x, y, z) -> (x, -z, y)
_NEG_Y_UP = np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]], np.float64)


@dataclass(frozen=True)
class UpConfig:
    """How ``auto`` samples the depth and what it accepts (see the module docstring)."""

    cells_across: int = 64  # depth averaged over cells, this many across an image
    max_range_m: float = 4.0  # structured-light depth beyond this is too noisy for planes
    max_frames: int = 60  # frames sampled for the depth evidence
    points_per_frame: int = 1500
    normal_deg: float = 10.0  # a point lies on a plane direction when its normal is this close
    inlier_m: float = 0.04  # a point lies on a plane this close to it
    below_m: float = 0.1  # "below the floor": further under it than this (sensor noise at 4 m)
    max_below: float = 0.05  # the floor has at most this fraction of all points below it
    min_floor: float = 0.05  # the floor holds at least this fraction of all points
    accel_deg: float = 10.0  # the accelerometer's tolerance (MEMS offset and hand motion)
    camera_min_deg: float = 10.0  # level cameras' tolerance: max(this, 3 x their tilt)
    max_tilt_deg: float = 15.0  # cameras whose estimate may tilt more are not level (3 x 15 = 45)
    select_deg: float = 45.0  # walls are 90° away: no evidence chooses beyond this
    seed: int = 0


@dataclass
class DepthEvidence:
    """World points and their surface normals from a sample of a recording's frames.

    Frames are offered one by one (``offer``); at most ``cfg.max_frames`` are kept, a uniform
    sample of all offered (reservoir sampling, seeded), so a long recording costs no more.
    """

    cfg: UpConfig = field(default_factory=UpConfig)
    frames_seen: int = field(default=0, init=False)
    _samples: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list, init=False)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(self.cfg.seed)

    def wants(self) -> int | None:
        """The slot the next frame would take (None: it is not sampled); call ``add`` after."""
        i = self.frames_seen
        self.frames_seen += 1
        if i < self.cfg.max_frames:
            return i
        j = int(self._rng.integers(0, i + 1))
        return j if j < self.cfg.max_frames else None

    def add(self, slot: int, depth_m: np.ndarray, intr: Intrinsics, c2w: np.ndarray) -> None:
        """Put a frame's sample in ``slot`` (from ``wants``). depth_m: (H, W) metres, 0 = none;
        c2w: (4, 4) camera-to-world of the optical frame."""
        pts, nrm = _frame_sample(depth_m, intr, c2w, self.cfg, self._rng)
        if slot < len(self._samples):
            self._samples[slot] = (pts, nrm)
        else:
            self._samples.append((pts, nrm))

    def offer(self, depth_m: np.ndarray, intr: Intrinsics, c2w: np.ndarray) -> None:
        """``wants`` then ``add`` when the frame is sampled."""
        slot = self.wants()
        if slot is not None:
            self.add(slot, depth_m, intr, c2w)

    def __len__(self) -> int:
        """The frames sampled."""
        return len(self._samples)

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) world points, (N, 3) their unit normals facing the camera (NaN: none)."""
        if not self._samples:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return (
            np.concatenate([s[0] for s in self._samples]),
            np.concatenate([s[1] for s in self._samples]),
        )


def _frame_sample(
    depth_m: np.ndarray, intr: Intrinsics, c2w: np.ndarray, cfg: UpConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
    """(n, 3) world points and (n, 3) normals of one frame's depth cells (module docstring)."""
    h, w = depth_m.shape
    c = max(1, w // cfg.cells_across)
    hc, wc = h // c, w // c
    d = depth_m[: hc * c, : wc * c].astype(np.float64)
    ok = (d > 0) & (d < cfg.max_range_m) & np.isfinite(d)
    d = np.where(ok, d, 0.0)
    s = d.reshape(hc, c, wc, c).sum(axis=(1, 3))  # (hc, wc) sums over each cell
    k = ok.reshape(hc, c, wc, c).sum(axis=(1, 3))
    z = np.where(k * 2 >= c * c, s / np.maximum(k, 1), np.nan)  # (hc, wc) mean depth, m
    v, u = np.mgrid[0:hc, 0:wc] * c + (c - 1) / 2.0  # cell centres in pixels
    cam = np.stack([(u - intr.cx) / intr.fx * z, (v - intr.cy) / intr.fy * z, z], -1)  # (hc, wc, 3)
    nrm = np.full_like(cam, np.nan)
    du = cam[1:-1, 2:] - cam[1:-1, :-2]  # (hc-2, wc-2, 3) central differences
    dv = cam[2:, 1:-1] - cam[:-2, 1:-1]
    n = np.cross(du, dv)
    n /= np.linalg.norm(n, axis=-1, keepdims=True) + 1e-12
    flip = np.sum(n * cam[1:-1, 1:-1], axis=-1) > 0  # face the camera (at the origin)
    nrm[1:-1, 1:-1] = np.where(flip[..., None], -n, n)
    pts, nrm = cam.reshape(-1, 3), nrm.reshape(-1, 3)  # (hc * wc, 3)
    keep = np.nonzero(np.isfinite(pts[:, 2]))[0]
    if len(keep) > cfg.points_per_frame:
        keep = rng.choice(keep, cfg.points_per_frame, replace=False)
    r, t = c2w[:3, :3], c2w[:3, 3]
    return pts[keep] @ r.T + t, nrm[keep] @ r.T


@dataclass(frozen=True)
class FloorPlane:
    """A plane that would be the floor if ``up`` (unit, world) were up."""

    up: np.ndarray
    height_m: float  # the plane's offset along up
    support: float  # fraction of all points on it
    below: float  # fraction of all points more than below_m under it
    camera_height_m: float  # the cameras' median height above it
    cameras_above: float  # fraction of cameras above it

    def describe(self) -> str:
        return (
            f"plane normal to {_vec(self.up)} holding {self.support:.1%} of the points, "
            f"{self.below:.1%} below it, cameras {self.camera_height_m:.2f} m above"
        )


@dataclass(frozen=True)
class UpEstimate:
    """What ``find_up`` decided: up (unit, world), the floor it stands on, and the evidence."""

    up: np.ndarray
    floor: FloorPlane
    evidence: dict[str, str]


def _vec(v: np.ndarray) -> str:
    return "(" + ", ".join(f"{x:.2f}" for x in v) + ")"


def _angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def camera_down(c2ws: list[np.ndarray]) -> np.ndarray:
    """(3,) unit world direction of down normal to the cameras' +x (or their mean image-down on
    a straight walk)."""
    return _cameras(c2ws)[0]


def _cameras(c2ws: list[np.ndarray]) -> tuple[np.ndarray, float | None, np.ndarray]:
    """Down normal to the cameras' +x, how far that plane of +x directions can tilt in degrees
    (its residual over its spread; None: the tour never turns, and down is the mean image-down),
    and the mean image-down (all unit, world)."""
    right = np.array([c[:3, 0] for c in c2ws])  # (M, 3) image +x in the world
    evals, evecs = np.linalg.eigh(right.T @ right)  # ascending
    mean_down = np.mean([c[:3, 1] for c in c2ws], axis=0)
    mean_down = mean_down / (np.linalg.norm(mean_down) + 1e-12)
    if evals[1] <= 0.01 * evals[2]:  # a straight walk
        return mean_down, None, mean_down
    down = -evecs[:, 0] if np.dot(evecs[:, 0], mean_down) < 0 else evecs[:, 0]
    tilt = math.degrees(math.atan(math.sqrt(max(evals[0], 0.0) / evals[1])))
    return down, tilt, mean_down


def _directions(normals: np.ndarray, cfg: UpConfig, rng: np.random.Generator) -> list[np.ndarray]:
    """Dominant unoriented directions of (N, 3) unit normals, greedy, largest first."""
    n = normals[rng.choice(len(normals), min(len(normals), 20_000), replace=False)]
    cos = math.cos(math.radians(cfg.normal_deg))
    left = np.ones(len(n), bool)
    out: list[np.ndarray] = []
    for _ in range(6):
        idx = np.nonzero(left)[0]
        if len(idx) < 0.02 * len(n):
            break
        cand = n[rng.choice(idx, min(len(idx), 256), replace=False)]  # (K, 3)
        support = (np.abs(n[idx] @ cand.T) > cos).sum(0)
        d = cand[int(np.argmax(support))]
        for _ in range(3):  # mean of the members, signs aligned
            m = n[idx][np.abs(n[idx] @ d) > cos]
            d = (m * np.sign(m @ d)[:, None]).sum(0)
            d /= np.linalg.norm(d)
        members = np.abs(n @ d) > cos
        if (members & left).sum() < 0.02 * len(n):
            break
        out.append(d)
        left &= ~members
    return out


def _floor_for(
    up: np.ndarray, pts: np.ndarray, nrm: np.ndarray, centres: np.ndarray, cfg: UpConfig
) -> FloorPlane | None:
    """The largest plane with almost nothing under it were ``up`` up (else the largest plane,
    which is no floor); None without a plane."""
    cos = math.cos(math.radians(cfg.normal_deg))
    facing = pts[np.nan_to_num(nrm @ up) > cos]  # (F, 3) points of surfaces facing up
    if len(facing) < 0.01 * len(pts):
        return None
    hf = facing @ up
    lo, hi = float(hf.min()), float(hf.max())
    edges = np.arange(lo - cfg.inlier_m, hi + 2 * cfg.inlier_m, cfg.inlier_m / 2)
    counts = np.histogram(hf, edges)[0]
    window = np.convolve(counts, np.ones(4), "same")  # (bins,) points within ~inlier_m
    best: FloorPlane | None = None
    padded = np.concatenate([[0.0], window, [0.0]])
    is_peak = (window >= padded[:-2]) & (window >= padded[2:]) & (window >= 0.01 * len(pts))
    peaks = np.nonzero(is_peak)[0]
    for i in peaks:
        n, off = up, float(edges[i] + cfg.inlier_m / 4)
        for _ in range(3):  # least squares over the inliers, twice refined
            inl = facing[np.abs(facing @ n - off) < cfg.inlier_m]
            if len(inl) < 3:
                break
            mu = inl.mean(0)
            n = np.linalg.svd(inl - mu, full_matrices=False)[2][2]
            n = n if np.dot(n, up) > 0 else -n
            off = float(mu @ n)
        on = np.abs(pts @ n - off) < cfg.inlier_m
        below = float(np.mean(pts @ n - off < -cfg.below_m))
        cam_h = centres @ n - off
        plane = FloorPlane(n, off, float(on.mean()), below, float(np.median(cam_h)),
                           float(np.mean(cam_h > cfg.below_m)))  # fmt: skip
        # the largest with nothing below; without one, the largest (to name in an error)
        ok, best_ok = below <= cfg.max_below, best is not None and best.below <= cfg.max_below
        if best is None or (ok and not best_ok) or (ok == best_ok and plane.support > best.support):
            best = plane
    return best


def find_up(
    c2ws: list[np.ndarray], depth: DepthEvidence, gravity_up: np.ndarray | None = None,
) -> UpEstimate:  # fmt: skip
    """Up from the floor in ``depth``, chosen and checked by the accelerometer (``gravity_up``:
    (K, 3) unit world directions opposite to gravity, one per frame) and the cameras (the module
    docstring); ``UpNotFound`` naming the candidates and why when the evidence is weak or
    disagrees."""
    cfg = depth.cfg
    rng = np.random.default_rng(cfg.seed)
    pts, nrm = depth.arrays()
    centres = np.array([c[:3, 3] for c in c2ws])
    cam_down, tilt, mean_down = _cameras(c2ws)
    evidence: dict[str, str] = {}
    # (name, up, tolerance in degrees), the first chooses the plane
    checks: list[tuple[str, np.ndarray, float]] = []
    if gravity_up is not None and len(gravity_up):
        g = gravity_up.mean(0)
        g = g / np.linalg.norm(g)
        evidence["accelerometer"] = f"{_vec(g)} (mean of {len(gravity_up)} frames)"
        checks.append(("accelerometer", g, cfg.accel_deg))
    if tilt is not None and tilt <= cfg.max_tilt_deg:
        tol = min(cfg.select_deg, max(cfg.camera_min_deg, 3 * tilt))
        evidence["cameras"] = f"{_vec(-cam_down)} (level, to within {tilt:.1f}°)"
        checks.append(("cameras", -cam_down, tol))
    else:
        why = "the tour never turns" if tilt is None else f"they roll: {tilt:.0f}° uncertain"
        evidence["cameras"] = (f"not level ({why}); mean image-up {_vec(-mean_down)}, "
                               f"used only to choose the plane")  # fmt: skip
    # the most precise evidence chooses the plane; without a level one, the mean image-up
    name, prior, tol = checks[0] if checks else ("cameras' image-up", -mean_down, cfg.select_deg)

    def refuse(reason: str, planes: list[FloorPlane]) -> UpNotFound:
        cands = [f"{k} {v}" for k, v in evidence.items()]
        cands += [p.describe() for p in sorted(planes, key=lambda p: -p.support)[:4]]
        if not planes:
            cands.append(f"no plane among {len(pts)} depth points of {len(depth)} frames")
        return UpNotFound(f"up=auto: {reason}; candidates: " + "; ".join(cands))

    if len(pts) == 0 or np.isfinite(nrm[:, 0]).sum() < 100:
        raise refuse(f"no floor found: {len(pts)} depth points in "
                     f"{depth.frames_seen} frames, too few for a plane", [])  # fmt: skip
    planes: list[FloorPlane] = []
    for d in _directions(nrm[np.isfinite(nrm[:, 0])], cfg, rng):
        for up in (d, -d):
            p = _floor_for(up, pts, nrm, centres, cfg)
            if p is not None:
                planes.append(p)
    near = [
        p for p in planes if _angle_deg(p.up, prior) <= tol and p.cameras_above >= 0.95
        and p.below <= cfg.max_below
    ]  # fmt: skip
    if not near:
        raise refuse(f"no floor found: no plane with the cameras above it and nothing below "
                     f"it lies within {tol:.0f}° of the {name}", planes)  # fmt: skip
    floor = max(near, key=lambda p: p.support)
    if floor.support < cfg.min_floor:
        raise refuse(f"no floor found: the largest horizontal plane has {floor.support:.1%} of "
                     f"the points (at least {cfg.min_floor:.0%} needed)", planes)  # fmt: skip
    for other, v, t in checks[1:]:
        a = _angle_deg(floor.up, v)
        if a > t:
            raise refuse(f"the floor and the {other} disagree by {a:.0f}° (at most {t:.0f}°)",
                         planes)  # fmt: skip
    evidence["floor"] = floor.describe()
    log.info("up=auto: up %s from the floor (%s); %s", _vec(floor.up), floor.describe(),
             "; ".join(f"{k} {v}" for k, v in evidence.items() if k != "floor"))  # fmt: skip
    return UpEstimate(floor.up, floor, evidence)


def rotation_to_z_up(down: np.ndarray) -> np.ndarray:
    """(3, 3) the smallest rotation taking the world direction ``down`` to -z."""
    target = np.array([0.0, 0.0, -1.0])
    v, c = np.cross(down, target), float(np.dot(down, target))
    if np.linalg.norm(v) < 1e-9:
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx / (1 + c)


def up_rotation(
    up: Up | str, c2ws: list[np.ndarray], depth: DepthEvidence | None = None,
    gravity_up: np.ndarray | None = None,
) -> np.ndarray:  # fmt: skip
    """(3, 3) world rotation making +z up (see the module docstring); ``auto`` needs ``depth``."""
    up = Up(up)
    if up is Up.Z:
        return np.eye(3)
    if up is Up.Y:
        return _Y_UP.copy()
    if up is Up.NEG_Y:
        return _NEG_Y_UP.copy()
    if depth is None or not c2ws:
        raise UpNotFound("up=auto: no frames with depth to find the floor in")
    est = find_up(c2ws, depth, gravity_up)
    return rotation_to_z_up(-est.up)
