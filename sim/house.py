"""Seeded procedural houses: a rectangle cut into typed rooms, walls with door openings.

A house is a plan (``House``: rooms, doors) and, separately, its structure as meshes
(``build_structure``: floors, wall faces, door jambs, ceilings). Coordinates are world metres, z up;
the house occupies [0, width] x [0, depth] on the floor z = 0.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from sim.mesh import Material, Mesh, MeshPart, SceneObject

__all__ = [
    "Door",
    "House",
    "HouseConfig",
    "Rect",
    "Room",
    "RoomType",
    "build_structure",
    "generate_house",
]


class RoomType(enum.Enum):
    LIVING = "living_room"
    BEDROOM = "bedroom"
    KITCHEN = "kitchen"
    BATHROOM = "bathroom"
    OFFICE = "office"
    HALL = "hall"


@dataclass(frozen=True)
class Rect:
    """An axis-aligned rectangle [x0, x1] x [y0, y1] in world metres."""

    x0: float
    y0: float
    x1: float
    y1: float

    @property
    def w(self) -> float:
        return self.x1 - self.x0

    @property
    def h(self) -> float:
        return self.y1 - self.y0

    @property
    def area(self) -> float:
        return self.w * self.h

    @property
    def centre(self) -> tuple[float, float]:
        return (self.x0 + self.x1) / 2, (self.y0 + self.y1) / 2

    def shrink(self, m: float) -> Rect:
        return Rect(self.x0 + m, self.y0 + m, self.x1 - m, self.y1 - m)

    def overlaps(self, other: Rect, margin: float = 0.0) -> bool:
        return not (
            self.x1 + margin <= other.x0
            or other.x1 + margin <= self.x0
            or self.y1 + margin <= other.y0
            or other.y1 + margin <= self.y0
        )

    def contains(self, other: Rect) -> bool:
        return (
            other.x0 >= self.x0 - 1e-9
            and other.y0 >= self.y0 - 1e-9
            and other.x1 <= self.x1 + 1e-9
            and other.y1 <= self.y1 + 1e-9
        )


@dataclass(frozen=True)
class Room:
    index: int
    type: RoomType
    rect: Rect


@dataclass(frozen=True)
class Door:
    """An opening in the wall between rooms ``a`` and ``b``.

    The wall is the line ``x = c`` (axis "x") or ``y = c`` (axis "y"); the opening spans
    [lo, hi] along the wall and [0, height] in z.
    """

    a: int
    b: int
    axis: str
    c: float
    lo: float
    hi: float
    height: float

    @property
    def centre(self) -> tuple[float, float]:
        mid = (self.lo + self.hi) / 2
        return (self.c, mid) if self.axis == "x" else (mid, self.c)


@dataclass(frozen=True)
class HouseConfig:
    min_rooms: int = 3
    max_rooms: int = 8
    min_area_m2: float = 40.0
    max_area_m2: float = 150.0
    min_room_side_m: float = 2.4
    wall_height_m: float = 2.5
    wall_thickness_m: float = 0.1
    door_width_m: float = 0.9
    door_height_m: float = 2.1


@dataclass
class House:
    seed: int
    rooms: list[Room]
    doors: list[Door]
    config: HouseConfig = field(default_factory=HouseConfig)

    @property
    def width(self) -> float:
        return max(r.rect.x1 for r in self.rooms)

    @property
    def depth(self) -> float:
        return max(r.rect.y1 for r in self.rooms)

    @property
    def area_m2(self) -> float:
        return sum(r.rect.area for r in self.rooms)

    def neighbours(self, room: int) -> list[tuple[int, Door]]:
        out = []
        for d in self.doors:
            if d.a == room:
                out.append((d.b, d))
            elif d.b == room:
                out.append((d.a, d))
        return out


def _split(rects: list[Rect], n: int, min_side: float, rng: np.random.Generator) -> list[Rect]:
    """Binary space partition: cut the largest splittable rectangle until there are ``n``."""
    rects = list(rects)
    while len(rects) < n:
        order = sorted(range(len(rects)), key=lambda i: -rects[i].area)
        for i in order:
            r = rects[i]
            vertical = r.w >= r.h  # cut across the longer side
            side = r.w if vertical else r.h
            if side < 2 * min_side:
                vertical = not vertical
                side = r.w if vertical else r.h
                if side < 2 * min_side:
                    continue
            lo = max(min_side, 0.35 * side)
            hi = min(side - min_side, 0.65 * side)
            t = round(float(rng.uniform(lo, hi)), 1)  # walls on a 10 cm lattice
            if vertical:
                a, b = Rect(r.x0, r.y0, r.x0 + t, r.y1), Rect(r.x0 + t, r.y0, r.x1, r.y1)
            else:
                a, b = Rect(r.x0, r.y0, r.x1, r.y0 + t), Rect(r.x0, r.y0 + t, r.x1, r.y1)
            rects[i : i + 1] = [a, b]
            break
        else:
            break  # nothing left to cut
    return rects


def _shared_edges(
    rooms: list[Room], min_len: float
) -> list[tuple[int, int, str, float, float, float]]:
    """Pairs of rooms sharing a wall of at least ``min_len``: (a, b, axis, c, lo, hi)."""
    out = []
    for i, ra in enumerate(rooms):
        for j in range(i + 1, len(rooms)):
            a, b = ra.rect, rooms[j].rect
            for axis, ca, cb, (alo, ahi), (blo, bhi) in (
                ("x", a.x1, b.x0, (a.y0, a.y1), (b.y0, b.y1)),
                ("x", a.x0, b.x1, (a.y0, a.y1), (b.y0, b.y1)),
                ("y", a.y1, b.y0, (a.x0, a.x1), (b.x0, b.x1)),
                ("y", a.y0, b.y1, (a.x0, a.x1), (b.x0, b.x1)),
            ):
                if abs(ca - cb) < 1e-6:
                    lo, hi = max(alo, blo), min(ahi, bhi)
                    if hi - lo >= min_len:
                        out.append((i, j, axis, ca, lo, hi))
    return out


def _room_types(rects: list[Rect], rng: np.random.Generator) -> list[RoomType]:
    """Largest room: living room; then a kitchen, a bathroom (the smallest), bedrooms, an office."""
    n = len(rects)
    by_area = sorted(range(n), key=lambda i: -rects[i].area)
    types: list[RoomType | None] = [None] * n
    types[by_area[0]] = RoomType.LIVING
    types[by_area[-1]] = RoomType.BATHROOM
    rest = [i for i in by_area[1:-1]]
    rng.shuffle(rest)
    pool = [RoomType.KITCHEN, RoomType.BEDROOM, RoomType.BEDROOM, RoomType.OFFICE]
    for k, i in enumerate(rest):
        r = rects[i]
        narrow = min(r.w, r.h) < 2.6 and max(r.w, r.h) > 2.2 * min(r.w, r.h)
        if narrow and RoomType.HALL not in types:
            types[i] = RoomType.HALL
        elif k < len(pool):
            types[i] = pool[k]
        else:
            types[i] = RoomType(rng.choice([RoomType.BEDROOM.value, RoomType.OFFICE.value]))
    if RoomType.KITCHEN not in types and n >= 3:
        # the kitchen matters for sinks and counters: take the second largest
        types[by_area[1]] = RoomType.KITCHEN
    return [t if t is not None else RoomType.BEDROOM for t in types]


def generate_house(seed: int, config: HouseConfig | None = None) -> House:
    """A seeded house of ``min_rooms``..``max_rooms`` rooms connected by doors."""
    cfg = config or HouseConfig()
    rng = np.random.default_rng([seed, 0x40053])
    n = int(rng.integers(cfg.min_rooms, cfg.max_rooms + 1))
    area = float(np.clip(n * rng.uniform(12.0, 19.0), cfg.min_area_m2, cfg.max_area_m2))
    aspect = float(rng.uniform(1.0, 1.6))
    w = round(math.sqrt(area * aspect), 1)
    h = round(area / w, 1)
    rects = _split([Rect(0.0, 0.0, w, h)], n, cfg.min_room_side_m, rng)
    types = _room_types(rects, rng)
    rooms = [Room(i, t, r) for i, (t, r) in enumerate(zip(types, rects, strict=True))]

    # doors: a random spanning tree of the adjacency graph, plus one extra loop when there is one
    edges = _shared_edges(rooms, cfg.door_width_m + 0.6)
    order = rng.permutation(len(edges))
    parent = list(range(len(rooms)))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    chosen, spare = [], []
    for k in order:
        a, b = edges[k][0], edges[k][1]
        if find(a) != find(b):
            parent[find(a)] = find(b)
            chosen.append(edges[k])
        else:
            spare.append(edges[k])
    if spare and len(rooms) >= 5 and rng.random() < 0.5:
        chosen.append(spare[0])
    doors = []
    for a, b, axis, c, lo, hi in chosen:
        margin = 0.3
        start = float(rng.uniform(lo + margin, hi - margin - cfg.door_width_m))
        start = round(start, 2)
        doors.append(Door(a, b, axis, c, start, start + cfg.door_width_m, cfg.door_height_m))
    return House(seed, rooms, doors, cfg)


# --- structure meshes --------------------------------------------------------------------------


class _Builder:
    """Collects quads per material as unindexed triangles."""

    def __init__(self) -> None:
        self.parts: dict[int, tuple[Material, list[np.ndarray], list[np.ndarray], list[np.ndarray]]]
        self.parts = {}

    def quad(self, mat: Material, corners: np.ndarray, normal: np.ndarray, uvs: np.ndarray) -> None:
        """corners: (4, 3) counter-clockwise seen from the normal side; uvs: (4, 2)."""
        entry = self.parts.setdefault(id(mat), (mat, [], [], []))
        idx = [0, 1, 2, 0, 2, 3]
        entry[1].append(corners[idx])
        entry[2].append(np.repeat(normal[None], 6, axis=0))
        entry[3].append(uvs[idx])

    def mesh(self) -> Mesh:
        parts = []
        for mat, pos, nor, uv in self.parts.values():
            parts.append(
                MeshPart(
                    np.concatenate(pos).astype(np.float32),
                    np.concatenate(nor).astype(np.float32),
                    np.concatenate(uv).astype(np.float32),
                    mat,
                )
            )
        return Mesh(parts)


def _wall_face(
    b: _Builder,
    mat: Material,
    tile: float,
    axis: str,
    c: float,
    inward: float,
    lo: float,
    hi: float,
    holes: list[tuple[float, float, float]],
    height: float,
) -> None:
    """A vertical wall face on line ``axis = c``, spanning [lo, hi] along it, facing ``inward``
    (+1 or -1 along the wall's normal axis), with door holes (lo, hi, top)."""
    normal = np.array([inward, 0, 0] if axis == "x" else [0, inward, 0], np.float64)

    def corner(s: float, z: float) -> np.ndarray:
        return np.array([c, s, z] if axis == "x" else [s, c, z])

    def piece(s0: float, s1: float, z0: float, z1: float) -> None:
        if s1 - s0 < 1e-6 or z1 - z0 < 1e-6:
            return
        pts = np.stack([corner(s0, z0), corner(s1, z0), corner(s1, z1), corner(s0, z1)])
        uv = np.array([[s0, z0], [s1, z0], [s1, z1], [s0, z1]]) / tile
        # keep counter-clockwise order as seen from the normal side
        flip = (axis == "x") == (inward > 0)
        if flip:
            pts, uv = pts[[1, 0, 3, 2]], uv[[1, 0, 3, 2]]
        b.quad(mat, pts, normal, uv)

    s = lo
    for h_lo, h_hi, top in sorted(holes):
        piece(s, h_lo, 0.0, height)
        piece(h_lo, h_hi, top, height)
        s = h_hi
    piece(s, hi, 0.0, height)


def build_structure(
    house: House, rng: np.random.Generator, textures: object | None = None
) -> list[SceneObject]:
    """Floors, wall faces, door jambs and ceilings of ``house`` as scene objects (instance 0).

    ``textures`` is the ``sim.textures`` module (or anything with ``floor_texture(rng, room_type)``
    and ``wall_texture(rng)`` returning ``(texture, tile_m)``); None gives flat colours.
    """
    cfg = house.config
    t2 = cfg.wall_thickness_m / 2
    hgt = cfg.wall_height_m
    objects: list[SceneObject] = []
    ceiling = Material((0.93, 0.93, 0.9), None, "ceiling")
    wall_mats: list[tuple[Material, float]] = []
    for room in house.rooms:
        if textures is not None:
            ftex, ftile = textures.floor_texture(rng, room.type.value)  # type: ignore[attr-defined]
            wtex, wtile = textures.wall_texture(rng)  # type: ignore[attr-defined]
        else:
            ftex, ftile, wtex, wtile = None, 1.0, None, 1.0
        fcol = tuple(float(v) for v in rng.uniform(0.4, 0.8, 3))
        wcol = tuple(float(v) for v in rng.uniform(0.6, 0.95, 3))
        floor = Material(fcol, ftex, f"floor-{room.index}")  # type: ignore[arg-type]
        wall = Material(wcol, wtex, f"wall-{room.index}")  # type: ignore[arg-type]
        wall_mats.append((wall, wtile))
        b = _Builder()
        r = room.rect.shrink(t2)
        up = np.array([0.0, 0.0, 1.0])
        corners = np.array([[r.x0, r.y0, 0], [r.x1, r.y0, 0], [r.x1, r.y1, 0], [r.x0, r.y1, 0]])
        b.quad(floor, corners, up, corners[:, :2] / ftile)
        for axis, c, inward, lo, hi in (
            ("x", room.rect.x0, +1.0, r.y0, r.y1),
            ("x", room.rect.x1, -1.0, r.y0, r.y1),
            ("y", room.rect.y0, +1.0, r.x0, r.x1),
            ("y", room.rect.y1, -1.0, r.x0, r.x1),
        ):
            holes = [
                (d.lo, d.hi, d.height)
                for d in house.doors
                if room.index in (d.a, d.b) and d.axis == axis and abs(d.c - c) < 1e-6
            ]
            _wall_face(b, wall, wtile, axis, c + inward * t2, inward, lo, hi, holes, hgt)
        objects.append(SceneObject(b.mesh(), np.eye(4), name=f"room-{room.index}"))
        cb = _Builder()
        cb.quad(ceiling, corners[::-1] + np.array([0.0, 0.0, hgt]), -up, corners[::-1, :2])
        objects.append(
            SceneObject(cb.mesh(), np.eye(4), top_down=False, name=f"ceiling-{room.index}")
        )
    # door jambs, soffits and the floor strip through each opening
    b = _Builder()
    for d in house.doors:
        wall, wtile = wall_mats[d.a]
        floor_mat = next(iter(objects[2 * d.a].mesh.parts)).material
        for s, sign in ((d.lo, +1.0), (d.hi, -1.0)):
            _wall_face(
                b,
                wall,
                wtile,
                "y" if d.axis == "x" else "x",
                s,
                sign,
                d.c - t2,
                d.c + t2,
                [],
                d.height,
            )
        lo, hi, c = d.lo, d.hi, d.c
        if d.axis == "x":
            soffit = np.array(
                [
                    [c - t2, lo, d.height],
                    [c + t2, lo, d.height],
                    [c + t2, hi, d.height],
                    [c - t2, hi, d.height],
                ]
            )
        else:
            soffit = np.array(
                [
                    [lo, c - t2, d.height],
                    [hi, c - t2, d.height],
                    [hi, c + t2, d.height],
                    [lo, c + t2, d.height],
                ]
            )
        b.quad(wall, soffit[::-1], np.array([0.0, 0.0, -1.0]), soffit[::-1, :2] / wtile)
        strip = soffit.copy()
        strip[:, 2] = 0.0
        b.quad(floor_mat, strip, np.array([0.0, 0.0, 1.0]), strip[:, :2])
    if house.doors:
        objects.append(SceneObject(b.mesh(), np.eye(4), name="doors"))
    return objects
