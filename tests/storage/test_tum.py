"""TUM RGB-D folders: a folder written from a generated tour imports to a tour with the same
frames, poses and answers; association, pose gaps, blur and the up axis."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from models.pipeline import Pipeline
from service.engine import _TINY_ENCODER, _TINY_LINGUNET_WIDTH, _TINY_MEMORY, _frames
from storage.exceptions import UpNotFound
from storage.tourfile import read_frames, read_ground_truth
from storage.tum import ACCEL_AXES, TumOptions, import_tum, parse_camera, quat_to_matrix
from tests.service._tours import make_parts


def _quat(r: np.ndarray) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation matrix."""
    w = math.sqrt(max(0.0, 1 + r[0, 0] + r[1, 1] + r[2, 2])) / 2
    x = math.copysign(math.sqrt(max(0.0, 1 + r[0, 0] - r[1, 1] - r[2, 2])) / 2, r[2, 1] - r[1, 2])
    y = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] + r[1, 1] - r[2, 2])) / 2, r[0, 2] - r[2, 0])
    z = math.copysign(math.sqrt(max(0.0, 1 - r[0, 0] - r[1, 1] + r[2, 2])) / 2, r[1, 0] - r[0, 1])
    return x, y, z, w


def write_tum(
    frames, folder: Path, world: np.ndarray | None = None, depth_lag_s=0.005,
    gravity_up: np.ndarray | None = None,
) -> None:  # fmt: skip
    """A TUM-format sequence of the frames (poses every frame, depth slightly late), with
    ``accelerometer.txt`` reading 1 g along ``gravity_up`` (world) when it is given."""
    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    world = np.eye(4) if world is None else world
    rgb_lines, depth_lines, gt_lines = ["# color images"], ["# depth maps"], ["# ground truth"]
    acc_lines = ["# accelerometer data", "# timestamp ax ay az"]
    for f in frames:
        t = f.stamp_ns / 1e9 + 100.0
        cv2.imwrite(str(folder / f"rgb/{t:.6f}.png"), f.rgb[..., ::-1])
        cv2.imwrite(
            str(folder / f"depth/{t:.6f}.png"), np.round(f.depth_m * 5000).astype(np.uint16)
        )
        rgb_lines.append(f"{t:.6f} rgb/{t:.6f}.png")
        depth_lines.append(f"{t + depth_lag_s:.6f} depth/{t:.6f}.png")
        c2w = world @ f.c2w
        q = _quat(c2w[:3, :3])
        gt_lines.append(f"{t:.6f} " + " ".join(f"{v:.9f}" for v in (*c2w[:3, 3], *q)))
        if gravity_up is not None:  # the specific force in the Kinect accelerometer's axes
            a = c2w[:3, :3].T @ gravity_up * ACCEL_AXES * 9.81
            acc_lines.append(f"{t + 0.001:.6f} " + " ".join(f"{v:.6f}" for v in a))
    (folder / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
    (folder / "depth.txt").write_text("\n".join(depth_lines) + "\n")
    (folder / "groundtruth.txt").write_text("\n".join(gt_lines) + "\n")
    if gravity_up is not None:
        (folder / "accelerometer.txt").write_text("\n".join(acc_lines) + "\n")


@pytest.fixture(scope="module")
def source(tmp_path_factory):
    whole, _ = make_parts(tmp_path_factory.mktemp("tum-src"), frames=30, parts=1)
    return whole, list(read_frames(whole))


def _opts(frames, **kw) -> TumOptions:
    i = frames[0].intr
    base = dict(camera=(i.fx, i.fy, i.cx, i.cy), every=1, blur_threshold=0.0, erode_px=0)
    return TumOptions(**{**base, **kw})


def test_imported_tour_matches_the_original(source, tmp_path) -> None:
    whole, frames = source
    write_tum(frames, tmp_path / "seq")
    out = tmp_path / "tum.mcap"
    s = import_tum(tmp_path / "seq", out, _opts(frames))
    assert (s.frames_read, s.kept, s.dropped_association, s.dropped_blur) == (30, 30, 0, 0)
    back = list(read_frames(out))
    assert len(back) == len(frames)
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-6)
        assert np.abs(b.depth_m - a.depth_m).max() <= 0.0011  # 0.2 mm steps, mm in the file
        assert np.abs(b.rgb.astype(int) - a.rgb).mean() < 3
    # the same answers from a memory of either
    pipe = Pipeline.random_init(_TINY_ENCODER, _TINY_MEMORY, _TINY_LINGUNET_WIDTH, seed=0)
    gt = read_ground_truth(whole)
    qs = [q["question"] for q in gt.questions][:6]
    answers = []
    for fr in (frames, back):
        state = pipe.update_memory(pipe.new_state(), _frames(fr))
        answers.append((state.geom, pipe.answer_many(state, qs)))
    (ga, pa), (gb, pb) = answers
    assert ga == gb
    assert torch.allclose(pa, pb, atol=0.02)


def test_association_pose_gaps_every_and_blur(source, tmp_path) -> None:
    _, frames = source
    write_tum(frames, tmp_path / "seq", depth_lag_s=0.03)  # depth too late for 0.02 s
    s = import_tum(tmp_path / "seq", tmp_path / "a.mcap", _opts(frames))
    assert s.kept == 0 and s.dropped_association == 30 and s.notes
    s = import_tum(tmp_path / "seq", tmp_path / "b.mcap", _opts(frames, max_dt=0.05, every=4))
    assert s.kept == 8 and s.dropped_every == 22
    s = import_tum(tmp_path / "seq", tmp_path / "c.mcap", _opts(frames, max_dt=0.05,
                                                                blur_threshold=1e9))  # fmt: skip
    assert s.kept == 0 and s.dropped_blur == 30
    gt = (tmp_path / "seq" / "groundtruth.txt").read_text().splitlines()
    (tmp_path / "seq" / "groundtruth.txt").write_text("\n".join(gt[:1] + gt[1:11] + gt[21:]))
    s = import_tum(tmp_path / "seq", tmp_path / "d.mcap", _opts(frames, max_dt=0.05))
    assert s.dropped_pose > 0 and s.kept == 30 - s.dropped_pose


def test_a_y_up_world_is_turned_z_up(source, tmp_path) -> None:
    _, frames = source
    y_up = np.eye(4)
    y_up[:3, :3] = [[1, 0, 0], [0, 0, 1], [0, -1, 0]]  # z-up world -> y-up world
    write_tum(frames, tmp_path / "seq", world=y_up)
    for up in ("y", "auto"):
        out = tmp_path / f"{up}.mcap"
        import_tum(tmp_path / "seq", out, _opts(frames, up=up))
        back = list(read_frames(out))
        heights = [b.c2w[2, 3] for b in back]
        np.testing.assert_allclose(heights, [f.c2w[2, 3] for f in frames], atol=0.05)
        down = np.mean([b.c2w[:3, 1] for b in back], axis=0)
        assert down[2] < -0.9  # the cameras' image down points at the floor


def test_the_accelerometer_chooses_and_checks_the_floor(source, tmp_path) -> None:
    """test that accelerometer.txt along the world's up is used, and one 30° off is refused by
    name (a ValueError: the CLI's exit 2)."""
    _, frames = source
    write_tum(frames, tmp_path / "ok", gravity_up=np.array([0.0, 0.0, 1.0]))
    s = import_tum(tmp_path / "ok", tmp_path / "ok.mcap", _opts(frames, up="auto"))
    assert "accelerometer" in s.up_evidence and s.up_axis is not None
    assert s.up_axis[2] > math.cos(math.radians(1.0))
    a = math.radians(30.0)
    write_tum(frames, tmp_path / "off", gravity_up=np.array([math.sin(a), 0.0, math.cos(a)]))
    with pytest.raises(UpNotFound, match="accelerometer") as e:
        import_tum(tmp_path / "off", tmp_path / "off.mcap", _opts(frames, up="auto"))
    assert isinstance(e.value, ValueError)
    assert not (tmp_path / "off.mcap").exists()


def test_bad_input_is_named(tmp_path) -> None:
    with pytest.raises(FileNotFoundError, match=r"rgb\.txt"):
        import_tum(tmp_path, tmp_path / "x.mcap")
    for bad in ("fr9", "1,2,3", "a,b,c,d", "1,2,-3,4"):
        with pytest.raises(ValueError, match="camera"):
            parse_camera(bad)
    assert parse_camera("fr2") == (520.9, 521.0, 325.1, 249.7)
    with pytest.raises(ValueError, match="quaternion"):
        quat_to_matrix(0, 0, 0, 0)
