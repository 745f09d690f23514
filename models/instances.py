"""Instance timing: which of the asked category's instances a first / last question means.

The question engine (`sim.questions`) calls an instance *seen* at a step when that step observes
more than 10% of its top-down footprint, and answers "where did you first (last) see the X?"
with the instance of category X seen earliest (latest). A map that knows only categories cannot
pass about 0.37 IoU on those questions (`docs/models.md`, "What limits the answers"), and the
LingUNet's temporal channels alone did not learn the choice (+1% over Ours on first / last).

`timing_penalty` applies the engine's rule to the memory: the asked category's cells in the
decoded map are grouped into instances (connected components after a ``dilate``-cell dilation,
so that a fragmented object stays one), each instance's seen time bins are read off the memory's
temporal bits (`models.temporal.TemporalState`) with the same 10% rule, and every instance seen
before the latest one (after the earliest one, for "first") gets a penalty: how much earlier
(later) it was seen, as a fraction of the tour, in [-1, 0]. Instances smaller than
``min_cells`` are never chosen, nor, given the head's answer probabilities, instances whose
answer mass (the sum of their cells' probabilities: how much of them the head would answer) is
under ``min_mass`` of the largest candidate's: a patch of another object decoded as the asked
category, which the head itself doubts, is then not taken for the instance seen first or last
(`PipelineConfig.instance_min_mass`, chosen on val tours with
``docs/experiments/probe_instances.py`` and `emqa eval`). The pipeline adds
``PipelineConfig.instance_timing`` times the penalty to the answer logit of Ours+temporal (Ours
has no temporal features; `emqa calibrate` picks the weight with the threshold on val tours).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from models.question import QuestionType
from storage.conventions import SEEN_FRACTION

__all__ = ["DILATE_CELLS", "MIN_INSTANCE_CELLS", "instance_times", "timing_penalty"]

DILATE_CELLS = 1  # gaps of up to 2 cells (4 cm) in a decoded object do not split it
MIN_INSTANCE_CELLS = 200  # 0.08 m^2: smaller components are decoding noise, never answers


def instance_times(
    mask: np.ndarray, bits: torch.Tensor, shift: int, n_frames: int, dilate: int = DILATE_CELLS
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The instances of a category mask and when each was seen.

    mask: (H, W) bool, the category's cells; bits: (H, W, n_bins / 8) uint8, the same cells'
    `TemporalState` bits (bin 8 i + j = bit j of byte i, ``2**shift`` frames a bin). Returns
    (labels (H, W) int32, 0 off the mask; sizes (L,); first (L,); last (L,)): per instance
    1..L (index l - 1) its cells and its first / last seen frame (a bin's first frame), an
    instance seen in a bin when more than `SEEN_FRACTION` of its cells were observed in it
    (or, where no bin reaches that, in any bin where one of its cells was)."""
    m8 = mask.astype(np.uint8)
    grown = cv2.dilate(m8, np.ones((2 * dilate + 1,) * 2, np.uint8)) if dilate > 0 else m8
    n, comp = cv2.connectedComponents(grown, connectivity=8)
    labels = (comp * m8).astype(np.int32)  # components of the grown mask, on the mask's cells
    rows, cols = np.nonzero(labels)
    if n <= 1 or rows.size == 0:
        empty = np.zeros(0, np.int64)
        return labels, empty, empty, empty
    lab = torch.from_numpy(labels[rows, cols].astype(np.int64) - 1)  # (N,) instance index
    cell_bits = bits[torch.from_numpy(rows), torch.from_numpy(cols)]  # (N, n_bytes)
    on = (cell_bits.unsqueeze(-1) >> torch.arange(8, dtype=torch.uint8)) & 1  # (N, bytes, 8)
    on = on.reshape(len(lab), -1).float()  # (N, n_bins)
    used = max(1, -(-n_frames // (1 << shift)))
    on = on[:, :used]
    counts = torch.zeros(n - 1, used).index_add_(0, lab, on)  # (L, used) cells seen per bin
    sizes = torch.bincount(lab, minlength=n - 1)  # (L,)
    seen = counts > SEEN_FRACTION * sizes[:, None]
    seen = torch.where(seen.any(1, keepdim=True), seen, counts > 0)
    idx = torch.arange(used)
    first = torch.where(seen, idx, used).amin(1)
    last = torch.where(seen, idx, -1).amax(1)
    w = 1 << shift
    return labels, sizes.numpy(), (first * w).numpy(), (last * w).numpy()


def timing_penalty(
    mask: np.ndarray,
    bits: torch.Tensor,
    shift: int,
    n_frames: int,
    kind: QuestionType,
    min_cells: int = MIN_INSTANCE_CELLS,
    dilate: int = DILATE_CELLS,
    probs: np.ndarray | None = None,
    min_mass: float = 0.0,
) -> np.ndarray:
    """(H, W) float32 in [-1, 0]: for a first / last question, each cell of an instance of the
    category ``mask`` (`instance_times`) the fraction of the tour by which that instance was
    seen before the latest (after the earliest) candidate: an instance of at least
    ``min_cells`` cells whose answer mass in ``probs`` ((H, W) answer probabilities, without
    the timing) is at least ``min_mass`` times the largest such instance's; 0 elsewhere, on
    the chosen instance, and for a spatial question."""
    out = np.zeros(mask.shape, np.float32)
    if kind is QuestionType.SPATIAL or n_frames <= 0:
        return out
    labels, sizes, first, last = instance_times(mask, bits, shift, n_frames, dilate)
    big = sizes >= min_cells
    if not big.any():
        return out
    if probs is not None and min_mass > 0:
        on = labels > 0
        mass = np.bincount(labels[on] - 1, weights=probs[on].astype(np.float64),
                           minlength=len(sizes))  # fmt: skip
        top = mass[big].max()
        if top > 0:
            big &= mass >= min_mass * top
    # <= 0 for the candidates, 0 for the chosen one(s)
    lag = last - last[big].max() if kind is QuestionType.LAST else first[big].min() - first
    per = np.minimum(lag, 0).astype(np.float32) / n_frames  # (L,)
    on = labels > 0
    out[on] = per[labels[on] - 1]
    return out
