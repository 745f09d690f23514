"""up=auto: the floor found in the depth of both real TUM sequences and of generated tours turned
any way, the accelerometer's convention, and recordings without a usable floor refused by name."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest

from storage._up import DepthEvidence, find_up
from storage.conventions import Intrinsics
from storage.exceptions import UpNotFound
from storage.sources import SourceOptions, Up
from storage.tourfile import TourFrame, read_frames
from storage.tours import scan_part
from storage.tum import TumOptions, TumSummary, _gravity_up, _pick, estimate_up, parse_camera
from tests.service._tours import make_parts
from tests.storage._recordings import write_foxglove

REAL = Path(__file__).resolve().parents[3] / "shared" / "real"
needs_real = pytest.mark.skipif(
    not (REAL / "fr3_cabinet").is_dir(), reason=f"the real TUM sequences are not at {REAL}"
)
Z = np.array([0.0, 0.0, 1.0])


def _deg(a: np.ndarray, b: np.ndarray) -> float:
    return math.degrees(math.acos(float(np.clip(np.dot(a, b), -1.0, 1.0))))


def _rotation(seed: int) -> np.ndarray:
    """(4, 4) a uniformly random rotation (QR of a Gaussian matrix) and a shift."""
    rng = np.random.default_rng(seed)
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q @ np.diag(np.sign(np.diag(r)))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = q, rng.normal(0, 3, 3)
    return m


def _evidence(frames: list[TourFrame], world: np.ndarray, crop_lower: bool = False):
    depth, c2ws = DepthEvidence(), []
    for f in frames:
        d = f.depth_m.copy()
        if crop_lower:
            d[d.shape[0] // 2 :] = 0.0  # only the upper half of each image
        c2ws.append(world @ f.c2w)
        depth.offer(d, f.intr, c2ws[-1])
    return c2ws, depth


@pytest.fixture(scope="module")
def tour(tmp_path_factory):
    whole, _ = make_parts(tmp_path_factory.mktemp("up-src"), frames=40, parts=1)
    return list(read_frames(whole))


@needs_real
@pytest.mark.parametrize(
    ("name", "camera"), [("tum_fr1_rpy_every3", "fr1"), ("fr3_cabinet", "fr3")]
)
def test_the_real_sequences_up_is_found_within_5_degrees(name, camera) -> None:
    """test that up=auto on both real TUM sequences finds the motion-capture +z within 5°."""
    est = estimate_up(REAL / name, TumOptions(camera=parse_camera(camera), every=1, up="auto"))
    assert _deg(est.up, Z) < 5.0, est.evidence
    assert 1.0 < est.floor.camera_height_m < 1.8  # the Kinect held at 1.1-1.6 m
    assert est.floor.below < 0.01


@needs_real
def test_the_kinect_accelerometer_points_up_in_the_world() -> None:
    """test that accelerometer.txt, read in the Kinect's convention and turned by the poses,
    points up (it chooses the floor in the rolling office, whose cameras are not level)."""
    folder = REAL / "tum_fr1_rpy_every3"
    opts = TumOptions(camera=parse_camera("fr1"), every=1, up="auto")
    g = _gravity_up(folder, _pick(folder, opts, TumSummary()), opts.max_dt)
    assert g is not None and len(g) > 200
    assert _deg(g.mean(0) / np.linalg.norm(g.mean(0)), Z) < 10.0
    est = estimate_up(folder, opts)
    assert "accelerometer" in est.evidence and "not level" in est.evidence["cameras"]


@pytest.mark.parametrize("seed", range(6))
def test_a_tour_turned_any_way_has_its_up_found(tour, seed) -> None:
    """test that a generated tour under a random rotation gets its floor's up back (to 1°)."""
    world = _rotation(seed)
    c2ws, depth = _evidence(tour, world)
    est = find_up(c2ws, depth)
    assert _deg(est.up, world[:3, :3] @ Z) < 1.0
    assert est.floor.camera_height_m == pytest.approx(1.5, abs=0.05)


def _rolled(frame: TourFrame, deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The frame's depth and pose as a camera rolled by ``deg`` about its optical axis would
    see it (the image turned about the principal point; square pixels)."""
    h, w = frame.depth_m.shape
    m = cv2.getRotationMatrix2D((frame.intr.cx, frame.intr.cy), deg, 1.0)
    d = cv2.warpAffine(frame.depth_m, m, (w, h), flags=cv2.INTER_NEAREST)
    a = math.radians(deg)  # the new image's rays are the old ones turned by a about z
    roll = np.eye(4)
    roll[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return d, frame.c2w @ roll


def test_a_camera_that_rolls_has_its_up_found_from_the_floor(tour) -> None:
    """test that cameras rolling up to ±40° (not level: the cameras' estimate is not trusted)
    still get the floor's up, chosen by their mean image-down."""
    rng = np.random.default_rng(0)
    world = _rotation(5)
    depth, c2ws = DepthEvidence(), []
    for f in tour:
        d, c2w = _rolled(f, float(rng.uniform(-40, 40)))
        c2ws.append(world @ c2w)
        depth.offer(d, f.intr, c2ws[-1])
    est = find_up(c2ws, depth)
    assert "not level" in est.evidence["cameras"]
    assert _deg(est.up, world[:3, :3] @ Z) < 1.0


def test_the_ingest_turns_a_rotated_recording_z_up(tour, tmp_path) -> None:
    """test that scan_part with up=auto turns a recording in an arbitrarily rotated world z-up."""
    world = _rotation(11)
    path = write_foxglove(tour, tmp_path / "t.mcap", edit_pose=lambda m: world @ m)
    scan = scan_part(path, source=SourceOptions(up=Up.AUTO))
    back = list(read_frames(path, roles=scan.roles))
    for a, b in zip(tour, back, strict=True):
        ez = b.c2w[:3, :3] @ a.c2w[:3, :3].T @ Z  # the original up in the turned-back world
        assert _deg(ez, Z) < 1.0


def test_a_tour_seeing_no_floor_is_refused_by_name(tour) -> None:
    """test that the frames cropped to their upper half (walls and ceiling) are refused, the
    error naming the cameras' estimate and the planes found."""
    c2ws, depth = _evidence(tour, _rotation(3), crop_lower=True)
    with pytest.raises(UpNotFound, match=r"up=auto: no floor found.*candidates: cameras.*plane"):
        find_up(c2ws, depth)


def test_a_camera_seeing_only_a_wall_is_refused(tour) -> None:
    """test that a level camera panning over a flat wall 2 m away has no floor."""
    intr = Intrinsics.from_hfov(160, 120, 70.0)
    v, u = np.mgrid[0:120, 0:160].astype(np.float64)
    depth, c2ws = DepthEvidence(), []
    for k in range(30):
        yaw = math.radians(-25 + 50 * k / 29)
        # optical axes in a z-up world: x right, y down, z forward, facing +y turned by yaw
        fwd = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
        right = np.array([math.cos(yaw), math.sin(yaw), 0.0])
        c2w = np.eye(4)
        c2w[:3, :3] = np.stack([right, -Z, fwd], 1)
        c2w[:3, 3] = (0.0, 0.0, 1.5)
        rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u)], -1)
        ray_y = rays @ c2w[:3, :3].T @ np.array([0, 1.0, 0])  # (H, W) world y per unit depth
        depth.offer((2.0 / ray_y).astype(np.float32), intr, c2w)  # the wall is y = 2 m
        c2ws.append(c2w)
    with pytest.raises(UpNotFound, match="no floor found"):
        find_up(c2ws, depth)


def test_an_accelerometer_that_disagrees_with_the_floor_is_refused(tour) -> None:
    """test that a floor 20° from the accelerometer's up is refused, naming both."""
    c2ws, depth = _evidence(tour, np.eye(4))
    tilted = np.array([math.sin(math.radians(20)), 0.0, math.cos(math.radians(20))])
    with pytest.raises(UpNotFound, match=r"no floor found.*within 10° of the accelerometer"):
        find_up(c2ws, depth, np.tile(tilted, (len(c2ws), 1)))
    good = np.tile([0.02, 0.0, 1.0], (len(c2ws), 1)) / math.hypot(0.02, 1.0)
    assert _deg(find_up(c2ws, depth, good).up, Z) < 1.0


def test_cameras_that_disagree_with_the_accelerometer_are_refused(tour) -> None:
    """test that level cameras 30° from the floor the accelerometer chose are refused."""
    c2ws, depth = _evidence(tour, np.eye(4))
    tilt = np.eye(4)
    a = math.radians(30)
    tilt[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    turned = []
    for c in c2ws:  # the cameras turned in place, the points left where they are
        t = c.copy()
        t[:3, :3] = tilt[:3, :3] @ c[:3, :3]
        turned.append(t)
    g = np.tile(Z, (len(c2ws), 1))
    with pytest.raises(UpNotFound, match=r"the floor and the cameras disagree by 30°"):
        find_up(turned, depth, g)
