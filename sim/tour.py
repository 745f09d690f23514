"""Coverage tours through a furnished house, built from the paper's actions.

The agent moves forward ``step_m`` (10 cm) or turns ``turn_deg`` (9 degrees) per step. The tour
visits the rooms in depth-first order over the door graph; in each room it walks to a few
viewpoints far from obstacles and looks all around at each. Paths are A* on a 5 cm walkable grid
that keeps the agent's radius clear of walls and furniture.

The camera rides on the walker as ``CameraConfig`` says: by default at 1.5 m, pitched 15 degrees
down, never rolled; ``Motion.HANDHELD`` and ``Motion.ROBOT`` are presets for a hand-held camera
(1.2-1.7 m, wobbling in pitch and roll) and a robot's (0.3-1 m, level).
"""

from __future__ import annotations

import enum
import heapq
import itertools
import math
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from sim.house import House, Rect
from sim.placement import AGENT_RADIUS_M, Placement

__all__ = [
    "Action",
    "CameraConfig",
    "Motion",
    "Pose2D",
    "TourConfig",
    "WalkableGrid",
    "camera_config",
    "camera_pose",
    "camera_poses",
    "camera_track",
    "parse_range",
    "plan_tour",
]

GRID_M = 0.05
COLLISION_RADIUS_M = 0.12  # the walker's body; paths are planned with AGENT_RADIUS_M
MAX_LEG_M = 0.6  # the walker re-aims at least this often


class Action(enum.Enum):
    FORWARD = "forward"
    LEFT = "turn_left"
    RIGHT = "turn_right"


class Motion(enum.Enum):
    """How the camera is carried: ``CameraConfig.preset``."""

    LEVEL = "level"  # 1.5 m, 15 degrees down, no roll: the tours as they have always been
    HANDHELD = "handheld"
    ROBOT = "robot"


def _check_range(name: str, r: tuple[float, float], lo: float, hi: float) -> None:
    if len(r) != 2 or not lo <= r[0] <= r[1] <= hi:
        raise ValueError(f"{name} must be (low, high) with {lo} <= low <= high <= {hi}, got {r}")


@dataclass(frozen=True)
class CameraConfig:
    """Where the camera rides: height above the floor (m), pitch (degrees down), roll (degrees,
    positive turns image right toward world down).

    Each tour draws a base height, pitch and roll uniformly from the ranges; a wobble (an AR(1)
    process per quantity with the given standard deviation and a correlation length of
    ``wobble_steps`` steps) then moves them along the tour, clipped to the ranges. Degenerate
    ranges and no wobble, the default, draw nothing.
    """

    height_m: tuple[float, float] = (1.5, 1.5)
    pitch_deg: tuple[float, float] = (15.0, 15.0)
    roll_deg: tuple[float, float] = (0.0, 0.0)
    wobble_height_m: float = 0.0
    wobble_pitch_deg: float = 0.0
    wobble_roll_deg: float = 0.0
    wobble_steps: float = 15.0

    def __post_init__(self) -> None:
        _check_range("height_m", self.height_m, 0.05, 3.0)
        _check_range("pitch_deg", self.pitch_deg, -89.0, 89.0)
        _check_range("roll_deg", self.roll_deg, -89.0, 89.0)
        wobble = (self.wobble_height_m, self.wobble_pitch_deg, self.wobble_roll_deg)
        if min(wobble) < 0 or self.wobble_steps < 1:
            raise ValueError(
                f"wobbles must be >= 0 and wobble_steps >= 1, got {wobble}, {self.wobble_steps}"
            )

    @property
    def fixed(self) -> bool:
        """True when every frame has the same height, pitch and roll (nothing is drawn)."""
        ranges = (self.height_m, self.pitch_deg, self.roll_deg)
        wobble = (self.wobble_height_m, self.wobble_pitch_deg, self.wobble_roll_deg)
        return all(lo == hi for lo, hi in ranges) and not any(wobble)

    @classmethod
    def preset(cls, motion: Motion | str) -> CameraConfig:
        """LEVEL: today's tours. HANDHELD: 1.2-1.7 m, 5-35 degrees down, roll within 10
        degrees, wobbling (3 cm, 4 degrees pitch, 3 degrees roll). ROBOT: 0.3-1 m, 0-15 degrees
        down, level (no roll, no wobble)."""
        motion = Motion(motion)
        if motion is Motion.HANDHELD:
            return cls((1.2, 1.7), (5.0, 35.0), (-10.0, 10.0), 0.03, 4.0, 3.0)
        if motion is Motion.ROBOT:
            return cls((0.3, 1.0), (0.0, 15.0), (0.0, 0.0))
        return cls()


def parse_range(text: str, name: str) -> tuple[float, float]:
    """``"1.5"`` -> (1.5, 1.5), ``"0.3,1.0"`` -> (0.3, 1.0); ValueError naming ``name``."""
    try:
        parts = [float(v) for v in text.split(",")]
    except ValueError:
        parts = []
    if len(parts) not in (1, 2):
        raise ValueError(f"{name} must be a number or LOW,HIGH, got {text!r}")
    return (parts[0], parts[-1])


def camera_config(
    motion: Motion | str = Motion.LEVEL,
    height_m: tuple[float, float] | None = None,
    pitch_deg: tuple[float, float] | None = None,
    roll_deg: tuple[float, float] | None = None,
) -> CameraConfig:
    """The ``motion`` preset with the ranges given replaced (ValueError for impossible ones)."""
    cam = CameraConfig.preset(motion)
    given = {"height_m": height_m, "pitch_deg": pitch_deg, "roll_deg": roll_deg}
    return replace(cam, **{k: v for k, v in given.items() if v is not None})


@dataclass(frozen=True)
class TourConfig:
    step_m: float = 0.10
    turn_deg: float = 9.0
    camera: CameraConfig = field(default_factory=CameraConfig)
    jitter: bool = False  # small head jitter (pitch, roll, height), independent per frame
    jitter_deg: float = 1.0
    jitter_m: float = 0.01
    m2_per_viewpoint: float = 4.5
    min_viewpoints: int = 20  # per house: keeps tours at about 1,000 to 3,000 steps
    max_viewpoints: int = 44
    max_viewpoints_per_room: int = 10
    max_steps: int = 3000
    viewpoint_spacing_m: float = 1.0


@dataclass(frozen=True)
class Pose2D:
    """Agent position (world metres) and heading (radians, 0 = +x, counter-clockwise)."""

    x: float
    y: float
    heading: float


class WalkableGrid:
    """Where the agent's centre may be: rooms and door openings minus inflated furniture."""

    def __init__(self, house: House, placements: list[Placement], radius_m: float) -> None:
        self.cols = int(math.ceil(house.width / GRID_M)) + 1
        self.rows = int(math.ceil(house.depth / GRID_M)) + 1
        free = np.zeros((self.rows, self.cols), np.uint8)
        t2 = house.config.wall_thickness_m / 2
        for room in house.rooms:
            self._fill(free, room.rect.shrink(t2 + radius_m), 1)
        for d in house.doors:
            reach = t2 + radius_m + 2 * GRID_M
            if d.axis == "x":
                r = Rect(d.c - reach, d.lo + radius_m, d.c + reach, d.hi - radius_m)
            else:
                r = Rect(d.lo + radius_m, d.c - reach, d.hi - radius_m, d.c + reach)
            self._fill(free, r, 1)
        for p in placements:
            fp = p.footprint
            if p.z > 1.2:  # wall-hung high enough to walk under
                continue
            self._fill(
                free,
                Rect(fp.x0 - radius_m, fp.y0 - radius_m, fp.x1 + radius_m, fp.y1 + radius_m),
                0,
            )
        self.free = free.astype(bool)
        # clearance in metres, for paths that keep away from obstacles
        self.clearance = cv2.distanceTransform(free, cv2.DIST_L2, 5) * GRID_M

    def _fill(self, grid: np.ndarray, r: Rect, value: int) -> None:
        r0, c0 = self.cell(r.x0, r.y0)
        r1, c1 = self.cell(r.x1, r.y1)
        if r1 >= r0 and c1 >= c0:
            grid[max(r0, 0) : r1 + 1, max(c0, 0) : c1 + 1] = value

    def cell(self, x: float, y: float) -> tuple[int, int]:
        return int(round(y / GRID_M)), int(round(x / GRID_M))

    def point(self, r: int, c: int) -> tuple[float, float]:
        return c * GRID_M, r * GRID_M

    def is_free(self, x: float, y: float) -> bool:
        r, c = self.cell(x, y)
        return 0 <= r < self.rows and 0 <= c < self.cols and bool(self.free[r, c])

    def nearest_free(self, x: float, y: float) -> tuple[int, int]:
        rs, cs = np.nonzero(self.free)
        r, c = self.cell(x, y)
        k = int(np.argmin((rs - r) ** 2 + (cs - c) ** 2))
        return int(rs[k]), int(cs[k])

    def astar(self, start: tuple[int, int], goal: tuple[int, int]) -> list[tuple[int, int]] | None:
        """8-connected A* with a penalty near obstacles; None when unreachable."""
        cols = self.cols
        free = self.free
        penalty = 1.0 + 2.0 * np.clip(0.4 - self.clearance, 0, None) / 0.4
        g = {start: 0.0}
        came: dict[tuple[int, int], tuple[int, int]] = {}
        gr, gc = goal
        heap = [(0.0, start)]
        steps = (
            (1, 0, 1.0),
            (-1, 0, 1.0),
            (0, 1, 1.0),
            (0, -1, 1.0),
            (1, 1, 1.414),
            (1, -1, 1.414),
            (-1, 1, 1.414),
            (-1, -1, 1.414),
        )
        while heap:
            _, cur = heapq.heappop(heap)
            if cur == goal:
                path = [cur]
                while cur in came:
                    cur = came[cur]
                    path.append(cur)
                return path[::-1]
            r, c = cur
            base = g[cur]
            for dr, dc, cost in steps:
                nr, nc = r + dr, c + dc
                if not (0 <= nr < self.rows and 0 <= nc < cols) or not free[nr, nc]:
                    continue
                ng = base + cost * penalty[nr, nc]
                if ng < g.get((nr, nc), math.inf):
                    g[(nr, nc)] = ng
                    came[(nr, nc)] = cur
                    h = math.hypot(nr - gr, nc - gc)
                    heapq.heappush(heap, (ng + h, (nr, nc)))
        return None

    def line_free(self, a: tuple[int, int], b: tuple[int, int]) -> bool:
        n = int(max(abs(a[0] - b[0]), abs(a[1] - b[1]))) * 2 + 1
        rs = np.rint(np.linspace(a[0], b[0], n)).astype(int)
        cs = np.rint(np.linspace(a[1], b[1], n)).astype(int)
        return bool(self.free[rs, cs].all())

    def simplify(self, path: list[tuple[int, int]]) -> list[tuple[int, int]]:
        """Drop waypoints that a straight line can skip (string pulling), segments <= 2 m."""
        out = [path[0]]
        i = 0
        while i < len(path) - 1:
            j = len(path) - 1
            while j > i + 1 and (
                not self.line_free(path[i], path[j]) or math.dist(path[i], path[j]) * GRID_M > 2.0
            ):
                j -= 1
            out.append(path[j])
            i = j
        return out


def _viewpoints(
    grid: WalkableGrid, house: House, cfg: TourConfig, rng: np.random.Generator
) -> list[list[tuple[int, int]]]:
    """Per room, a few free cells far from obstacles and from each other."""
    out = []
    total = int(
        np.clip(round(house.area_m2 / cfg.m2_per_viewpoint), cfg.min_viewpoints, cfg.max_viewpoints)
    )
    for room in house.rooms:
        r = room.rect
        r0, c0 = grid.cell(r.x0, r.y0)
        r1, c1 = grid.cell(r.x1, r.y1)
        sub = grid.clearance[r0:r1, c0:c1]
        rs, cs = np.nonzero(sub >= min(0.25, float(sub.max()) * 0.8) if sub.size else sub)
        if rs.size == 0:
            out.append([])
            continue
        k = int(np.clip(round(total * r.area / house.area_m2), 1, cfg.max_viewpoints_per_room))
        pts = np.stack([rs + r0, cs + c0], axis=1)
        score = grid.clearance[pts[:, 0], pts[:, 1]] + rng.uniform(0, 0.05, len(pts))
        chosen = [pts[int(np.argmax(score))]]
        for _ in range(k - 1):
            d = np.min([np.hypot(*(pts - q).T) for q in chosen], axis=0) * GRID_M
            cand = d + 0.5 * grid.clearance[pts[:, 0], pts[:, 1]]
            if d.max() < cfg.viewpoint_spacing_m:
                break
            chosen.append(pts[int(np.argmax(cand))])
        out.append([(int(p[0]), int(p[1])) for p in chosen])
    return out


def _room_order(house: House, start: int) -> list[int]:
    order, seen, stack = [], set(), [start]
    while stack:
        r = stack.pop()
        if r in seen:
            continue
        seen.add(r)
        order.append(r)
        nbrs = sorted(n for n, _ in house.neighbours(r))
        stack.extend(n for n in reversed(nbrs) if n not in seen)
    return order


class _Walker:
    """Turns and forward steps toward targets, recording every pose."""

    def __init__(self, grid: WalkableGrid, cfg: TourConfig, pose: Pose2D) -> None:
        self.grid = grid  # collision space (a smaller radius than the planner's)
        self.cfg = cfg
        self.turn = math.radians(cfg.turn_deg)
        self.k = int(round(pose.heading / self.turn))  # heading = k * turn exactly
        self.x, self.y = pose.x, pose.y
        self.poses: list[Pose2D] = [self.pose]
        self.actions: list[Action] = []

    @property
    def pose(self) -> Pose2D:
        return Pose2D(self.x, self.y, self.k * self.turn)

    def _record(self, a: Action) -> None:
        self.actions.append(a)
        self.poses.append(self.pose)

    def face(self, heading: float) -> None:
        err = (heading - self.k * self.turn + math.pi) % (2 * math.pi) - math.pi
        n = int(round(err / self.turn))
        for _ in range(abs(n)):
            self.k += 1 if n > 0 else -1
            self._record(Action.LEFT if n > 0 else Action.RIGHT)

    def look_around(self) -> None:
        for _ in range(int(round(2 * math.pi / self.turn))):
            self.k += 1
            self._record(Action.LEFT)

    def walk_to(self, x: float, y: float) -> bool:
        """Face (x, y) and step toward it; False when a step would leave the walkable space."""
        dist = math.hypot(x - self.x, y - self.y)
        if dist < self.cfg.step_m / 2:
            return True
        self.face(math.atan2(y - self.y, x - self.x))
        h = self.k * self.turn
        for _ in range(int(round(dist / self.cfg.step_m))):
            nx = self.x + self.cfg.step_m * math.cos(h)
            ny = self.y + self.cfg.step_m * math.sin(h)
            if not self.grid.is_free(nx, ny):
                return False
            self.x, self.y = nx, ny
            self._record(Action.FORWARD)
        return True


def _legs(grid: WalkableGrid, waypoints: list[tuple[int, int]]) -> list[tuple[float, float]]:
    """Waypoints in metres with long segments cut into legs of at most ``MAX_LEG_M``."""
    out: list[tuple[float, float]] = []
    for a, b in itertools.pairwise(waypoints):
        (ax, ay), (bx, by) = grid.point(*a), grid.point(*b)
        n = max(1, math.ceil(math.hypot(bx - ax, by - ay) / MAX_LEG_M))
        out.extend((ax + (bx - ax) * k / n, ay + (by - ay) * k / n) for k in range(1, n + 1))
    return out


def plan_tour(
    house: House,
    placements: list[Placement],
    rng: np.random.Generator,
    cfg: TourConfig | None = None,
) -> tuple[list[Pose2D], list[Action]]:
    """Poses (one per step, the first before any action) and the actions between them."""
    cfg = cfg or TourConfig()
    grid = WalkableGrid(house, placements, AGENT_RADIUS_M)
    collide = WalkableGrid(house, placements, COLLISION_RADIUS_M)
    views = _viewpoints(grid, house, cfg, rng)
    start_room = max(house.rooms, key=lambda r: (r.type.value == "hall", r.rect.area)).index
    order = _room_order(house, start_room)
    targets = [v for r in order for v in views[r]]
    if not targets:
        raise ValueError(f"house {house.seed} has no walkable viewpoint")
    sx, sy = grid.point(*targets[0])
    walker = _Walker(collide, cfg, Pose2D(sx, sy, float(rng.uniform(0, 2 * math.pi))))
    for target in targets:
        for _attempt in range(4):
            here = grid.cell(walker.x, walker.y)
            if not grid.free[here]:
                here = grid.nearest_free(walker.x, walker.y)
            path = grid.astar(here, target)
            if path is None:
                break
            ok = True
            for wp in _legs(grid, grid.simplify(path)):
                if not walker.walk_to(*wp):
                    ok = False
                    break
            if ok:
                break
        walker.look_around()
        if len(walker.actions) >= cfg.max_steps:
            break
    n = cfg.max_steps
    return walker.poses[: n + 1], walker.actions[:n]


def camera_track(n: int, cam: CameraConfig, rng: np.random.Generator) -> np.ndarray:
    """(n, 3) float64 height_m, pitch_deg, roll_deg of ``n`` consecutive steps (see
    ``CameraConfig``); draws from ``rng`` only when the camera is not fixed."""
    ranges = np.array([cam.height_m, cam.pitch_deg, cam.roll_deg], np.float64)  # (3, 2)
    if cam.fixed:
        return np.repeat(ranges[None, :, 0], n, axis=0)
    base = rng.uniform(ranges[:, 0], ranges[:, 1])  # (3,)
    sigma = np.array([cam.wobble_height_m, cam.wobble_pitch_deg, cam.wobble_roll_deg])
    a = math.exp(-1.0 / cam.wobble_steps)
    eps = rng.normal(0.0, 1.0, (n, 3)) * sigma * math.sqrt(1 - a * a)
    wob = np.empty((n, 3))
    state = rng.normal(0.0, 1.0, 3) * sigma  # stationary from the first step
    for i in range(n):
        state = a * state + eps[i] if i else state
        wob[i] = state
    return np.clip(base + wob, ranges[:, 0], ranges[:, 1])


def camera_poses(
    poses: list[Pose2D],
    cfg: TourConfig,
    jitter_rng: np.random.Generator,
    camera_rng: np.random.Generator,
) -> list[np.ndarray]:
    """(4, 4) camera-to-world poses of a tour: the camera's track (``camera_rng``) and the
    per-frame jitter (``jitter_rng``) when ``cfg.jitter``."""
    cam = cfg.camera
    if cam.fixed:
        return [camera_pose(p, cfg, jitter_rng) for p in poses]
    track = camera_track(len(poses), cam, camera_rng)
    return [
        camera_pose(p, cfg, jitter_rng, height_m=h, pitch_deg=pt, roll_deg=r)
        for p, (h, pt, r) in zip(poses, track.tolist(), strict=True)
    ]


def camera_pose(
    p: Pose2D,
    cfg: TourConfig,
    rng: np.random.Generator | None = None,
    *,
    height_m: float | None = None,
    pitch_deg: float | None = None,
    roll_deg: float = 0.0,
) -> np.ndarray:
    """(4, 4) camera-to-world pose of the eye camera at ``p`` (optical frame: x right, y down,
    z forward), at ``height_m`` pitched down ``pitch_deg`` and rolled ``roll_deg`` (by default
    the low ends of ``cfg.camera``'s ranges), with optional jitter."""
    cam = cfg.camera
    pitch = math.radians(cam.pitch_deg[0] if pitch_deg is None else pitch_deg)
    height = cam.height_m[0] if height_m is None else height_m
    roll = math.radians(roll_deg)
    if cfg.jitter and rng is not None:
        pitch += math.radians(float(rng.normal(0, cfg.jitter_deg)))
        roll += math.radians(float(rng.normal(0, cfg.jitter_deg)))
        height += float(rng.normal(0, cfg.jitter_m))
    ch, sh = math.cos(p.heading), math.sin(p.heading)
    cp, sp = math.cos(pitch), math.sin(pitch)
    fwd = np.array([ch * cp, sh * cp, -sp])
    right = np.array([sh, -ch, 0.0])
    down = np.cross(fwd, right)
    if roll:
        c, s = math.cos(roll), math.sin(roll)
        right, down = c * right + s * down, -s * right + c * down
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2] = right, down, fwd
    c2w[:3, 3] = [p.x, p.y, height]
    return c2w
