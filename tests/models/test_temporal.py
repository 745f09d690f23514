from __future__ import annotations

import math

import torch

from models.temporal import TemporalState, segment_frame_bounds


def _masks(t: int, cells: int, seed: int) -> torch.Tensor:
    """(t, cells) bool per-frame observed masks."""
    return torch.rand(t, cells, generator=torch.Generator().manual_seed(seed)) < 0.2


def _feed(state: TemporalState, masks: torch.Tensor) -> None:
    """Add the frames of ``masks`` in one call."""
    frame, cell = masks.nonzero(as_tuple=True)
    state.add_frames(frame, cell, masks.shape[0])


def test_two_parts_equal_one_pass_across_bin_merges() -> None:
    """test that a tour fed in two parts (and frame by frame) equals one pass, merges included."""
    masks = _masks(150, 30, seed=0)
    one = TemporalState.empty(30, 32)
    _feed(one, masks)
    two = TemporalState.empty(30, 32)
    _feed(two, masks[:37])
    _feed(two, masks[37:])
    steps = TemporalState.empty(30, 32)
    for t in range(150):
        _feed(steps, masks[t : t + 1])
    assert one.shift == two.shift == steps.shift == 3  # 150 frames in 32 bins of 8
    assert torch.equal(one.bits, two.bits) and torch.equal(one.bits, steps.bits)
    assert torch.equal(one.segments(), two.segments())


def test_segments_equal_brute_force_exactly_while_tour_fits_the_bins() -> None:
    """test that with T <= n_bins the multi-hot equals floor(20 t / T) segments of the masks."""
    for t_len in (7, 20, 63, 256):
        masks = _masks(t_len, 25, seed=t_len)
        st = TemporalState.empty(25, 256)
        _feed(st, masks)
        seg = torch.tensor([20 * t // t_len for t in range(t_len)])
        want = torch.stack([masks[seg == s].any(0) for s in range(20)], dim=1)  # (cells, 20)
        assert torch.equal(st.segments(), want), t_len


def test_long_tour_segments_match_rounded_boundaries_within_tolerance() -> None:
    """test that a long tour's bits equal brute force on boundaries moved at most w/2 frames."""
    t_len, n_bins = 1000, 64
    masks = _masks(t_len, 40, seed=9)
    st = TemporalState.empty(40, n_bins)
    _feed(st, masks)
    w = 1 << st.shift
    assert math.ceil(t_len / w) <= n_bins and w < 2 * t_len / n_bins
    bounds = segment_frame_bounds(t_len, st.shift)
    ideal = [math.ceil(s * t_len / 20) for s in range(21)]
    assert all(abs(b - e) <= w / 2 for b, e in zip(bounds, ideal, strict=True))
    want = torch.stack([masks[bounds[s] : bounds[s + 1]].any(0) for s in range(20)], dim=1)
    assert torch.equal(st.segments(), want)
