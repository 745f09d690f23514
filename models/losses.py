"""Training losses: masked cross-entropy (segmentation) and sigmoid focal loss (answers)."""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

__all__ = ["masked_cross_entropy", "prior_bias", "sigmoid_focal_loss"]


def masked_cross_entropy(
    logits: torch.Tensor, target: torch.Tensor, mask: torch.Tensor | None = None
) -> torch.Tensor:
    """Mean cross-entropy over the cells (or pixels) where ``mask`` holds.

    logits: (B, K, H, W); target: (B, H, W) int64 class ids; mask: (B, H, W) bool (e.g. the
    memory's observed cells for the top-down map, valid depth for egocentric frames).
    Returns a scalar; 0 (still attached to the graph) when nothing is masked in.
    """
    ce = F.cross_entropy(logits, target, reduction="none")  # (B, H, W)
    if mask is None:
        return ce.mean()
    m = mask.to(ce.dtype)
    return (ce * m).sum() / m.sum().clamp_min(1.0)


def sigmoid_focal_loss(
    logits: torch.Tensor,
    target: torch.Tensor,
    gamma: float = 2.0,
    alpha: float | None = None,
    mask: torch.Tensor | None = None,
    normalize_by_positives: bool = True,
) -> torch.Tensor:
    """Focal loss (Lin et al. 2017) on per-cell logits.

    logits, target: (B, H, W) (target in {0, 1}, float); gamma: focusing (the paper: 2);
    alpha: optional weight of positives (1 - alpha for negatives); mask: (B, H, W) bool cells that
    count. With ``normalize_by_positives`` the sum is divided by the number of positive cells
    (at least 1), the normalisation of the focal-loss paper; otherwise by the number of cells.
    """
    target = target.to(logits.dtype)
    ce = F.binary_cross_entropy_with_logits(logits, target, reduction="none")  # (B, H, W)
    p = torch.sigmoid(logits)
    p_t = p * target + (1 - p) * (1 - target)
    loss = ce * (1 - p_t) ** gamma
    if alpha is not None:
        loss = loss * (alpha * target + (1 - alpha) * (1 - target))
    if mask is not None:
        m = mask.to(loss.dtype)
        loss, target = loss * m, target * m
        n_all = m.sum()
    else:
        n_all = torch.tensor(float(loss.numel()), device=loss.device)
    denom = target.sum() if normalize_by_positives else n_all
    return loss.sum() / denom.clamp_min(1.0)


def prior_bias(p: float) -> float:
    """Bias making a sigmoid output ``p`` at start: log(p / (1 - p)), p the positive fraction."""
    if not 0.0 < p < 1.0:
        raise ValueError(f"prior must be in (0, 1), not {p}")
    return math.log(p / (1.0 - p))
