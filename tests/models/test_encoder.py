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
