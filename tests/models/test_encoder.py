from __future__ import annotations

import dataclasses

import pytest
import torch

from models.encoder import EncoderConfig, RGBDEncoder
from tests.models._model_helpers import TINY_ENCODER, assert_all_grads


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_encoder_shapes_at_each_output_stride(stride: int) -> None:
    """test that logits are full size and features come at the configured stride, finite."""
    enc = RGBDEncoder(dataclasses.replace(TINY_ENCODER, out_stride=stride)).eval()
    logits, feats = enc(torch.rand(2, 3, 30, 44), 3 * torch.rand(2, 1, 30, 44))
    assert logits.shape == (2, 13, 30, 44)
    assert feats.shape == (2, 8, -(-30 // stride), -(-44 // stride))
    assert torch.isfinite(logits).all() and torch.isfinite(feats).all()


def test_scaled_input_and_upsampled_features() -> None:
    """test that input_scale runs the net on resized frames (logits back at frame size) and
    feat_upsample enlarges the features; forward_scaled is forward without the resizing, and
    gradients reach every parameter."""
    cfg = dataclasses.replace(TINY_ENCODER, input_scale=0.5, out_stride=2, feat_upsample=2)
    enc = RGBDEncoder(cfg).eval()
    rgb, depth = torch.rand(2, 3, 48, 64), 3 * torch.rand(2, 1, 48, 64)
    logits, feats = enc(rgb, depth)
    assert logits.shape == (2, 13, 48, 64) and feats.shape == (2, 8, 24, 32)
    small = enc.scale_input(rgb, depth)
    assert small[0].shape[-2:] == (24, 32)
    slogits, sfeats = enc.forward_scaled(*small)
    assert slogits.shape == (2, 13, 24, 32) and sfeats.shape == (2, 8, 12, 16)
    enc.train()
    logits, feats = enc(rgb, depth)
    (logits.sum() + feats.sum()).backward()
    assert_all_grads(enc)
    with pytest.raises(ValueError, match="input_scale"):
        EncoderConfig(input_scale=2.0)


def test_encoder_gradients_reach_every_parameter() -> None:
    """test that backward of both outputs reaches every parameter with finite values."""
    enc = RGBDEncoder(TINY_ENCODER).train()
    logits, feats = enc(torch.rand(2, 3, 32, 48), 3 * torch.rand(2, 1, 32, 48))
    (logits.sum() + feats.sum()).backward()
    assert_all_grads(enc)


def test_encoder_checkpoint_round_trip(tmp_path) -> None:
    """test that from_checkpoint rebuilds the config and gives identical outputs."""
    enc = RGBDEncoder(TINY_ENCODER).eval()
    path = tmp_path / "enc.safetensors"
    enc.save_checkpoint(path)
    back = RGBDEncoder.from_checkpoint(path).eval()
    assert back.config == enc.config
    x, d = torch.rand(1, 3, 32, 48), torch.rand(1, 1, 32, 48)
    for a, b in zip(enc(x, d), back(x, d), strict=True):
        assert torch.equal(a, b)


def test_encoder_rejects_bad_config_and_mismatched_inputs() -> None:
    """test that a bad stride and rgb/depth of different sizes raise ValueError."""
    with pytest.raises(ValueError, match="out_stride"):
        EncoderConfig(out_stride=3)
    with pytest.raises(ValueError, match="differ"):
        RGBDEncoder(TINY_ENCODER)(torch.rand(1, 3, 32, 48), torch.rand(1, 1, 16, 24))


def test_height_above_camera_is_the_backprojected_world_z_less_the_cameras() -> None:
    """test that each pixel's height above its camera is the world z of its back-projection
    (storage.conventions) minus the camera's, for a pitched and rolled camera, at the
    intrinsics' resolution and at half of it, with invalid depth giving 0."""
    import numpy as np

    from models.encoder import height_above_camera
    from storage.conventions import Intrinsics, backproject
    from tests.models._model_helpers import camera_pose

    intr = Intrinsics.from_hfov(40, 30, 80.0)
    poses = np.stack([camera_pose((1.0, -2.0, 1.5), 0.3, 0.4, 0.1),
                      camera_pose((0.0, 0.5, 0.9), -2.0, -0.2, -0.3)])  # fmt: skip
    depth = 0.5 + 3 * torch.rand(2, 1, 30, 40)
    depth[0, 0, 3, 4] = 0.0
    depth[1, 0, 7, 1] = float("nan")
    up = height_above_camera(depth, intr, torch.tensor(poses))
    assert up.shape == (2, 1, 30, 40) and up.dtype == torch.float32
    for b in range(2):
        d = torch.nan_to_num(depth[b, 0], nan=0.0).numpy()
        want = backproject(d, intr, poses[b])[..., 2] - poses[b][2, 3]
        want[d <= 0] = 0.0
        np.testing.assert_allclose(up[b, 0].numpy(), want, atol=1e-5)
    assert up[0, 0, 3, 4] == 0 and up[1, 0, 7, 1] == 0
    half = height_above_camera(depth[:, :, ::2, ::2], intr, poses)  # intrinsics scaled to 15x20
    want = backproject(depth[0, 0, ::2, ::2].numpy(), intr.scaled(20, 15), poses[0])[..., 2]
    np.testing.assert_allclose(half[0, 0, 1:, 1:].numpy(), (want - 1.5)[1:, 1:], atol=1e-5)


def test_an_encoder_with_the_height_input_reads_two_depth_channels() -> None:
    """test that with height_input the depth stem reads depth and height (depth_input builds
    them), gradients reach every parameter, the height changes the output, the config
    survives a checkpoint, and a one-channel depth is refused with a message saying what to
    pass (and a two-channel one by an encoder without the input)."""
    import numpy as np

    from storage.conventions import Intrinsics
    from tests.models._model_helpers import camera_pose

    cfg = dataclasses.replace(TINY_ENCODER, height_input=True, input_scale=0.5, feat_upsample=2)
    enc = RGBDEncoder(cfg).train()
    assert enc.depth_stem[0].in_channels == 2
    intr = Intrinsics.from_hfov(48, 32, 90.0)
    c2w = np.stack([camera_pose((0.0, 0.0, 1.5), 0.0, 0.3)] * 2)
    rgb, depth = torch.rand(2, 3, 32, 48), 0.5 + 3 * torch.rand(2, 1, 32, 48)
    d2 = enc.depth_input(depth, intr, c2w)
    assert d2.shape == (2, 2, 32, 48) and torch.equal(d2[:, :1], depth)
    logits, feats = enc(rgb, d2)
    assert logits.shape == (2, 13, 32, 48) and feats.shape == (2, 8, 16, 24)
    (logits.sum() + feats.sum()).backward()
    assert_all_grads(enc)
    enc.eval()
    lifted = d2.clone()
    lifted[:, 1] += 0.5
    assert not torch.allclose(enc(rgb, d2)[0], enc(rgb, lifted)[0])
    with pytest.raises(ValueError, match="depth_input"):
        enc(rgb, depth)
    with pytest.raises(ValueError, match="1 depth channel"):
        RGBDEncoder(TINY_ENCODER)(rgb, d2)
    assert RGBDEncoder(TINY_ENCODER).depth_input(depth, intr, c2w) is depth


def test_height_input_checkpoint_round_trip(tmp_path) -> None:
    """test that an encoder with the height input comes back from its checkpoint with it."""
    enc = RGBDEncoder(dataclasses.replace(TINY_ENCODER, height_input=True)).eval()
    enc.save_checkpoint(tmp_path / "e.safetensors")
    back = RGBDEncoder.from_checkpoint(tmp_path / "e.safetensors").eval()
    assert back.config.height_input
    x, d = torch.rand(1, 3, 32, 48), torch.rand(1, 2, 32, 48)
    assert torch.equal(enc(x, d)[0], back(x, d)[0])
