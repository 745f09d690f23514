from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.baselines import (
    EgoBuffer,
    EgoBufferConfig,
    EgoBufferMode,
    EgoSemSegMap,
    LangOnly,
    LangOnlyConfig,
    smnet_decoder_answer,
    stitch_chunks,
)
from models.memory import SceneMemoryModel
from storage.conventions import Intrinsics, MapGeometry, category_id
from tests.models._model_helpers import (
    TINY_MEMORY,
    assert_all_grads,
    camera_pose,
    random_frames,
    tiny_pipeline,
)


def test_langonly_uses_temporal_channels_only() -> None:
    """test that LangOnly maps (B, 20, H, W) temporal channels to (B, H, W) with all grads."""
    net = LangOnly(LangOnlyConfig(q_dim=16, width=8, head_dim=8))
    out = net(torch.rand(2, 20, 24, 24).round(), torch.randn(2, 16))
    assert out.shape == (2, 24, 24) and torch.isfinite(out).all()
    out.sum().backward()
    assert_all_grads(net)
    assert net.answer_batch(torch.rand(1, 20, 24, 24), torch.randn(3, 16)).shape == (3, 24, 24)


@pytest.mark.parametrize("mode", list(EgoBufferMode))
def test_egobuffer_modes_decode_a_square_map(mode: EgoBufferMode) -> None:
    """test that each EgoBuffer variant maps a frame buffer to an S x S map with all grads."""
    cfg = EgoBufferConfig(mode=mode.value, feat_dim=8, width=8, embed_dim=16, q_dim=16,
                          dec_width=4, map_size=50)  # fmt: skip
    net = EgoBuffer(cfg)
    out = net(torch.randn(2, 5, 8, 12, 16), torch.randn(2, 16))
    assert out.shape == (2, 50, 50) and torch.isfinite(out).all()
    out.sum().backward()
    assert_all_grads(net)


def test_stitch_chunks_centres_each_chunk_on_its_camera_position() -> None:
    """test that a chunk map lands centred on its mean camera position, maxima on overlaps."""
    geom = MapGeometry(0.0, 0.0, 0.02, 100, 120)
    chunks = torch.zeros(2, 10, 10)
    chunks[0, 0, 0] = 0.7  # chunk 0's corner cell (world-aligned: row along +y)
    chunks[1] = 0.2
    out = stitch_chunks(chunks, np.array([[1.0, 0.5], [1.1, 0.5]]), geom)
    # Centre (1.0, 0.5): cell (25, 50); the 10x10 chunk spans rows 20..29, cols 45..54.
    assert out[20, 45] == pytest.approx(0.7)
    assert out[20:30, 45:50].eq(0).sum() == 49 and out[20:30, 50:60].eq(0.2).all()
    assert out.sum() == pytest.approx(0.7 + 0.2 * 100)


def test_egosemseg_projects_the_predicted_class() -> None:
    """test that cells seen with the asked class argmax answer, others do not."""
    geom = MapGeometry(-2.0, -2.0, 0.02, 200, 200)
    intr = Intrinsics.from_hfov(16, 12, 90.0)
    c2w = camera_pose((0.0, 0.0, 1.5), pitch=math.pi / 2)
    logits = torch.zeros(1, 13, 12, 16)
    logits[0, category_id("sofa"), :, :8] = 5.0  # left half: sofa
    logits[0, category_id("bed"), :, 8:] = 5.0
    sem = EgoSemSegMap(geom)
    sem.update(logits, torch.full((1, 1, 12, 16), 1.5), intr, torch.tensor(c2w)[None])
    sofa, bed = sem.answer("sofa"), sem.answer("bed")
    assert sofa.sum() == 12 * 8 and bed.sum() == 12 * 8 and not (sofa & bed).any()
    # Looking down with the camera's x along world -y: the image's left half lies at y > 0.
    rows = sofa.nonzero()[:, 0]
    assert (rows >= 100).all()


def test_smnet_decoder_answer_is_the_decoded_class_on_observed_cells() -> None:
    """test that the SMNetDecoder answer is the decoder argmax restricted to observed cells."""
    pipe = tiny_pipeline()
    state = pipe.update_memory(pipe.new_state(), random_frames(2, seed=8))
    model = SceneMemoryModel(TINY_MEMORY).eval()
    ans = smnet_decoder_answer(model, state, "chair")
    assert ans.shape == (state.geom.rows, state.geom.cols) and ans.dtype == torch.bool
    assert not (ans & ~state.observed_map()).any()
