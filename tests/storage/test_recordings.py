"""Recordings as they come: one generated tour written as Foxglove-protobuf, Foxglove-JSON and
ROS 2 MCAP reads to the same frames, memory and answers; convention mistakes are refused with a
sentence naming them."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from mcap.records import Channel, Message, Schema
from mcap.writer import Writer

from models.pipeline import Pipeline
from service.engine import _TINY_ENCODER, _TINY_LINGUNET_WIDTH, _TINY_MEMORY, _frames
from storage._mcapstream import iter_records
from storage.exceptions import InvalidTour
from storage.sources import OWN_ROLES, SourceOptions, Up, discover
from storage.tourfile import TourWriter, read_frames, read_ground_truth
from storage.tours import scan_part
from tests.service._tours import make_parts
from tests.storage._recordings import LINK_TO_OPTICAL, OPTICAL, write_foxglove, write_ros2

LOSSLESS = ("png", "rgb8", "bgr8")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    whole, _ = make_parts(tmp_path_factory.mktemp("rec-src"), frames=16, parts=1)
    return whole, list(read_frames(whole))


@pytest.fixture(scope="module")
def reference(source):
    """The tiny pipeline, questions, and the memory and answers of our own file."""
    whole, frames = source
    pipe = Pipeline.random_init(_TINY_ENCODER, _TINY_MEMORY, _TINY_LINGUNET_WIDTH, seed=0)
    qs = [q["question"] for q in read_ground_truth(whole).questions][:6]
    memory = pipe.update_memory(pipe.new_state(), _frames(frames))
    return pipe, qs, memory, pipe.answer_many(memory, qs)


VARIANTS = {
    "foxglove-protobuf png 16UC1 FrameTransform": ("fox", dict(color="png", depth="16UC1")),
    "foxglove-protobuf rgb8 32FC1 PoseInFrame": (
        "fox", dict(color="rgb8", depth="32FC1", pose="pose_in_frame")),
    "foxglove-protobuf bgr8 mono16 tf chain": (
        "fox", dict(color="bgr8", depth="mono16", pose="chain")),
    "foxglove-json png 32FC1 tf chain": (
        "fox", dict(json_encoding=True, color="png", depth="32FC1", pose="chain")),
    "foxglove-json bgr8 16UC1 PoseInFrame": (
        "fox", dict(json_encoding=True, color="bgr8", pose="pose_in_frame")),
    "foxglove-json jpeg 16UC1 FrameTransform": ("fox", dict(json_encoding=True, color="jpeg")),
    "ros2 rgb8 16UC1 tf chain": ("ros", dict(color="rgb8", depth="16UC1", pose="tf")),
    "ros2 bgr8 32FC1 tf chain": ("ros", dict(color="bgr8", depth="32FC1", pose="tf")),
    "ros2 png mono16 PoseStamped": ("ros", dict(color="png", depth="mono16",
                                                pose="pose_stamped")),
    "ros2 rgb8 32FC1 Odometry": ("ros", dict(color="rgb8", depth="32FC1", pose="odometry")),
    "ros2 rgb8 16UC1 big-endian tf chain": ("ros", dict(depth="16UC1", big_endian=True)),
    "ros2 rgb8 16UC1 tf chain, map->odom between frames": ("ros", dict(odom_between=True)),
    "ros2 tf chain, map->odom 80 ms apart around frames": ("ros", dict(odom_between=True,
                                                                    odom_offset_ns=40_000_000)),
}  # fmt: skip


def _write(kind: str, frames, path: Path, **kw) -> Path:
    return (write_foxglove if kind == "fox" else write_ros2)(frames, path, **kw)


# the first variant in the fast lane, every one in the whole suite
@pytest.mark.parametrize("variant", [v if i == 0 else pytest.param(v, marks=pytest.mark.slow)
                                     for i, v in enumerate(VARIANTS)])  # fmt: skip
def test_each_recording_reads_to_the_same_frames_memory_and_answers(
    source, reference, tmp_path, variant
) -> None:
    """test that a tour written another way reads (topics found by schema, poses through the
    tf chain) to the same frames, memory and answers as our own file."""
    _, frames = source
    kind, kw = VARIANTS[variant]
    path = _write(kind, frames, tmp_path / "rec.mcap", **kw)
    scan = scan_part(path)  # strict, with the convention checks
    assert scan.stamps_ns == [f.stamp_ns for f in frames]
    back = list(read_frames(path, roles=scan.roles))
    assert len(back) == len(frames)
    for a, b in zip(frames, back, strict=True):
        assert b.stamp_ns == a.stamp_ns and b.intr == a.intr
        np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-6)
        assert np.abs(b.depth_m - a.depth_m).max() <= 0.001
        if kw.get("color", "png") in LOSSLESS:
            assert np.array_equal(b.rgb, a.rgb)
        else:
            assert np.abs(b.rgb.astype(int) - a.rgb).mean() < 3
    pipe, qs, memory, answers = reference
    got = pipe.update_memory(pipe.new_state(), _frames(back))
    assert got.geom == memory.geom
    assert torch.equal(got.observed_map(), memory.observed_map())
    atol = 0.02 if kw.get("color") == "jpeg" else 1e-4
    assert torch.allclose(got.features.float(), memory.features.float(), atol=10 * atol)
    assert torch.allclose(pipe.answer_many(got, qs), answers, atol=atol)


def test_our_own_tours_are_read_as_before(source) -> None:
    """test that our own files get the fixed topics (not a discovery by schema)."""
    whole, _ = source
    assert discover(whole) == OWN_ROLES
    assert scan_part(whole).roles == OWN_ROLES


def _rot_x(deg: float) -> np.ndarray:
    a = math.radians(deg)
    m = np.eye(4)
    m[1:3, 1:3] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    return m


@pytest.mark.parametrize("up", ["y", "auto"])
def test_a_world_not_z_up_is_turned_z_up(source, tmp_path, up) -> None:
    """test that up=y turns a y-up world z-up, and up=auto (floor plane) a tilted one."""
    _, frames = source
    y_up = np.eye(4)
    y_up[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # z-up world -> y-up world
    world = y_up if up == "y" else _rot_x(17.0) @ y_up  # auto: tilted 17° more
    path = write_foxglove(frames, tmp_path / "t.mcap", edit_pose=lambda m: world @ m)
    scan = scan_part(path, source=SourceOptions(up=Up(up)))
    back = list(read_frames(path, roles=scan.roles))
    for a, b in zip(frames, back, strict=True):
        # the up axis is the original one (a turn about z is allowed: the map may be rotated)
        ez = b.c2w[:3, :3] @ np.linalg.inv(a.c2w[:3, :3]) @ np.array([0, 0, 1.0])
        assert math.degrees(math.acos(min(1.0, ez[2]))) < (1e-4 if up == "y" else 1.5)
    assert scan.positions is not None
    assert np.allclose(scan.positions, [b.c2w[:3, 3] for b in back])


MISTAKES = {
    "inverted pose": ("ros", dict(edit_pose=np.linalg.inv), "likely inverted"),
    "quaternion w first": ("fox", dict(quat_order="wxyz"), "(w, x, y, z) order"),
    "quaternion w first in a tf chain": ("ros", dict(quat_order="wxyz"), "(w, x, y, z) order"),
    "millimetres as 32FC1 metres": (
        "ros", dict(depth="32FC1", depth_scale=1000.0), "likely in millimetres"),
    "metres as 16UC1": ("fox", dict(depth="16UC1", depth_scale=0.001), "must be millimetres"),
    "no calibration": ("ros", dict(calibration=False), "no calibration topic"),
    "no calibration (foxglove)": ("fox", dict(calibration=False), "no calibration topic"),
    "uncalibrated camera (K zeros)": ("ros", dict(k_scale=0.0), "has no focal length"),
    "depth not registered to colour": (
        "ros", dict(depth_frame="camera_depth_optical_frame"),
        "the depth is in frame 'camera_depth_optical_frame', the colour in "
        f"{OPTICAL!r} (the depth must be registered"),
    "tf chain without /tf_static": (
        "ros", dict(static=False),
        f"no pose for camera frame {OPTICAL!r}; /tf has: base_link, map, odom"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(MISTAKES))
def test_a_convention_mistake_is_refused_with_a_sentence(source, tmp_path, case) -> None:
    """test that each convention mistake raises InvalidTour naming it, not silent garbage."""
    _, frames = source
    kind, kw, words = MISTAKES[case]
    path = _write(kind, frames, tmp_path / "bad.mcap", **kw)
    with pytest.raises(InvalidTour) as e:
        scan_part(path)
    assert words in e.value.reason, e.value.reason


def test_topics_are_chosen_by_name_when_asked_and_refused_when_unknown(source, tmp_path) -> None:
    """test that a named topic must exist and fit, and camera_frame picks the chain's end."""
    _, frames = source
    path = write_ros2(frames[:6], tmp_path / "r.mcap")
    with pytest.raises(InvalidTour, match="color_topic='/nope': no such topic; topics found"):
        discover(path, SourceOptions(color_topic="/nope"))
    with pytest.raises(InvalidTour, match="has tf2_msgs/msg/TFMessage"):
        discover(path, SourceOptions(color_topic="/tf"))
    roles = discover(path, SourceOptions(camera_frame="camera_link"))
    back = list(read_frames(path, roles=roles))
    # camera_link is the optical frame turned: its pose differs from the camera's by that turn
    link = back[0].c2w[:3, :3].T @ frames[0].c2w[:3, :3]
    np.testing.assert_allclose(link, LINK_TO_OPTICAL[:3, :3], atol=1e-9)


def test_the_consistency_check_stands_exposure_changes_and_depth_noise(source, tmp_path) -> None:
    """test that right poses with changing exposure, noisy depth and holes pass the check and
    the same frames with inverted poses do not."""
    _, frames = source
    rng = np.random.default_rng(1)
    noisy = []
    for f in frames:
        rgb = np.clip(f.rgb * rng.uniform(0.7, 1.3), 0, 255).astype(np.uint8)
        depth = f.depth_m * (1 + rng.normal(0, 0.01, f.depth_m.shape)).astype(np.float32)
        depth[rng.random(depth.shape) < 0.1] = 0.0
        noisy.append(dataclasses.replace(f, rgb=rgb, depth_m=depth))
    for inverted in (False, True):
        edit = (
            [dataclasses.replace(f, c2w=np.linalg.inv(f.c2w)) for f in noisy] if inverted else noisy
        )
        path = tmp_path / f"noisy-{inverted}.mcap"
        with TourWriter(path) as w:
            for f in edit:
                w.write_frame(f)
        if inverted:
            with pytest.raises(InvalidTour, match="consecutive frames do not agree"):
                scan_part(path)
        else:
            assert len(scan_part(path).stamps_ns) == len(frames)


def _with_second_camera(src: Path, dst: Path, topic: str, copy_of: str) -> Path:
    """A copy of ``src`` where every message of ``copy_of`` also goes to ``topic``."""
    schemas: dict[int, int] = {}
    channels: dict[int, list[int]] = {}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        for r in iter_records(src):
            if isinstance(r, Schema) and r.id not in schemas:
                schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel) and r.id not in channels:
                ids = [w.register_channel(r.topic, r.message_encoding, schemas[r.schema_id])]
                if r.topic == copy_of:
                    ids.append(w.register_channel(topic, r.message_encoding, schemas[r.schema_id]))
                channels[r.id] = ids
            elif isinstance(r, Message):
                for cid in channels[r.channel_id]:
                    w.add_message(cid, r.log_time, r.data, r.publish_time, r.sequence)
        w.finish()
    return dst


def test_several_fitting_topics_ask_for_a_choice(source, tmp_path) -> None:
    """test that two colour topics are refused naming both and the parameter, and that
    color_topic then picks one."""
    _, frames = source
    one = write_ros2(frames[:6], tmp_path / "one.mcap")
    two = _with_second_camera(one, tmp_path / "two.mcap", "/camera/infra/image_raw",
                              "/camera/color/image_raw")  # fmt: skip
    with pytest.raises(InvalidTour) as e:
        discover(two)
    assert e.value.reason == (
        "several colour topics (/camera/color/image_raw, /camera/infra/image_raw); choose one "
        "with color_topic=TOPIC"
    )
    roles = discover(two, SourceOptions(color_topic="/camera/infra/image_raw"))
    assert roles.color == "/camera/infra/image_raw"
    assert len(list(read_frames(two, roles=roles, strict=True))) == 6


def test_poses_further_apart_than_the_gap_bound_are_refused_with_it(source, tmp_path) -> None:
    """test that a link published at every third frame only (gaps of three frame intervals)
    is refused, naming the link and the 100 ms bound, and reads when the bound is raised."""
    _, frames = source
    step = (frames[-1].stamp_ns - frames[0].stamp_ns) / (len(frames) - 1) / 1e9
    assert 3 * step > 0.1
    path = write_ros2(frames, tmp_path / "slow.mcap", odom_between=True, odom_every=3)
    with pytest.raises(InvalidTour, match=r"'map'->'odom'.*within 100 ms"):
        scan_part(path)
    back = scan_part(path, max_pose_gap_s=3 * step + 0.01)
    assert back.stamps_ns == [f.stamp_ns for f in frames]
