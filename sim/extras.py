"""What a world adds to the paper's furniture when asked (``sim.world.WorldConfig``): the 18
categories after the paper's 12 (``categories=CategorySet.ALL``) and clutter (``clutter=True``).

Both are placed after ``sim.placement.furnish``, from a generator of their own, so the paper's
furniture of a seed stays where it was; only the tour changes, around the new floor pieces.

- **The 18 categories** (``ALL``): floor pieces by room type (fridges, ovens and washing
  machines in kitchens; toilets, bathtubs and showers in bathrooms; pianos, floor lamps,
  radiators, bins), pieces on a host's top surface (TVs, table lamps, computers, photo frames,
  alarm clocks on tables, desks, chests and low cabinets), wall pieces (pictures, mirrors,
  clocks, flat TVs) clear of doors, windows and what stands below, rugs on the floor (under
  tables and sofas too), an open leaf at every door opening (hinged at one jamb, swung 90
  degrees into one of the two rooms) and windows on the outside walls (a frame and a sill:
  the walls have no holes, so from above a window shows as its sill).
- **Clutter** (``clutter=True``): small things on tables, desks, counters, chests and low
  cabinets (books, cups, bowls, keyboards, bottles, phones, small plants, and the surface
  pieces of the 18 categories) and things on walls (pictures, mirrors, clocks).

Labels: a piece of one of the world's categories is an instance of it (with its own instance
id); anything else, all of ``furniture.CLUTTER`` and, in a ``PAPER`` world, the pictures,
mirrors, clocks, lamps and computers, is **void** (instance 0, class 0), as the walls are.
The top-down ground truth keeps the highest surface of each cell (``sim.groundtruth``), so a
cup on a table makes the cells under it void, and a laptop on a desk makes them "computer": what
is seen from above is what is labelled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from sim.house import House, Rect, Room, RoomType
from sim.placement import Placement, _place_one, _RoomSpace, _surface_samples, _variant, _wall_pose
from storage.conventions import CategorySet

__all__ = ["furnish_extras"]

# floor pieces of the 18: room type -> [(category, min, max, probability, against a wall)]
_FLOOR_PLAN: dict[RoomType, list[tuple[str, int, int, float, bool]]] = {
    RoomType.LIVING: [("piano", 1, 1, 0.8, True), ("lamp", 1, 2, 0.7, True),
                      ("radiator", 1, 2, 0.6, True), ("bin", 1, 1, 0.2, True)],
    RoomType.BEDROOM: [("radiator", 1, 1, 0.5, True), ("lamp", 1, 1, 0.3, True),
                       ("bin", 1, 1, 0.3, True)],
    RoomType.KITCHEN: [("fridge", 1, 1, 1.0, True), ("oven", 1, 1, 0.9, True),
                       ("washing_machine", 1, 1, 0.6, True), ("bin", 1, 1, 0.8, True),
                       ("radiator", 1, 1, 0.3, True)],
    RoomType.BATHROOM: [("toilet", 1, 1, 1.0, True), ("bathtub", 1, 1, 0.6, True),
                        ("shower", 1, 1, 0.6, True), ("washing_machine", 1, 1, 0.3, True),
                        ("radiator", 1, 1, 0.7, True), ("bin", 1, 1, 0.5, True)],
    RoomType.OFFICE: [("piano", 1, 1, 0.3, True), ("bin", 1, 1, 0.7, True),
                      ("radiator", 1, 1, 0.5, True), ("lamp", 1, 1, 0.3, True)],
    RoomType.HALL: [("radiator", 1, 1, 0.4, True), ("bin", 1, 1, 0.2, True),
                    ("lamp", 1, 1, 0.2, True)],
}  # fmt: skip
# pieces on hosts: room type -> [(category, probability)]
_SURFACE_PLAN: dict[RoomType, list[tuple[str, float]]] = {
    RoomType.LIVING: [("tv", 0.8), ("lamp", 0.6), ("picture", 0.3), ("computer", 0.15),
                      ("clock", 0.1)],
    RoomType.BEDROOM: [("lamp", 0.8), ("clock", 0.5), ("tv", 0.2), ("computer", 0.2),
                       ("picture", 0.3)],
    RoomType.KITCHEN: [("oven", 0.3), ("computer", 0.1), ("clock", 0.1)],
    RoomType.BATHROOM: [],
    RoomType.OFFICE: [("computer", 1.0), ("lamp", 0.7), ("picture", 0.3), ("clock", 0.2)],
    RoomType.HALL: [("lamp", 0.3), ("picture", 0.3), ("clock", 0.2)],
}  # fmt: skip
# wall pieces: room type -> [(category, min, max, probability)]
_WALL_PLAN: dict[RoomType, list[tuple[str, int, int, float]]] = {
    RoomType.LIVING: [("picture", 1, 3, 0.9), ("clock", 1, 1, 0.4), ("tv", 1, 1, 0.3),
                      ("mirror", 1, 1, 0.3)],
    RoomType.BEDROOM: [("picture", 1, 2, 0.7), ("mirror", 1, 1, 0.5), ("clock", 1, 1, 0.3)],
    RoomType.KITCHEN: [("clock", 1, 1, 0.6), ("picture", 1, 1, 0.3)],
    RoomType.BATHROOM: [("mirror", 1, 1, 0.9)],
    RoomType.OFFICE: [("picture", 1, 2, 0.6), ("clock", 1, 1, 0.4)],
    RoomType.HALL: [("mirror", 1, 1, 0.5), ("picture", 1, 2, 0.6), ("clock", 1, 1, 0.3)],
}  # fmt: skip
_RUG_PROB = {RoomType.LIVING: 0.7, RoomType.BEDROOM: 0.5, RoomType.KITCHEN: 0.2,
             RoomType.BATHROOM: 0.6, RoomType.OFFICE: 0.3, RoomType.HALL: 0.5}  # fmt: skip
_WINDOW_PROB = 0.75  # per outside wall of a room (bathrooms: half as often)
# hosts of surface pieces and clutter, and the highest top they may have (m)
_HOSTS = frozenset({"table", "counter", "drawers", "cabinet", "shelving"})
_MAX_HOST_TOP_M = 1.3
_MIN_HOST_TOP_M = 0.35
# the height of a wall piece's bottom edge (m): category -> (low, high)
_WALL_Z = {"picture": (1.2, 1.55), "mirror": (1.0, 1.3), "clock": (1.55, 1.9), "tv": (1.0, 1.2)}
_TRIES = 30
_SMALL_PLANT_M = 0.45  # plants this small (each side) go on surfaces as clutter


@dataclass
class _Extras:
    """The running state of one world's extras."""

    house: House
    rng: np.random.Generator
    pool: str
    furniture: object
    variety: float
    labelled: frozenset[str]
    placed: list[Placement]  # all placements so far: the paper's, then ours
    clutter: list[Placement] = field(default_factory=list)
    next_id: int = 1

    def add(self, p: Placement) -> None:
        """Keep ``p`` as an instance of its category, or as void clutter (instance 0)."""
        if p.category in self.labelled:
            p.instance_id = self.next_id
            self.next_id += 1
            self.placed.append(p)
        else:
            p.instance_id = 0
            self.clutter.append(p)

    def models(self, category: str, mount: str | None = None) -> list:
        ms = self.furniture.models_for(category, self.pool)  # type: ignore[attr-defined]
        return [m for m in ms if mount is None or m.mount == mount]

    def in_room(self, room: int) -> list[Placement]:
        return [p for p in self.placed + self.clutter if p.room == room]


def furnish_extras(
    house: House,
    placements: list[Placement],
    rng: np.random.Generator,
    pool: str,
    furniture: object,
    categories: CategorySet,
    clutter: bool,
    variety: float = 0.0,
) -> tuple[list[Placement], list[Placement]]:
    """(new instances, void clutter) for a furnished house (see the module doc).

    ``placements``: the paper's furniture from ``furnish`` (not changed); ``furniture``: the
    ``sim.furniture`` module. New instances get ids after the largest in ``placements``.
    """
    first_id = max((p.instance_id for p in placements), default=0) + 1
    ex = _Extras(house, rng, pool, furniture, variety, frozenset(categories.categories),
                 list(placements), next_id=first_id)  # fmt: skip
    n0 = len(ex.placed)
    if categories is CategorySet.ALL:
        _door_leaves(ex)
        for room in house.rooms:
            _floor_pieces(ex, room)
        for room in house.rooms:
            _windows(ex, room)
            for cat, cmin, cmax, prob in _WALL_PLAN[room.type]:
                if rng.random() < prob:
                    for _ in range(int(rng.integers(cmin, cmax + 1))):
                        _wall_piece(ex, room, cat)
            for cat, prob in _SURFACE_PLAN[room.type]:
                if rng.random() < prob:
                    _surface_piece(ex, room, ex.models(cat, "surface"))
            if rng.random() < _RUG_PROB[room.type]:
                _rug(ex, room)
    if clutter:
        for room in house.rooms:
            _clutter(ex, room)
    return ex.placed[n0:], ex.clutter


# --- door leaves -------------------------------------------------------------------------------


def _door_leaves(ex: _Extras) -> None:
    """An open leaf at each door: hinged at one jamb, swung 90 degrees into one of its rooms."""
    models = ex.models("door", "door")
    if not models:
        return
    t2 = ex.house.config.wall_thickness_m / 2
    for d in ex.house.doors:
        m = models[int(ex.rng.integers(len(models)))]
        lw = d.hi - d.lo - 0.04  # the leaf's width: the opening less its gaps
        scale = (lw / m.width_m, 1.0, (d.height - 0.02) / m.height_m)
        mesh = ex.furniture.load_mesh(m).varied(scale, (1.0, 1.0, 1.0))  # type: ignore[attr-defined]
        room = ex.house.rooms[d.a if ex.rng.random() < 0.5 else d.b]
        hinge_lo = ex.rng.random() < 0.5
        along = d.lo + 0.025 if hinge_lo else d.hi - 0.025  # the leaf's plane, just inside a jamb
        if d.axis == "x":  # the wall is x = c: the open leaf runs along x into the room
            inward = 1.0 if abs(d.c - room.rect.x0) < 1e-6 else -1.0
            x, y, yaw = d.c + inward * (t2 + lw / 2), along, 0.0 if inward > 0 else math.pi
        else:
            inward = 1.0 if abs(d.c - room.rect.y0) < 1e-6 else -1.0
            x, y = along, d.c + inward * (t2 + lw / 2)
            yaw = math.pi / 2 if inward > 0 else -math.pi / 2
        size = (lw, 0.05, d.height - 0.02)  # its footprint: the leaf, not the handles
        ex.add(Placement(0, "door", m.key, m.name, room.index, x, y, 0.0, yaw, size, mesh))


# --- floor pieces ------------------------------------------------------------------------------


def _space(ex: _Extras, room: Room) -> _RoomSpace:
    """The room's occupancy with what already stands on its floor."""
    space = _RoomSpace(ex.house, room)
    space.taken = [p.footprint for p in ex.placed if p.room == room.index and p.blocks
                   and p.category != "cushion"]  # fmt: skip
    return space


def _floor_pieces(ex: _Extras, room: Room) -> None:
    space = _space(ex, room)
    for cat, cmin, cmax, prob, wall in _FLOOR_PLAN[room.type]:
        if ex.rng.random() >= prob:
            continue
        models = ex.models(cat, "floor")
        if not models:
            continue
        for _ in range(int(ex.rng.integers(cmin, cmax + 1))):
            p = _place_one(space, room, cat, wall, ex.rng, ex.pool, ex.furniture, 0, ex.variety,
                           models=models)  # fmt: skip
            if p is not None:
                ex.add(p)


def _rug(ex: _Extras, room: Room) -> None:
    """A rug anywhere on the room's floor (under furniture too), clear of other rugs."""
    models = ex.models("rug", "rug")
    inner = room.rect.shrink(ex.house.config.wall_thickness_m / 2 + 0.15)
    rugs = [p.footprint for p in ex.placed if p.room == room.index and p.category == "rug"]
    for _ in range(_TRIES):
        if not models:
            return
        m = models[int(ex.rng.integers(len(models)))]
        yaw = float(ex.rng.integers(4)) * math.pi / 2
        w, d = (m.depth_m, m.width_m) if abs(math.sin(yaw)) > 0.5 else (m.width_m, m.depth_m)
        if inner.w < w or inner.h < d:
            continue
        x = float(ex.rng.uniform(inner.x0 + w / 2, inner.x1 - w / 2))
        y = float(ex.rng.uniform(inner.y0 + d / 2, inner.y1 - d / 2))
        p = Placement(0, "rug", m.key, m.name, room.index, x, y, 0.0, yaw,
                      (m.width_m, m.depth_m, m.height_m), None, blocks=False)  # type: ignore[arg-type]  # fmt: skip
        if any(p.footprint.overlaps(r) for r in rugs):
            continue
        p.mesh = ex.furniture.load_mesh(m)  # type: ignore[attr-defined]
        ex.add(p)
        return


# --- wall pieces -------------------------------------------------------------------------------


def _outside_walls(house: House, room: Room) -> list[int]:
    """The room's sides (0..3 = +y, -y, +x, -x, as ``_wall_pose``) on the house's outline."""
    r, out = room.rect, []
    for k, on in enumerate((abs(r.y1 - house.depth) < 1e-6, abs(r.y0) < 1e-6,
                            abs(r.x1 - house.width) < 1e-6, abs(r.x0) < 1e-6)):  # fmt: skip
        if on:
            out.append(k)
    return out


def _door_spans(house: House, room: Room, wall: int) -> list[tuple[float, float]]:
    """(lo, hi) along the wall of each door opening in side ``wall`` of ``room``."""
    r = room.rect
    axis, c = (("y", r.y1), ("y", r.y0), ("x", r.x1), ("x", r.x0))[wall]
    return [(d.lo, d.hi) for d in house.doors
            if room.index in (d.a, d.b) and d.axis == axis and abs(d.c - c) < 1e-6]  # fmt: skip


def _wall_fits(ex: _Extras, room: Room, wall: int, p: Placement) -> bool:
    """No door opening behind ``p``, nothing in front of or on the wall where it hangs."""
    fp = p.footprint
    lo, hi = (fp.x0, fp.x1) if wall < 2 else (fp.y0, fp.y1)
    if any(lo < b + 0.1 and a - 0.1 < hi for a, b in _door_spans(ex.house, room, wall)):
        return False
    z0, z1 = p.z, p.z + p.size[2]
    probe = Rect(fp.x0 - 0.05, fp.y0 - 0.05, fp.x1 + 0.05, fp.y1 + 0.05)
    for q in ex.in_room(room.index):
        if q.category in ("rug", "door") or not probe.overlaps(q.footprint):
            continue
        if q.z < z1 + 0.05 and q.z + q.size[2] > z0 - 0.05:
            return False
    return True


def _hang(ex: _Extras, room: Room, category: str, m, walls: list[int], z_range) -> bool:
    """Hang model ``m`` on one of ``walls`` with its bottom edge in ``z_range``; True if hung."""
    space = _space(ex, room)
    for _ in range(_TRIES):
        wall = walls[int(ex.rng.integers(len(walls)))]
        span = space.inner.w if wall < 2 else space.inner.h
        if span < m.width_m + 0.4:
            continue
        along = float(ex.rng.uniform(0.2 / span, 1 - 0.2 / span))
        x, y, yaw = _wall_pose(space, wall, along, m.width_m, m.depth_m)
        z = float(ex.rng.uniform(*z_range))
        p = Placement(0, category, m.key, m.name, room.index, x, y, z, yaw,
                      (m.width_m, m.depth_m, m.height_m), None, blocks=False)  # type: ignore[arg-type]  # fmt: skip
        if _wall_fits(ex, room, wall, p):
            p.mesh = ex.furniture.load_mesh(m)  # type: ignore[attr-defined]
            ex.add(p)
            return True
    return False


def _windows(ex: _Extras, room: Room) -> None:
    models = ex.models("window", "window")
    prob = _WINDOW_PROB / (2 if room.type is RoomType.BATHROOM else 1)
    for wall in _outside_walls(ex.house, room):
        if models and ex.rng.random() < prob:
            m = models[int(ex.rng.integers(len(models)))]
            top = ex.house.config.wall_height_m - 0.2
            _hang(ex, room, "window", m, [wall], (0.8, max(0.8, min(0.95, top - m.height_m))))


def _wall_piece(ex: _Extras, room: Room, category: str) -> None:
    models = ex.models(category, "wall")
    if models:
        m = models[int(ex.rng.integers(len(models)))]
        _hang(ex, room, category, m, [0, 1, 2, 3], _WALL_Z[category])


# --- pieces on surfaces ------------------------------------------------------------------------


def _host_top(host: Placement, rng: np.random.Generator) -> tuple[float, np.ndarray] | None:
    """(the host's top height above its base, (N, 3) local surface points near that top), or
    None when its top is out of reach."""
    pts = _surface_samples(host.mesh, 20000, rng)
    top = float(pts[:, 2].max())
    if not _MIN_HOST_TOP_M <= host.z + top <= _MAX_HOST_TOP_M:
        return None
    return top, pts[pts[:, 2] > top - 0.01]  # the top sheet, not its underside


def _surface_piece(ex: _Extras, room: Room, models: list, hosts: list | None = None) -> bool:
    """A model from ``models`` on the flat top of one of the room's hosts; True if placed."""
    if hosts is None:
        hosts = [p for p in ex.placed if p.room == room.index and p.category in _HOSTS]
    if not models or not hosts:
        return False
    for _ in range(_TRIES // 3):
        host = hosts[int(ex.rng.integers(len(hosts)))]
        got = _host_top(host, ex.rng)
        if got is None:
            continue
        top, pts = got
        m = models[int(ex.rng.integers(len(models)))]
        variant = _variant(ex.rng, ex.variety)
        sx, sy, sz = (1.0, 1.0, 1.0) if variant is None else variant[0]
        w, d, h = m.width_m * sx, m.depth_m * sy, m.height_m * sz
        turn = 0.0 if m.category not in ("clutter", "plant") else float(ex.rng.integers(4))
        lw, ld = (d, w) if int(turn) % 2 else (w, d)  # the piece's extent in the host's frame
        hw, hd = host.size[0] / 2 - lw / 2 - 0.02, host.size[1] / 2 - ld / 2 - 0.02
        if hw <= 0 or hd <= 0:
            continue
        lx, ly = float(ex.rng.uniform(-hw, hw)), float(ex.rng.uniform(-hd, hd))
        under = pts[(np.abs(pts[:, 0] - lx) < lw / 2) & (np.abs(pts[:, 1] - ly) < ld / 2)]
        if len(under) < 2:
            continue  # not over the flat top
        c, s = math.cos(host.yaw), math.sin(host.yaw)
        p = Placement(0, m.category, m.key, m.name, room.index, host.x + c * lx - s * ly,
                      host.y + s * lx + c * ly, host.z + top, host.yaw + turn * math.pi / 2,
                      (w, d, h), None)  # type: ignore[arg-type]  # fmt: skip
        fp = p.footprint
        if any(fp.overlaps(q.footprint, 0.01) for q in ex.in_room(room.index)
               if abs(q.z - p.z) < 0.05 and q is not host):  # fmt: skip
            continue
        mesh = ex.furniture.load_mesh(m)  # type: ignore[attr-defined]
        p.mesh = mesh if variant is None else mesh.varied(*variant)
        ex.add(p)
        return True
    return False


def _clutter(ex: _Extras, room: Room) -> None:
    """Small things on the room's hosts and things on its walls (module doc)."""
    plants = ex.models("plant")
    small = ex.models("clutter")
    small += [m for m in plants if max(m.width_m, m.depth_m, m.height_m) <= _SMALL_PLANT_M]
    for cat in ("lamp", "computer", "picture", "clock", "tv"):
        small += ex.models(cat, "surface")
    hosts = [p for p in ex.placed if p.room == room.index and p.category in _HOSTS]
    for host in hosts:
        area = host.size[0] * host.size[1]
        for _ in range(int(ex.rng.integers(1, 3 + min(6, round(area / 0.25))))):
            _surface_piece(ex, room, small, [host])
    for _ in range(int(ex.rng.integers(0, 3))):
        cat = ("picture", "picture", "mirror", "clock")[int(ex.rng.integers(4))]
        _wall_piece(ex, room, cat)
