"""Furnishing and coverage tours."""

import dataclasses
import hashlib
import itertools
import math

import numpy as np
import pytest

from sim.house import RoomType
from sim.placement import furnish
from sim.tour import (
    CameraConfig,
    TourConfig,
    WalkableGrid,
    camera_config,
    camera_pose,
    camera_poses,
    camera_track,
    parse_range,
    plan_tour,
)
from sim.world import generate_world

from .conftest import SMALL


def test_furniture_is_inside_rooms_and_never_overlaps(small_world):
    """test that no two floor-standing pieces overlap and each lies inside its room."""
    w = small_world
    t2 = w.house.config.wall_thickness_m / 2
    ground = [p for p in w.placements if p.category != "cushion"]
    for p in ground:
        assert w.house.rooms[p.room].rect.shrink(t2 - 1e-6).contains(p.footprint), p.key
    for i, a in enumerate(ground):
        for b in ground[i + 1 :]:
            if {a.category, b.category} == {"chair", "table"}:
                continue  # chairs tuck under tables
            assert not a.footprint.overlaps(b.footprint, -1e-6), (a.key, b.key)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rooms_get_their_furniture(seed):
    """test that beds stand in bedrooms, sinks only in kitchens/bathrooms, cushions on hosts."""
    w = generate_world(seed, "train")
    types = {r.index: r.type for r in w.house.rooms}
    by_id = {p.instance_id: p for p in w.placements}
    for p in w.placements:
        if p.category == "bed":
            assert types[p.room] is RoomType.BEDROOM
        if p.category == "sink":
            assert types[p.room] in (RoomType.KITCHEN, RoomType.BATHROOM)
        if p.category == "counter":
            assert types[p.room] is RoomType.KITCHEN
        if p.category == "cushion":
            hosts = [
                h
                for h in by_id.values()
                if h.category in ("sofa", "bed", "chair") and h.footprint.overlaps(p.footprint)
            ]
            assert hosts and p.z > 0.1, p  # resting on the host, not the floor
    cats = {p.category for p in w.placements}
    assert {"sink", "counter", "sofa", "table"} <= cats


def test_test_houses_use_test_models_only():
    """test that a test-split house holds no model from the train pool."""
    from sim import furniture

    train = {m.key for m in furniture.catalog() if m.pool == "train"}
    w = generate_world(3, "test")
    keys = {p.key for p in w.placements if not p.key.startswith("procedural")}
    assert keys and not keys & train


def test_tour_steps_are_the_papers_actions(small_world):
    """test that consecutive poses differ by one forward 10 cm step or one 9 degree turn."""
    poses = small_world.poses2d
    turns = forwards = 0
    for a, b in itertools.pairwise(poses):
        moved = math.hypot(b.x - a.x, b.y - a.y)
        dh = (b.heading - a.heading + math.pi) % (2 * math.pi) - math.pi
        if moved > 1e-9:
            assert abs(moved - 0.1) < 1e-9 and abs(dh) < 1e-9
            forwards += 1
        else:
            assert abs(abs(dh) - math.radians(9)) < 1e-9
            turns += 1
    assert forwards > 50 and turns > 40


def test_tour_stays_walkable_and_visits_every_room(small_world):
    """test that every pose lies in the free space and the tour enters every room."""
    w = small_world
    grid = WalkableGrid(w.house, w.placements, 0.1)
    assert all(grid.is_free(p.x, p.y) for p in w.poses2d)
    for room in w.house.rooms:
        r = room.rect
        assert any(r.x0 < p.x < r.x1 and r.y0 < p.y < r.y1 for p in w.poses2d), room


def test_full_houses_give_tours_of_hundreds_to_thousands_of_steps():
    """test that default houses give tours of about 1,000 to 3,000 steps."""
    for seed in (10, 11):
        w = generate_world(seed, "train")
        assert 1000 <= len(w.c2w) <= 3001, (seed, len(w.c2w))


def test_camera_pose_follows_the_optical_convention():
    """test that the camera looks along the heading, pitched down, with image y pointing down."""
    from sim.tour import Pose2D

    cfg = TourConfig()
    c2w = camera_pose(Pose2D(1.0, 2.0, math.pi / 2), cfg)
    r = c2w[:3, :3]
    assert np.allclose(r.T @ r, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(r), 1)
    fwd, down, right = r[:, 2], r[:, 1], r[:, 0]
    assert fwd[1] > 0.9 and fwd[2] < 0  # along +y, pitched down
    assert down[2] < -0.9  # image down is world down
    assert right[0] > 0.99  # facing +y, right is +x
    assert np.allclose(c2w[:3, 3], [1.0, 2.0, 1.5])


def test_world_is_deterministic_by_seed():
    """test that a seed gives the same furniture, tour and lighting twice."""
    a = generate_world(4, "val", SMALL)
    b = generate_world(4, "val", SMALL)
    assert [(p.key, p.x, p.y, p.yaw) for p in a.placements] == [
        (p.key, p.x, p.y, p.yaw) for p in b.placements
    ]
    assert all(np.array_equal(x, y) for x, y in zip(a.c2w, b.c2w, strict=True))
    assert a.lighting == b.lighting


def test_furnish_consumes_only_its_rng():
    """test that furnishing twice from equal generators gives equal placements."""
    from sim import furniture
    from sim.house import generate_house

    h = generate_house(9)
    a = furnish(h, np.random.default_rng(1), "train", furniture)
    b = furnish(h, np.random.default_rng(1), "train", furniture)
    assert [(p.key, p.x, p.y) for p in a] == [(p.key, p.x, p.y) for p in b]
    poses_a, _ = plan_tour(h, a, np.random.default_rng(2))
    poses_b, _ = plan_tour(h, b, np.random.default_rng(2))
    assert poses_a == poses_b


def height_pitch_roll(c2w: np.ndarray) -> tuple[float, float, float]:
    """Height (m), pitch (degrees down) and roll (degrees) of a camera-to-world pose."""
    right, down, fwd = c2w[:3, 0], c2w[:3, 1], c2w[:3, 2]
    pitch = math.degrees(math.asin(-fwd[2]))
    return float(c2w[2, 3]), pitch, math.degrees(math.atan2(-right[2], -down[2]))


def test_default_tour_poses_are_the_ones_tours_always_had(small_world):
    """test that the default camera gives bit-for-bit the poses of tours made before the camera
    could be configured (hash recorded from that code: 1578 poses of the small world)."""
    h = hashlib.sha256()
    for c2w in small_world.c2w:
        h.update(np.round(np.asarray(c2w), 9).astype(np.float64).tobytes())
    assert len(small_world.c2w) == 1578
    assert h.hexdigest() == "802d8edaf2b5028912e06900e8c32b6cd6df8ff191df7f107cf87bde6cb570bc"
    hpr = np.array([height_pitch_roll(c) for c in small_world.c2w])
    assert np.allclose(hpr, [1.5, 15.0, 0.0], atol=1e-9)


def test_handheld_camera_wobbles_within_its_ranges(small_world):
    """test that the handheld preset keeps every pose within 1.2-1.7 m, 5-35 degrees down and
    10 degrees of roll, and that height, pitch and roll change smoothly along the tour."""
    cfg = TourConfig(camera=CameraConfig.preset("handheld"))
    poses = camera_poses(small_world.poses2d, cfg, np.random.default_rng(0),
                         np.random.default_rng(1))  # fmt: skip
    hpr = np.array([height_pitch_roll(c) for c in poses])
    lo, hi = np.array([1.2, 5.0, -10.0]), np.array([1.7, 35.0, 10.0])
    assert np.all(hpr >= lo - 1e-9) and np.all(hpr <= hi + 1e-9)
    assert hpr[:, 0].std() > 0.01 and hpr[:, 1].std() > 1.0 and hpr[:, 2].std() > 1.0
    step = np.abs(np.diff(hpr, axis=0)).mean(axis=0)
    assert np.all(step < 0.5 * hpr.std(axis=0))  # a wobble (independent draws: 1.1 std)
    for c in poses:
        r = c[:3, :3]
        assert np.allclose(r.T @ r, np.eye(3), atol=1e-12)


def test_robot_camera_is_low_and_level_through_the_world():
    """test that a world toured by the robot preset has its camera at one height within
    0.3-1 m and one pitch within 0-15 degrees for the whole tour, never rolled."""
    cfg = dataclasses.replace(SMALL, tour=TourConfig(camera=CameraConfig.preset("robot")))
    world = generate_world(5, "train", cfg)
    hpr = np.array([height_pitch_roll(c) for c in world.c2w])
    assert 0.3 <= hpr[0, 0] <= 1.0 and 0.0 <= hpr[0, 1] <= 15.0
    assert np.allclose(hpr, hpr[0], atol=1e-9) and np.allclose(hpr[:, 2], 0.0, atol=1e-9)
    plain = generate_world(5, "train", SMALL)
    assert world.poses2d == plain.poses2d  # the same walk, another camera
    heights = {generate_world(5, "train", cfg).c2w[0][2, 3] for _ in range(2)}
    assert heights == {world.c2w[0][2, 3]}  # deterministic by seed


def test_camera_track_draws_only_when_the_camera_moves():
    """test that a fixed camera leaves its generator untouched and gives constant values."""
    rng = np.random.default_rng(3)
    track = camera_track(50, CameraConfig(), rng)
    assert np.array_equal(track, np.tile([1.5, 15.0, 0.0], (50, 1)))
    assert rng.random() == np.random.default_rng(3).random()
    moving = camera_track(50, CameraConfig(height_m=(0.5, 1.0)), np.random.default_rng(3))
    assert 0.5 <= moving[0, 0] <= 1.0 and np.all(moving[:, 0] == moving[0, 0])


def test_camera_config_refuses_impossible_ranges():
    """test that reversed, out-of-bounds ranges and negative wobbles are refused by name."""
    with pytest.raises(ValueError, match="height_m"):
        CameraConfig(height_m=(1.7, 1.2))
    with pytest.raises(ValueError, match="pitch_deg"):
        CameraConfig(pitch_deg=(0.0, 95.0))
    with pytest.raises(ValueError, match="wobble"):
        CameraConfig(wobble_roll_deg=-1.0)
    with pytest.raises(ValueError):
        CameraConfig.preset("drone")


def test_camera_options_replace_the_presets_ranges():
    """test that a range option (one number or LOW,HIGH) replaces that range of the preset and
    keeps the rest, and that malformed or impossible ones raise naming the option."""
    assert parse_range("1.5", "--camera-height") == (1.5, 1.5)
    assert parse_range("0.3,1.0", "--camera-height") == (0.3, 1.0)
    cam = camera_config("handheld", height_m=(0.5, 0.5))
    assert cam.height_m == (0.5, 0.5) and cam.roll_deg == CameraConfig.preset("handheld").roll_deg
    assert camera_config() == CameraConfig()
    with pytest.raises(ValueError, match="--camera-pitch"):
        parse_range("low", "--camera-pitch")
    with pytest.raises(ValueError, match="--camera-roll"):
        parse_range("1,2,3", "--camera-roll")
    with pytest.raises(ValueError, match="height_m"):
        camera_config("robot", height_m=(1.0, 0.3))
