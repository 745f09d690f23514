"""The instance timing (`models.instances`): the question engine's first / last rule applied to
a decoded map and the memory's time bins."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from models.instances import instance_times, timing_penalty
from models.question import QuestionType


def _bits(seen: list[tuple[tuple[slice, slice], list[int]]], shape=(40, 60),
          n_bins=64) -> torch.Tensor:  # fmt: skip
    """(H, W, n_bins / 8) uint8 with the given bins set on each region's cells."""
    bits = torch.zeros(*shape, n_bins // 8, dtype=torch.uint8)
    for (rs, cs), bins in seen:
        for b in bins:
            bits[rs, cs, b // 8] |= 1 << (b % 8)
    return bits


A, B, C = (slice(2, 12), slice(2, 12)), (slice(20, 30), slice(30, 45)), (slice(34, 37), slice(2, 5))


def _mask() -> np.ndarray:
    mask = np.zeros((40, 60), bool)
    for rs, cs in (A, B, C):
        mask[rs, cs] = True
    return mask


def test_instances_are_components_seen_by_the_ten_percent_rule() -> None:
    """test that each connected component is one instance with its cells, and that a bin counts
    only where more than 10% of the instance's cells were observed in it (a glimpse of a few
    cells is not a sighting), with frames = bin times the bin width."""
    bits = _bits([(A, [3, 4]), (B, [10, 40]), (C, [50])])
    bits[2, 2, 7] |= 1  # one cell of A (1% of it) seen in bin 56
    labels, sizes, first, last = instance_times(_mask(), bits, shift=1, n_frames=120)
    assert sorted(sizes.tolist()) == [9, 100, 150]
    by_size = {int(s): (int(f), int(la)) for s, f, la in zip(sizes, first, last, strict=True)}
    assert by_size == {100: (6, 8), 150: (20, 80), 9: (100, 100)}
    assert (labels > 0).sum() == 259 and len(np.unique(labels[labels > 0])) == 3


def test_a_fragmented_object_is_one_instance() -> None:
    """test that components closer than the dilation are one instance, farther ones two."""
    mask = np.zeros((20, 40), bool)
    mask[5:15, 5:10] = True
    mask[5:15, 12:17] = True  # 2 cells apart: the same object
    mask[5:15, 25:30] = True  # 8 cells apart: another one
    bits = torch.full((20, 40, 8), 1, dtype=torch.uint8)
    assert len(instance_times(mask, bits, 0, 10)[1]) == 2
    assert len(instance_times(mask, bits, 0, 10, dilate=0)[1]) == 3
    assert len(instance_times(mask, bits, 0, 10, dilate=4)[1]) == 1


@pytest.mark.parametrize("kind", [QuestionType.FIRST, QuestionType.LAST])
def test_the_penalty_spares_the_first_or_last_instance_only(kind: QuestionType) -> None:
    """test that a last question penalises every instance by how long before the latest one it
    was last seen (a first one: how long after the earliest it was first seen), as a fraction
    of the tour, that an instance too small to be one is never chosen, and that spatial
    questions are untouched."""
    bits = _bits([(A, [3, 4]), (B, [10, 40]), (C, [50])])  # C: 9 cells: not a candidate
    pen = timing_penalty(_mask(), bits, 1, 120, kind, min_cells=50)
    if kind is QuestionType.LAST:  # B, last seen at frame 80, is the answer
        assert (pen[B] == 0).all() and np.allclose(pen[A], (8 - 80) / 120)
        assert (pen[C] == 0).all()  # seen later than B: clipped at 0, not chosen
    else:  # A, first seen at frame 6
        assert (pen[A] == 0).all() and np.allclose(pen[B], (6 - 20) / 120)
        assert np.allclose(pen[C], (6 - 100) / 120)
    assert (pen[~_mask()] == 0).all()
    assert not timing_penalty(_mask(), bits, 1, 120, QuestionType.SPATIAL).any()


def test_tied_instances_are_all_answers_and_empty_masks_give_nothing() -> None:
    """test that instances seen at the same time all keep a zero penalty (the engine answers
    every tied instance), and that a mask with no instance gives zeros."""
    bits = _bits([(A, [5]), (B, [5]), (C, [5])])
    assert not timing_penalty(_mask(), bits, 0, 64, QuestionType.LAST).any()
    empty = np.zeros((40, 60), bool)
    assert not timing_penalty(empty, bits, 0, 64, QuestionType.FIRST).any()


def test_an_instance_the_head_doubts_is_not_a_candidate() -> None:
    """test that, given the answer probabilities, an instance whose answer mass is under
    ``min_mass`` of the largest candidate's is passed over (the next latest one is chosen and
    the doubted one is left as it was), and that without probabilities or at ``min_mass`` 0
    the rule is the plain one."""
    bits = _bits([(A, [3, 4]), (B, [10, 40]), (C, [50])])
    probs = np.zeros((40, 60), np.float32)
    probs[A] = 0.9  # 100 cells: mass 90
    probs[B] = 0.05  # 150 cells: mass 7.5, under 0.1 of A's
    plain = timing_penalty(_mask(), bits, 1, 120, QuestionType.LAST, min_cells=50)
    assert (plain[B] == 0).all() and (plain[A] < 0).all()  # B, seen last, without the masses
    pen = timing_penalty(_mask(), bits, 1, 120, QuestionType.LAST, min_cells=50,
                         probs=probs, min_mass=0.1)  # fmt: skip
    assert (pen[A] == 0).all()  # A is the latest candidate left
    assert (pen[B] == 0).all()  # seen after A: clipped at 0, as any later non-candidate
    assert (pen[~_mask()] == 0).all()
    first = timing_penalty(_mask(), bits, 1, 120, QuestionType.FIRST, min_cells=50,
                           probs=probs, min_mass=0.1)  # fmt: skip
    assert (first[A] == 0).all() and np.allclose(first[B], (6 - 20) / 120)
    probs[B] = 0.5  # mass 75: a candidate again
    again = timing_penalty(_mask(), bits, 1, 120, QuestionType.LAST, min_cells=50,
                           probs=probs, min_mass=0.1)  # fmt: skip
    assert np.array_equal(again, plain)
    off = timing_penalty(_mask(), bits, 1, 120, QuestionType.LAST, min_cells=50,
                         probs=np.zeros_like(probs), min_mass=0.1)  # fmt: skip
    assert np.array_equal(off, plain)  # no mass anywhere: nothing to weigh, the plain rule
