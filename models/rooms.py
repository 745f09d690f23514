"""Rooms of a memory's map, with no learning: free space split at door-wide constrictions, each
room typed from what the decoded map shows in it.

1. **Space** is what a person could stand in or what stands on the floor: the observed cells
   less the *walls*, observed cells higher than ``wall_min_height_m`` above the floor that the
   decoded map calls void (a wall, a door leaf, a window sill seen from above: no category).
   Furniture is space (a bed is in its room). Holes of unobserved cells inside a room (under a
   chair, behind the sofa) are closed by ``close_m``, never across a wall.
2. **Room cores**: the space farther than half of ``door_width_m`` from anything that is not
   space (the distance transform): a door that wide or narrower has no core cell in it, so the
   cores of two rooms joined by a door are apart. A core smaller than ``min_core_m2`` (a niche,
   the open width of a door leaf) is dropped.
3. **Growing back**: each core grows into the space around it by geodesic dilation (a cell at a
   time, never through non-space) by ``grow_m``, a little more than the half door its edge is
   from the walls: far enough to reach its walls, not so far as to flood the floor of the next
   room seen through a door (a room seen only so is no room's until a core of its own is
   seen); space no core reaches (a closet narrower than a door) belongs to no room. A room
   under ``min_room_m2`` is dropped.
4. **Types** from the room's contents (`contents`): each category decoded on at least
   ``min_object_m2`` of the room is a cue for the room types that hold it (`TYPE_CUES`, by what
   rooms in a home are for: a bed makes a bedroom; a counter, an oven or a fridge a kitchen, a
   sink with them too; a toilet, a bath or a shower a bathroom, and a sink without a counter;
   a sofa, a TV, a fireplace or a piano a living room; a computer an office). The type is the
   one with the highest summed weight; a room with no cue is a ``hall`` when it is long and
   narrow (``hall_max_width_m``, ``hall_min_elongation``) and untyped (None) otherwise.

Names are the room types of `storage.conventions.ROOMS`. Pure numpy and OpenCV.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from storage.conventions import CATEGORIES, ROOMS, MapGeometry

__all__ = [
    "TYPE_CUES",
    "Room",
    "RoomConfig",
    "RoomMap",
    "contents",
    "room_type",
    "segment_rooms",
]

log = logging.getLogger(__name__)

# category -> {room type: weight}: 1 for what defines a room, less for what only hints at it
TYPE_CUES: dict[str, dict[str, float]] = {
    "bed": {"bedroom": 1.5},
    "counter": {"kitchen": 1.0},
    "oven": {"kitchen": 1.0},
    "fridge": {"kitchen": 1.0},
    "washing_machine": {"kitchen": 0.3, "bathroom": 0.3},
    "toilet": {"bathroom": 1.5},
    "bathtub": {"bathroom": 1.5},
    "shower": {"bathroom": 1.5},
    "sofa": {"living_room": 1.0},
    "tv": {"living_room": 0.8},
    "fireplace": {"living_room": 1.0},
    "piano": {"living_room": 0.8},
    "cushion": {"living_room": 0.2},
    "computer": {"office": 1.0},
    "drawers": {"bedroom": 0.2},
}
# a sink is a kitchen's with a counter beside it and a bathroom's without one
SINK_WITH_COUNTER, SINK_ALONE = ("kitchen", 0.5), ("bathroom", 0.8)
assert {t for cues in TYPE_CUES.values() for t in cues} <= set(ROOMS)
assert set(TYPE_CUES) <= set(CATEGORIES)


@dataclass(frozen=True)
class RoomConfig:
    """The segmentation's parameters, from the sizes of homes rather than fitted to houses:
    interior doors are 0.7-0.9 m wide (1.0 m leaves the widest a margin), the smallest room
    (a WC) is about 1.5 m², a door leaf or a niche opens well under 0.5 m² of core."""

    door_width_m: float = 1.0
    wall_min_height_m: float = 1.2  # void above this is structure (walls, door leaves)
    close_m: float = 0.1  # unobserved holes this wide inside a room are closed
    # how far a room grows from its core: past the core's edge (half a door from the walls)
    # to the walls, and no farther: floor seen through a door, beyond it, is no room's
    grow_m: float = 0.7
    min_core_m2: float = 0.5
    min_room_m2: float = 1.5
    min_object_m2: float = 0.04  # a category decoded on less of a room is no cue (5 x 5 cells)
    hall_max_width_m: float = 2.0  # a hall: typical width (2 x mean distance to its edge) ...
    hall_min_elongation: float = 2.0  # ... and length over width at least this

    def __post_init__(self) -> None:
        for name in ("door_width_m", "min_core_m2", "min_room_m2", "min_object_m2"):
            if getattr(self, name) <= 0:
                raise ValueError(f"RoomConfig.{name} must be > 0, got {getattr(self, name)}")


@dataclass(frozen=True)
class Room:
    """One room: its label in `RoomMap.labels`, type (a `ROOMS` name or None), name (the type,
    numbered when the map has several of it: "bedroom 2"), area (m²), centroid (world x, y m)
    and contents (category -> decoded area in m², largest first)."""

    label: int
    type: str | None
    name: str
    area_m2: float
    centroid_m: tuple[float, float]
    contents: dict[str, float]


@dataclass(frozen=True)
class RoomMap:
    """labels: (rows, cols) int32, 0 = no room, k = ``rooms[k - 1]``; space: (rows, cols) bool,
    the free space and furniture the rooms were cut from."""

    geom: MapGeometry
    labels: np.ndarray
    space: np.ndarray
    rooms: tuple[Room, ...]

    def mask(self, room: Room) -> np.ndarray:
        """(rows, cols) bool the room's cells."""
        return self.labels == room.label

    def of_type(self, room_type: str) -> list[Room]:
        return [r for r in self.rooms if r.type == room_type]

    def types(self) -> list[str]:
        """The room types found, in `ROOMS` order."""
        found = {r.type for r in self.rooms}
        return [t for t in ROOMS if t in found]

    def nearest(self, within_m: float) -> np.ndarray:
        """(rows, cols) int32 the label of the nearest room cell (Euclidean) for every cell
        at most ``within_m`` from a room, 0 farther (and everywhere for a map without
        rooms): a wardrobe against a wall, cut from the space as structure, is in the room
        it stands against; the floor of a room seen only through a door is in none."""
        if not self.rooms:
            return np.zeros_like(self.labels)
        outside = (self.labels == 0).astype(np.uint8)
        dist, idx = cv2.distanceTransformWithLabels(outside, cv2.DIST_L2, 5,
                                                    labelType=cv2.DIST_LABEL_PIXEL)  # fmt: skip
        # idx numbers the zero pixels (room cells) 1.. in row-major order
        zero_labels = self.labels[outside == 0]
        near = zero_labels[idx - 1].astype(np.int32)
        near[dist * self.geom.cell_m > within_m] = 0
        return near

    def rooms_of(self, mask: np.ndarray, within_m: float = 0.6) -> list[tuple[Room, float]]:
        """The rooms a (rows, cols) mask lies in, with the share of its cells in each (cells
        in no room count for the nearest room within ``within_m``, the depth of a wardrobe
        or a bookcase against a wall), largest share first; cells farther from every room
        are in none (the shares then sum to less than 1)."""
        cells = mask.astype(bool)
        n = int(cells.sum())
        if n == 0 or not self.rooms:
            return []
        lab = self.labels[cells]
        if (lab == 0).any():
            lab = np.where(lab == 0, self.nearest(within_m)[cells], lab)
        counts = np.bincount(lab, minlength=len(self.rooms) + 1)[1:]
        order = np.argsort(-counts, kind="stable")
        return [(self.rooms[i], round(float(counts[i]) / n, 4)) for i in order if counts[i]]


def contents(
    classes: np.ndarray, room: np.ndarray, cell_m: float, min_m2: float
) -> dict[str, float]:
    """category -> area (m²) decoded in a room, for the categories on at least ``min_m2``,
    largest first; classes: (rows, cols) class ids (0 void, `CATEGORIES` order + 1)."""
    counts = np.bincount(classes[room].astype(np.int64), minlength=len(CATEGORIES) + 1)
    out = {CATEGORIES[k - 1]: round(float(counts[k]) * cell_m**2, 4)
           for k in range(1, min(len(counts), len(CATEGORIES) + 1))
           if counts[k] * cell_m**2 >= min_m2}  # fmt: skip
    return dict(sorted(out.items(), key=lambda kv: -kv[1]))


def room_type(found: Sequence[str], width_m: float, elongation: float,
              cfg: RoomConfig) -> str | None:  # fmt: skip
    """A room's type from the categories found in it (`TYPE_CUES`), else its shape."""
    score: dict[str, float] = {}
    for cat in found:
        for t, w in TYPE_CUES.get(cat, {}).items():
            score[t] = score.get(t, 0.0) + w
    if "sink" in found:
        t, w = SINK_WITH_COUNTER if "counter" in found else SINK_ALONE
        score[t] = score.get(t, 0.0) + w
    if score:
        return max(ROOMS, key=lambda t: (score.get(t, 0.0), -ROOMS.index(t)))
    if width_m <= cfg.hall_max_width_m and elongation >= cfg.hall_min_elongation:
        return "hall"
    return None


def _disc(radius_cells: int) -> np.ndarray:
    d = 2 * radius_cells + 1
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (d, d))


def free_space(observed: np.ndarray, height_m: np.ndarray, classes: np.ndarray,
               geom: MapGeometry, cfg: RoomConfig) -> np.ndarray:  # fmt: skip
    """(rows, cols) bool the space rooms are cut from (step 1 of the module docstring)."""
    walls = observed & (classes == 0) & (height_m > cfg.wall_min_height_m)
    space = observed & ~walls
    k = max(1, round(cfg.close_m / geom.cell_m / 2))
    closed = cv2.morphologyEx(space.astype(np.uint8), cv2.MORPH_CLOSE, _disc(k)) > 0
    return closed & ~walls


def _grow(seeds: np.ndarray, space: np.ndarray, steps: int) -> np.ndarray:
    """Geodesic growth of int32 labels within ``space``, ``steps`` cells at most or until
    nothing changes (where fronts meet, the higher label takes the tie cell)."""
    labels = seeds.copy()
    free = space & (labels == 0)
    kernel = np.ones((3, 3), np.uint8)
    for _ in range(steps):
        grown = cv2.dilate(labels.astype(np.float32), kernel).astype(np.int32)
        new = free & (grown > 0)
        if not new.any():
            break
        labels[new] = grown[new]
        free &= ~new
    return labels


def segment_rooms(observed: np.ndarray, height_m: np.ndarray, classes: np.ndarray,
                  geom: MapGeometry, cfg: RoomConfig | None = None) -> RoomMap:  # fmt: skip
    """The rooms of a map (module docstring). observed: (rows, cols) bool; height_m: (rows,
    cols) float, each observed cell's highest point above the floor; classes: (rows, cols)
    class ids of the decoded map (0 void)."""
    cfg = cfg or RoomConfig()
    shape = (geom.rows, geom.cols)
    for name, a in (("observed", observed), ("height_m", height_m), ("classes", classes)):
        if a.shape != shape:
            raise ValueError(f"{name} is {a.shape}, the map is {shape}")
    observed = observed.astype(bool)
    space = free_space(observed, height_m, classes, geom, cfg)
    cell2 = geom.cell_m**2
    if not space.any():
        return RoomMap(geom, np.zeros(shape, np.int32), space, ())
    # distance from anything that is not space, the map's edge included (padding)
    padded = np.pad(space.astype(np.uint8), 1)
    dist_m = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1] * geom.cell_m
    cores = (dist_m > cfg.door_width_m / 2).astype(np.uint8)
    n, core_labels, stats, _ = cv2.connectedComponentsWithStats(cores, connectivity=8)
    seeds = np.zeros(shape, np.int32)
    k = 0
    for i in range(1, n):
        if stats[i, cv2.CC_STAT_AREA] * cell2 >= cfg.min_core_m2:
            k += 1
            seeds[core_labels == i] = k
    labels = _grow(seeds, space, round(cfg.grow_m / geom.cell_m))
    rooms: list[Room] = []
    final = np.zeros(shape, np.int32)
    kept: list[tuple[np.ndarray, str | None, dict[str, float], float, tuple[float, float]]] = []
    for lab in range(1, k + 1):
        m = labels == lab
        area = float(m.sum()) * cell2
        if area < cfg.min_room_m2:
            continue
        rows, cols = np.nonzero(m)
        x, y = geom.cell_centre(rows, cols)
        # a long rectangle w x l: the mean distance to its edge is about w / 4
        width = max(4.0 * float(dist_m[m].mean()), geom.cell_m)
        length = area / width
        found = contents(classes, m, geom.cell_m, cfg.min_object_m2)
        t = room_type(list(found), width, length / width, cfg)
        kept.append((m, t, found, area, (round(float(x.mean()), 4), round(float(y.mean()), 4))))
    by_type: dict[str | None, int] = {}
    for _, t, *_ in kept:
        by_type[t] = by_type.get(t, 0) + 1
    seen: dict[str | None, int] = {}
    for i, (m, t, found, area, centroid) in enumerate(kept, start=1):
        final[m] = i
        seen[t] = seen.get(t, 0) + 1
        base = t.replace("_", " ") if t else "room"
        name = f"{base} {seen[t]}" if by_type[t] > 1 or t is None else base
        rooms.append(Room(i, t, name, round(area, 4), centroid, found))
    log.debug("rooms: %s", ", ".join(r.name for r in rooms))
    return RoomMap(geom, final, space, tuple(rooms))
