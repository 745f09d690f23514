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
