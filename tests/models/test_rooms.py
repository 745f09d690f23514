"""Room segmentation on maps drawn by hand: walls, door gaps, furniture."""

from __future__ import annotations

import numpy as np
import pytest

from models.rooms import RoomConfig, room_type, segment_rooms
from storage.conventions import MapGeometry, category_id

CELL = 0.05  # m


def _house(width_m: float = 8.2, depth_m: float = 4.2, door_m: float | None = 0.9):
    """Two 4 x 4 m rooms side by side inside 0.1 m walls, the wall between them at x = 4.1 m
    with a door of ``door_m`` (None: no door) centred on it; everything observed.
    Returns (geom, observed, height_m, classes)."""
    geom = MapGeometry(0.0, 0.0, CELL, round(depth_m / CELL), round(width_m / CELL))
    observed = np.ones((geom.rows, geom.cols), bool)
    height = np.zeros((geom.rows, geom.cols), np.float32)
    t = 2  # wall cells (0.1 m)
    height[:t], height[-t:], height[:, :t], height[:, -t:] = 2.0, 2.0, 2.0, 2.0
    mid = geom.cols // 2
    height[:, mid - 1 : mid + 1] = 2.0
    if door_m is not None:
        half = round(door_m / CELL / 2)
        c = geom.rows // 2
        height[c - half : c + half, mid - 1 : mid + 1] = 0.0
    classes = np.zeros((geom.rows, geom.cols), np.uint8)
    return geom, observed, height, classes


def _put(classes, height, category: str, rows: slice, cols: slice, h: float) -> None:
    classes[rows, cols] = category_id(category)
    height[rows, cols] = h


def test_two_rooms_joined_by_a_door_are_two_rooms():
    """test that two rectangles joined by a 0.9 m door gap segment into two rooms, each
    covering its own rectangle's floor and nothing of the other."""
    geom, obs, h, cls = _house()
    rm = segment_rooms(obs, h, cls, geom)
    assert len(rm.rooms) == 2
    mid = geom.cols // 2
    left, right = sorted(rm.rooms, key=lambda r: r.centroid_m[0])
    lm, rmask = rm.mask(left), rm.mask(right)
    assert not lm[:, mid + 1 :].any() and not rmask[:, : mid - 1].any()
    inner = h == 0  # the floor
    for m, cols in ((lm, slice(0, mid - 1)), (rmask, slice(mid + 1, None))):
        floor = inner[:, cols]
        assert m[:, cols][floor].mean() > 0.95  # the room reaches its walls
        assert left.area_m2 == pytest.approx(4.0 * 4.0, rel=0.1)


def test_a_gap_wider_than_a_door_joins_the_rooms():
    """test that an opening wider than the door width (2 m) leaves one room, and a wall
    without a door two rooms."""
    geom, obs, h, cls = _house(door_m=2.0)
    assert len(segment_rooms(obs, h, cls, geom).rooms) == 1
    geom, obs, h, cls = _house(door_m=None)
    assert len(segment_rooms(obs, h, cls, geom).rooms) == 2


def test_a_bed_makes_a_bedroom_and_a_counter_with_a_sink_a_kitchen():
    """test that the room with a bed is typed bedroom, the one with a counter and a sink
    kitchen, and that their contents list what is decoded in them, largest first."""
    geom, obs, h, cls = _house()
    _put(cls, h, "bed", slice(10, 50), slice(5, 33), 0.5)  # 2 x 1.4 m in the left room
    _put(cls, h, "counter", slice(3, 15), slice(95, 125), 0.9)  # along the right room's wall
    _put(cls, h, "sink", slice(5, 11), slice(105, 113), 0.85)
    rm = segment_rooms(obs, h, cls, geom)
    left, right = sorted(rm.rooms, key=lambda r: r.centroid_m[0])
    assert (left.type, left.name) == ("bedroom", "bedroom")
    assert list(left.contents) == ["bed"]
    assert left.contents["bed"] == pytest.approx(40 * 28 * CELL**2)
    assert right.type == "kitchen" and list(right.contents) == ["counter", "sink"]
    assert rm.types() == ["bedroom", "kitchen"]
    assert [r for r, _ in rm.rooms_of(cls == category_id("bed"))] == [left]


def test_rooms_of_the_same_type_are_numbered_and_untyped_rooms_named_room():
    """test that two bedrooms are named 'bedroom 1' and 'bedroom 2', and that rooms with
    nothing in them are untyped (square) rooms named 'room N'."""
    geom, obs, h, cls = _house()
    rm = segment_rooms(obs, h, cls, geom)
    assert [(r.type, r.name) for r in rm.rooms] == [(None, "room 1"), (None, "room 2")]
    _put(cls, h, "bed", slice(10, 50), slice(5, 33), 0.5)
    _put(cls, h, "bed", slice(10, 50), slice(100, 128), 0.5)
    rm = segment_rooms(obs, h, cls, geom)
    assert sorted(r.name for r in rm.rooms) == ["bedroom 1", "bedroom 2"]


def test_a_long_narrow_empty_room_is_a_hall_and_a_sink_alone_a_bathroom():
    """test the typing rules on their own: shape for an empty room, a sink without a
    counter for a bathroom, a bed outweighing a sofa."""
    cfg = RoomConfig()
    assert room_type([], width_m=1.5, elongation=3.0, cfg=cfg) == "hall"
    assert room_type([], width_m=3.0, elongation=1.2, cfg=cfg) is None
    assert room_type(["sink"], 2.0, 1.0, cfg) == "bathroom"
    assert room_type(["sink", "counter"], 2.0, 1.0, cfg) == "kitchen"
    assert room_type(["bed", "sofa"], 3.0, 1.0, cfg) == "bedroom"


def test_unobserved_space_and_floor_seen_through_a_door_are_no_room():
    """test that unobserved cells belong to no room, and that floor seen only through a
    door, too narrow for a core of its own, is not flooded into the room it was seen from."""
    geom, obs, h, cls = _house()
    mid = geom.cols // 2
    obs[:, mid + 1 :] = False  # the right room unseen ...
    c = geom.rows // 2
    obs[c - 8 : c + 8, mid + 1 : mid + 40] = True  # ... but a strip of 0.8 m through the door
    rm = segment_rooms(obs, h, cls, geom)
    assert len(rm.rooms) == 1
    lab = rm.labels
    assert not lab[~obs].any()
    assert not lab[:, mid + 20 :].any()  # the strip beyond grow_m is no room's
    far = np.zeros_like(obs)
    far[c - 2 : c + 2, mid + 30 : mid + 36] = True  # 1.4 m beyond the wall: in no room
    assert rm.rooms_of(far) == []
    near = np.zeros_like(obs)
    near[c - 2 : c + 2, mid + 12 : mid + 16] = True  # within 0.6 m of the room's last cell
    assert [(r.label, share) for r, share in rm.rooms_of(near)] == [(1, 1.0)]


def test_mismatched_inputs_are_refused():
    """test that inputs not of the map's shape raise ValueError naming the input."""
    geom, obs, h, cls = _house()
    with pytest.raises(ValueError, match="height_m"):
        segment_rooms(obs, h[:-1], cls, geom)
    with pytest.raises(ValueError, match="door_width_m"):
        RoomConfig(door_width_m=0)
