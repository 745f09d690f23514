"""Furnishing a house: which pieces go in which room, and where, in physical sense.

Rules: room types decide the pieces (beds in bedrooms, sinks in kitchens and bathrooms, counters
along kitchen walls); pieces that stand against walls get their back (+y local) to a wall; nothing
overlaps; the space in front of every door stays clear; each room keeps a connected walkable floor.
Cushions lie on sofas, beds and armchairs, at the height of the surface under them.
With ``variety`` > 0 (training data, `sim.world.WorldConfig.model_variety`) each placed model is
a variant of its catalog model: stretched along each axis by its own factor in
[1 - variety, 1 + variety] and its colours multiplied per channel by factors in
[1 - 2 variety, 1 + 2 variety], so that a category's few training models stand for many.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from sim.house import House, Rect, Room, RoomType
from sim.mesh import Mesh, SceneObject
from storage.conventions import category_id

__all__ = ["Placement", "furnish", "to_scene_objects"]

AGENT_RADIUS_M = 0.2
GRID_M = 0.05


@dataclass
class Placement:
    """One furniture instance in the world.

    (x, y, z): world position of the base centre (z = elevation); yaw: rotation about z (radians)
    of the local frame whose front faces -y; size (w, d, h) in the local frame, metres.
    """

    instance_id: int
    category: str
    key: str
    name: str
    room: int
    x: float
    y: float
    z: float
    yaw: float
    size: tuple[float, float, float]
    mesh: Mesh
    blocks: bool = True  # stands in the agent's way (rugs, wall pieces, door leaves do not)

    @property
    def footprint(self) -> Rect:
        w, d = self.size[0], self.size[1]
        if abs(math.sin(self.yaw)) > 0.5:
            w, d = d, w
        return Rect(self.x - w / 2, self.y - d / 2, self.x + w / 2, self.y + d / 2)

    @property
    def transform(self) -> np.ndarray:
        """(4, 4) local-to-world."""
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        t = np.eye(4)
        t[:2, :2] = [[c, -s], [s, c]]
        t[:3, 3] = [self.x, self.y, self.z]
        return t


# (category, min count, max count, probability of any, against a wall)
_ROOM_PLAN: dict[RoomType, list[tuple[str, int, int, float, bool]]] = {
    RoomType.LIVING: [
        ("sofa", 1, 2, 1.0, True),
        ("fireplace", 1, 1, 0.5, True),
        ("shelving", 1, 2, 0.8, True),
        ("table", 1, 1, 1.0, False),
        ("chair", 1, 2, 0.9, False),
        ("cabinet", 1, 1, 0.5, True),
        ("drawers", 1, 1, 0.4, True),
        ("plant", 1, 2, 0.9, False),
    ],
    RoomType.BEDROOM: [
        ("bed", 1, 1, 1.0, True),
        ("drawers", 1, 1, 0.9, True),
        ("cabinet", 1, 1, 0.6, True),
        ("shelving", 1, 1, 0.4, True),
        ("chair", 1, 1, 0.5, False),
        ("plant", 1, 1, 0.5, False),
    ],
    RoomType.KITCHEN: [
        ("counter", 1, 2, 1.0, True),
        ("sink", 1, 1, 1.0, True),
        ("cabinet", 1, 1, 0.5, True),
        ("shelving", 1, 1, 0.3, True),
        ("plant", 1, 1, 0.5, False),
    ],
    RoomType.BATHROOM: [
        ("sink", 1, 2, 1.0, True),
        ("cabinet", 1, 1, 0.6, True),
        ("drawers", 1, 1, 0.3, True),
        ("shelving", 1, 1, 0.3, True),
        ("plant", 1, 1, 0.4, False),
    ],
    RoomType.OFFICE: [
        ("table", 1, 1, 1.0, True),
        ("chair", 1, 2, 1.0, False),
        ("shelving", 1, 2, 1.0, True),
        ("cabinet", 1, 1, 0.5, True),
        ("drawers", 1, 1, 0.5, True),
        ("plant", 1, 1, 0.6, False),
    ],
    RoomType.HALL: [
        ("cabinet", 1, 1, 0.5, True),
        ("shelving", 1, 1, 0.4, True),
        ("drawers", 1, 1, 0.4, True),
        ("plant", 1, 2, 0.7, False),
        ("chair", 1, 1, 0.3, False),
    ],
}
# hosts for cushions: category -> (number of cushions min, max)
_CUSHION_HOSTS = {"sofa": (1, 3), "bed": (1, 2), "chair": (0, 1)}
_MAX_TRIES = 40


class _RoomSpace:
    """Occupancy of one room at ``GRID_M`` for overlap and walkability checks."""

    def __init__(self, house: House, room: Room) -> None:
        t2 = house.config.wall_thickness_m / 2
        self.inner = room.rect.shrink(t2)
        self.rows = int(math.ceil(self.inner.h / GRID_M))
        self.cols = int(math.ceil(self.inner.w / GRID_M))
        self.taken: list[Rect] = []
        # door clearances: 1 m deep in front of each door, 0.2 m wider than the opening
        self.keep_clear: list[Rect] = []
        self.door_cells: list[tuple[int, int]] = []
        for d in house.doors:
            if room.index not in (d.a, d.b):
                continue
            lo, hi = d.lo - 0.2, d.hi + 0.2
            if d.axis == "x":
                inward = 1.0 if abs(d.c - room.rect.x0) < 1e-6 else -1.0
                x0, x1 = sorted((d.c, d.c + inward * 1.0))
                self.keep_clear.append(Rect(x0, lo, x1, hi))
                p = (d.c + inward * (t2 + 0.3), (d.lo + d.hi) / 2)
            else:
                inward = 1.0 if abs(d.c - room.rect.y0) < 1e-6 else -1.0
                y0, y1 = sorted((d.c, d.c + inward * 1.0))
                self.keep_clear.append(Rect(lo, y0, hi, y1))
                p = ((d.lo + d.hi) / 2, d.c + inward * (t2 + 0.3))
            self.door_cells.append(self._cell(*p))

    def _cell(self, x: float, y: float) -> tuple[int, int]:
        r = int((y - self.inner.y0) / GRID_M)
        c = int((x - self.inner.x0) / GRID_M)
        return min(max(r, 0), self.rows - 1), min(max(c, 0), self.cols - 1)

    def fits(self, fp: Rect, *, ignore_doors: bool = False) -> bool:
        if not self.inner.contains(fp):
            return False
        if any(fp.overlaps(t, 0.03) for t in self.taken):
            return False
        return ignore_doors or not any(fp.overlaps(k) for k in self.keep_clear)

    def walkable(self, extra: list[Rect]) -> np.ndarray:
        """(rows, cols) bool: where the agent's centre may be, given ``taken`` + ``extra``."""
        free = np.ones((self.rows, self.cols), np.uint8)
        pad = AGENT_RADIUS_M
        for fp in [*self.taken, *extra]:
            r0, c0 = self._cell(fp.x0 - pad, fp.y0 - pad)
            r1, c1 = self._cell(fp.x1 + pad, fp.y1 + pad)
            free[r0 : r1 + 1, c0 : c1 + 1] = 0
        m = int(math.ceil(pad / GRID_M))
        free[:m], free[-m:], free[:, :m], free[:, -m:] = 0, 0, 0, 0
        return free.astype(bool)

    def still_walkable(self, fp: Rect) -> bool:
        free = self.walkable([fp])
        if free.mean() < 0.25:
            return False
        _n, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=8)
        # every door reaches one component, and that component holds most of the free floor
        near = []
        for r, c in self.door_cells:
            r0, r1 = max(r - 6, 0), min(r + 7, self.rows)
            c0, c1 = max(c - 6, 0), min(c + 7, self.cols)
            ids = labels[r0:r1, c0:c1][free[r0:r1, c0:c1]]
            if ids.size == 0:
                return False
            near.append(set(ids.tolist()))
        if not near:
            return True
        common = set.intersection(*near)
        if not common:
            return False
        main = max(common, key=lambda i: int((labels == i).sum()))
        return int((labels == main).sum()) >= 0.6 * int(free.sum())


def _wall_pose(
    space: _RoomSpace, wall: int, along: float, w: float, d: float
) -> tuple[float, float, float]:
    """(x, y, yaw) for a piece of local size w x d with its back against ``wall`` (0..3 = +y, -y,
    +x, -x side of the room) at fraction ``along`` of the wall."""
    r = space.inner
    gap = 0.01
    if wall == 0:  # north wall, back to +y
        x = r.x0 + w / 2 + along * (r.w - w)
        return x, r.y1 - d / 2 - gap, 0.0
    if wall == 1:  # south wall
        x = r.x0 + w / 2 + along * (r.w - w)
        return x, r.y0 + d / 2 + gap, math.pi
    if wall == 2:  # east wall, back to +x
        y = r.y0 + w / 2 + along * (r.h - w)
        return r.x1 - d / 2 - gap, y, -math.pi / 2
    y = r.y0 + w / 2 + along * (r.h - w)  # west wall
    return r.x0 + d / 2 + gap, y, math.pi / 2


def _surface_samples(mesh: Mesh, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n + V, 3) points on the mesh surface (area-weighted samples plus the vertices)."""
    tris = np.concatenate([p.positions for p in mesh.parts]).reshape(-1, 3, 3).astype(np.float64)
    area = 0.5 * np.linalg.norm(np.cross(tris[:, 1] - tris[:, 0], tris[:, 2] - tris[:, 0]), axis=1)
    if area.sum() <= 0:
        return tris.reshape(-1, 3)
    pick = rng.choice(len(tris), size=n, p=area / area.sum())
    a, b = rng.random((2, n, 1))
    flip = (a + b) > 1
    a, b = np.where(flip, 1 - a, a), np.where(flip, 1 - b, b)
    t = tris[pick]
    pts = t[:, 0] + a * (t[:, 1] - t[:, 0]) + b * (t[:, 2] - t[:, 0])
    return np.concatenate([pts, tris.reshape(-1, 3)])


def _place_cushions(
    host: Placement, rng: np.random.Generator, next_id: int, furniture: object
) -> list[Placement]:
    """Cushions resting on the host's surface, near its back (sofa, chair) or head (bed)."""
    lo, hi = _CUSHION_HOSTS[host.category]
    n = int(rng.integers(lo, hi + 1))
    if n == 0:
        return []
    pts = _surface_samples(host.mesh, 20000, rng)
    w, d, h = host.size
    out: list[Placement] = []
    for k in range(n):
        mesh = furniture.make_cushion(rng)  # type: ignore[attr-defined]
        (mn, mx) = mesh.bounds()
        cw, cd, ch = (mx - mn).tolist()
        # spread along the host's width, just in front of the back (local +y)
        lx = (k + 0.5) / n * w - w / 2 + float(rng.uniform(-0.05, 0.05))
        lx = float(np.clip(lx, -w / 2 + cw / 2 + 0.05, w / 2 - cw / 2 - 0.05))
        for ly in np.arange(d / 2 - cd / 2 - 0.12, -d / 2 + cd / 2, -0.05):
            inside = (np.abs(pts[:, 0] - lx) < cw / 2) & (np.abs(pts[:, 1] - ly) < cd / 2)
            if not inside.any():
                continue
            top = float(pts[inside, 2].max())
            if top < 0.85 * h or host.category == "bed":
                break
        else:
            continue
        c, s = math.cos(host.yaw), math.sin(host.yaw)
        wx = host.x + c * lx - s * ly
        wy = host.y + s * lx + c * ly
        yaw = host.yaw + float(rng.uniform(-0.3, 0.3))
        out.append(
            Placement(
                next_id + len(out),
                "cushion",
                "procedural#cushion",
                "Cushion",
                host.room,
                wx,
                wy,
                host.z + top,
                yaw,
                (cw, cd, ch),
                mesh,
            )
        )
    return out


def _variant(
    rng: np.random.Generator, variety: float
) -> tuple[tuple[float, float, float], tuple[float, float, float]] | None:
    """(scale, colour gains) of one placed model, or None when ``variety`` is 0 (no draw, so
    worlds without variety are as before)."""
    if variety <= 0:
        return None
    scale = rng.uniform(1 - variety, 1 + variety, 3)
    gains = rng.uniform(1 - 2 * variety, 1 + 2 * variety, 3)
    return tuple(scale.tolist()), tuple(gains.tolist())  # type: ignore[return-value]


def _model_mesh(furniture: object, model: object, variant) -> Mesh:
    mesh = furniture.load_mesh(model)  # type: ignore[attr-defined]
    return mesh if variant is None else mesh.varied(*variant)


def furnish(
    house: House, rng: np.random.Generator, pool: str, furniture: object, variety: float = 0.0
) -> list[Placement]:
    """Furniture for every room of ``house`` from the ``pool`` ("train", "val", "test"); with
    ``variety``, each placed model a variant of its catalog model (module doc).

    ``furniture`` is the ``sim.furniture`` module (``models_for``, ``load_mesh``, ``make_cushion``,
    ``make_counter``).
    """
    if not 0.0 <= variety < 0.5:
        raise ValueError(f"variety must be in [0, 0.5), not {variety}")
    placed: list[Placement] = []
    next_id = 1
    for room in house.rooms:
        space = _RoomSpace(house, room)
        for category, cmin, cmax, prob, wall in _ROOM_PLAN[room.type]:
            if rng.random() >= prob:
                continue
            for _ in range(int(rng.integers(cmin, cmax + 1))):
                p = _place_one(space, room, category, wall, rng, pool, furniture, next_id,
                               variety)  # fmt: skip
                if p is None:
                    continue
                placed.append(p)
                next_id += 1
                if category in _CUSHION_HOSTS:
                    for cushion in _place_cushions(p, rng, next_id, furniture):
                        placed.append(cushion)
                        next_id += 1
        if room.type is RoomType.KITCHEN:
            table = _place_one(space, room, "table", False, rng, pool, furniture, next_id,
                               variety)  # fmt: skip
            if table is not None:
                placed.append(table)
                next_id += 1
                chairs = _chairs_around(space, room, table, rng, pool, furniture, next_id, variety)
                for chair in chairs:
                    placed.append(chair)
                    next_id += 1
    return placed


def _place_one(
    space: _RoomSpace,
    room: Room,
    category: str,
    wall: bool,
    rng: np.random.Generator,
    pool: str,
    furniture: object,
    instance_id: int,
    variety: float = 0.0,
    models: list | None = None,
) -> Placement | None:
    """Try random models (variants, with ``variety``) and poses until one fits; None when the
    room has no place for it. ``models``: the ones to try (default: the category's pool)."""
    if category == "counter":
        return _place_counter(space, room, rng, furniture, instance_id)
    if models is None:
        models = furniture.models_for(category, pool)  # type: ignore[attr-defined]
    if not models:
        return None
    for _ in range(_MAX_TRIES):
        m = models[int(rng.integers(len(models)))]
        variant = _variant(rng, variety)
        sx, sy, sz = (1.0, 1.0, 1.0) if variant is None else variant[0]
        w, d, h = m.width_m * sx, m.depth_m * sy, m.height_m * sz
        if wall:
            x, y, yaw = _wall_pose(space, int(rng.integers(4)), float(rng.random()), w, d)
        else:
            yaw = float(rng.integers(4)) * math.pi / 2
            ww, dd = (d, w) if abs(math.sin(yaw)) > 0.5 else (w, d)
            r = space.inner
            if r.w - ww < 0.6 or r.h - dd < 0.6:
                continue
            x = float(rng.uniform(r.x0 + ww / 2 + 0.3, r.x1 - ww / 2 - 0.3))
            y = float(rng.uniform(r.y0 + dd / 2 + 0.3, r.y1 - dd / 2 - 0.3))
        p = Placement(
            instance_id,
            category,
            m.key,
            m.name,
            room.index,
            x,
            y,
            m.elevation_m,
            yaw,
            (w, d, h),
            None,
        )  # type: ignore[arg-type]
        fp = p.footprint
        if space.fits(fp) and space.still_walkable(fp):
            p.mesh = _model_mesh(furniture, m, variant)
            space.taken.append(fp)
            return p
    return None


def _place_counter(
    space: _RoomSpace, room: Room, rng: np.random.Generator, furniture: object, instance_id: int
) -> Placement | None:
    """A procedural counter run along a wall, as long as the wall allows (1.2 to 3 m)."""
    depth = 0.6
    for _ in range(_MAX_TRIES):
        wall = int(rng.integers(4))
        span = space.inner.w if wall < 2 else space.inner.h
        length = float(np.clip(rng.uniform(1.2, 3.0), 1.2, span - 0.1))
        if length < 1.2:
            continue
        x, y, yaw = _wall_pose(space, wall, float(rng.random()), length, depth)
        p = Placement(
            instance_id,
            "counter",
            "procedural#counter",
            "Counter",
            room.index,
            x,
            y,
            0.0,
            yaw,
            (length, depth, 0.9),
            None,
        )  # type: ignore[arg-type]
        fp = p.footprint
        if space.fits(fp) and space.still_walkable(fp):
            p.mesh = furniture.make_counter(length, rng, depth_m=depth)  # type: ignore[attr-defined]
            space.taken.append(fp)
            return p
    return None


def _chairs_around(
    space: _RoomSpace,
    room: Room,
    table: Placement,
    rng: np.random.Generator,
    pool: str,
    furniture: object,
    next_id: int,
    variety: float = 0.0,
) -> list[Placement]:
    """Two to four chairs facing a table from its sides (one model, one variant for all)."""
    models = furniture.models_for("chair", pool)  # type: ignore[attr-defined]
    if not models:
        return []
    m = models[int(rng.integers(len(models)))]
    variant = _variant(rng, variety)
    sx, sy, sz = (1.0, 1.0, 1.0) if variant is None else variant[0]
    w, d, h = m.width_m * sx, m.depth_m * sy, m.height_m * sz
    fp = table.footprint
    cx, cy = (fp.x0 + fp.x1) / 2, (fp.y0 + fp.y1) / 2
    sides = [  # (x, y, yaw): the chair's front (-y local) faces the table
        (cx, fp.y0 - d / 2 + 0.1, 0.0),
        (cx, fp.y1 + d / 2 - 0.1, math.pi),
        (fp.x0 - d / 2 + 0.1, cy, -math.pi / 2),
        (fp.x1 + d / 2 - 0.1, cy, math.pi / 2),
    ]
    want = int(rng.integers(2, 5))
    out: list[Placement] = []
    for x, y, yaw in [sides[i] for i in rng.permutation(4)]:
        if len(out) >= want:
            break
        p = Placement(
            next_id + len(out),
            "chair",
            m.key,
            m.name,
            room.index,
            x,
            y,
            m.elevation_m,
            yaw,
            (w, d, h),
            None,
        )  # type: ignore[arg-type]
        cfp = p.footprint
        if (
            space.inner.contains(cfp)
            and not any(cfp.overlaps(t, 0.0) for t in space.taken if t != fp)
            and not any(cfp.overlaps(k) for k in space.keep_clear)
            and space.still_walkable(cfp)
        ):
            p.mesh = _model_mesh(furniture, m, variant)
            space.taken.append(cfp)
            out.append(p)
    return out


def to_scene_objects(placements: list[Placement]) -> list[SceneObject]:
    """Scene objects of placements; instance 0 (clutter, ``sim.extras``) is void."""
    out = []
    for p in placements:
        cls = category_id(p.category) if p.instance_id else 0
        out.append(SceneObject(p.mesh, p.transform, p.instance_id, cls, True, p.key))
    return out
