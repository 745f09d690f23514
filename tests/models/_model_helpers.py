"""Helpers for the model tests: tiny configs, synthetic posed frames, gradient checks."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from models.encoder import EncoderConfig
from models.memory import MemoryConfig
from models.pipeline import Frames, Pipeline, PipelineConfig
from storage.conventions import Intrinsics

TINY_ENCODER = EncoderConfig(widths=(8, 8, 16, 16), stem_width=8, feat_dim=8, out_stride=2)
TINY_MEMORY = MemoryConfig(feat_dim=8, mem_dim=8, decoder_widths=(8, 8))


def camera_pose(
    position: tuple[float, float, float], yaw: float = 0.0, pitch: float = 0.0, roll: float = 0.0
) -> np.ndarray:
    """c2w (4, 4) of a camera at ``position`` looking along world +x turned by ``yaw`` (about
    +z), tilted down by ``pitch`` and rolled by ``roll`` about its optical axis (radians)."""
    fwd = np.array(
        [math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw), -math.sin(pitch)]
    )
    right = np.array([math.sin(yaw), -math.cos(yaw), 0.0])
    down = np.cross(fwd, right)
    x = math.cos(roll) * right + math.sin(roll) * down
    y = -math.sin(roll) * right + math.cos(roll) * down
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, fwd, position
    return c2w


def random_frames(n: int, seed: int = 0, h: int = 24, w: int = 32) -> Frames:
    """``n`` posed RGB-D frames with random content, cameras wandering over a few metres."""
    g = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    depth = 0.5 + 3.0 * torch.rand(n, 1, h, w, generator=g)
    depth[torch.rand(n, 1, h, w, generator=g) < 0.1] = 0.0  # some invalid pixels
    poses = [
        camera_pose(
            (rng.uniform(-2, 2), rng.uniform(-2, 2), 1.5), rng.uniform(-3, 3), rng.uniform(0.1, 0.6)
        )
        for _ in range(n)
    ]
    return Frames(
        rgb=torch.rand(n, 3, h, w, generator=g),
        depth_m=depth,
        c2w=torch.tensor(np.stack(poses)),
        intr=Intrinsics.from_hfov(w, h, 90.0),
    )


def tiny_pipeline(use_temporal: bool = True, semantic_input: bool = False) -> Pipeline:
    cfg = PipelineConfig(use_temporal=use_temporal, semantic_input=semantic_input)
    return Pipeline.random_init(TINY_ENCODER, TINY_MEMORY, lingunet_width=8, cfg=cfg)


def assert_all_grads(module: nn.Module) -> None:
    """Every parameter got a finite gradient."""
    missing = [n for n, p in module.named_parameters() if p.grad is None]
    assert not missing, f"no gradient for {missing}"
    bad = [n for n, p in module.named_parameters() if not torch.isfinite(p.grad).all()]
    assert not bad, f"non-finite gradient for {bad}"
