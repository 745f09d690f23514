"""The encoder's height channel read as if the camera rode at the training tours' height."""

from dataclasses import replace

import numpy as np
import torch

from models.encoder import EncoderConfig
from models.pipeline import Pipeline, PipelineConfig
from storage.conventions import Intrinsics


def _level_camera(z_m: float) -> np.ndarray:
    """(4, 4) camera-to-world of a level camera at height ``z_m`` looking along world +x."""
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # x right, y down
    c2w[2, 3] = z_m
    return c2w


def test_the_height_channel_reads_height_above_the_floor_less_the_virtual_camera() -> None:
    """test that with encoder_camera_height_m the encoder's height channel is each pixel's
    world z less that height, whatever the camera's own height (a camera at 1.5 m reads as
    before), and that invalid depth stays 0."""
    pipe = Pipeline.random_init(EncoderConfig(height_input=True, stem_width=8, widths=(8, 8, 8, 8),
                                              feat_dim=8))  # fmt: skip
    intr = Intrinsics.from_hfov(16, 12, 90.0)
    depth = torch.full((2, 1, 12, 16), 2.0)
    depth[:, :, 0, 0] = 0.0  # no reading
    c2w = torch.tensor(np.stack([_level_camera(1.5), _level_camera(0.5)]))
    own = pipe.encoder.depth_input(depth, intr, c2w)
    pipe.cfg = replace(pipe.cfg, encoder_camera_height_m=1.5)
    virtual = pipe._virtual_camera_height(own, c2w)
    assert torch.equal(virtual[0], own[0])  # the training tours' camera: no change
    # the robot's camera at 0.5 m: each height 1 m lower than above its own camera
    valid = depth[1, 0] > 0
    assert torch.allclose(virtual[1, 1][valid], own[1, 1][valid] - 1.0, atol=1e-6)
    assert virtual[1, 1, 0, 0] == 0 and torch.equal(virtual[:, 0], own[:, 0])
    # the world z of a pixel less 1.5 m, as the encoder saw it at 1.5 m
    row = 11  # the bottom row looks down: below the camera
    z = own[1, 1, row, 8] + 0.5
    assert torch.isclose(virtual[1, 1, row, 8], z - 1.5, atol=1e-6)


def test_by_default_the_height_is_above_the_frames_own_camera() -> None:
    """test that the default configuration keeps the encoder's input as it was trained."""
    assert PipelineConfig().encoder_camera_height_m is None
