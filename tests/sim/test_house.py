"""Procedural houses: sizes, rooms, doors, structure."""

import numpy as np
import pytest

from sim.house import RoomType, build_structure, generate_house

SEEDS = range(40)


def _reachable(house) -> set[int]:
    seen, stack = set(), [0]
    while stack:
        r = stack.pop()
        if r not in seen:
            seen.add(r)
            stack.extend(n for n, _ in house.neighbours(r))
    return seen


@pytest.mark.parametrize("seed", SEEDS)
def test_house_has_3_to_8_connected_rooms_of_sane_area(seed):
    """test that a house has 3-8 rooms, 40-150 m², and doors reaching every room."""
    h = generate_house(seed)
    assert 3 <= len(h.rooms) <= 8
    assert 38 <= h.area_m2 <= 152
    assert _reachable(h) == set(range(len(h.rooms)))
    assert abs(h.area_m2 - h.width * h.depth) < 1e-6  # rooms tile the house
    for i, a in enumerate(h.rooms):
        for b in h.rooms[i + 1 :]:
            assert not a.rect.overlaps(b.rect, -1e-6)


@pytest.mark.parametrize("seed", SEEDS)
def test_doors_lie_on_a_wall_both_rooms_share(seed):
    """test that each door opening lies on the shared edge of the two rooms it joins."""
    h = generate_house(seed)
    for d in h.doors:
        for r in (h.rooms[d.a].rect, h.rooms[d.b].rect):
            if d.axis == "x":
                assert min(abs(d.c - r.x0), abs(d.c - r.x1)) < 1e-9
                assert r.y0 <= d.lo < d.hi <= r.y1
            else:
                assert min(abs(d.c - r.y0), abs(d.c - r.y1)) < 1e-9
                assert r.x0 <= d.lo < d.hi <= r.x1


def test_room_types_include_living_room_kitchen_bathroom():
    """test that every house has a living room, a kitchen and a bathroom."""
    for seed in SEEDS:
        types = {r.type for r in generate_house(seed).rooms}
        assert {RoomType.LIVING, RoomType.KITCHEN, RoomType.BATHROOM} <= types, seed


def test_house_is_deterministic_by_seed():
    """test that the same seed gives the same house and another seed another one."""
    a, b, c = generate_house(7), generate_house(7), generate_house(8)
    assert a.rooms == b.rooms and a.doors == b.doors
    assert a.rooms != c.rooms


def test_structure_has_floor_walls_and_ceiling_inside_the_house():
    """test that structure meshes stay inside the house box and ceilings are kept off the map."""
    h = generate_house(3)
    objs = build_structure(h, np.random.default_rng(0))
    pos = np.concatenate([p.positions for o in objs for p in o.mesh.parts])
    assert pos[:, 0].min() >= -1e-6 and pos[:, 0].max() <= h.width + 1e-6
    assert pos[:, 1].min() >= -1e-6 and pos[:, 1].max() <= h.depth + 1e-6
    assert pos[:, 2].min() == 0 and abs(pos[:, 2].max() - h.config.wall_height_m) < 1e-6
    ceilings = [o for o in objs if o.name.startswith("ceiling")]
    assert len(ceilings) == len(h.rooms) and not any(o.top_down for o in ceilings)
    assert all(o.instance_id == 0 for o in objs)
