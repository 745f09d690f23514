"""LingUNet question answering on the memory (the paper's appendix, after Blukis et al. 2018).

Three stride-2 3x3 conv levels encode the map; the L2-normalised question embedding generates,
through one FC layer per level, a 1x1 conv kernel applied to that level's features (the
language-conditioned skips); three stride-2 transposed convs bring the deepest skip back to full
resolution, each concatenated with the next shallower skip; a 1x1 conv block then gives one
answer logit per cell (sigmoid at inference). The last bias starts at log(p / (1 - p)).
No normalisation layers: a cell's answer then depends on its neighbourhood only, not on how much
empty map surrounds it (instance norm would change every answer as the map grows).

The encoder depends on the memory only, so `LingUNet.answer_batch` runs it once for all the
questions about one memory; the per-question part (text kernels + decoder) is batched.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models._checkpoint import Checkpointable
from models.losses import prior_bias

__all__ = ["LingUNet", "LingUNetConfig"]


@dataclass(frozen=True)
class LingUNetConfig:
    """in_channels: memory channels (+ 20 temporal for "Ours+temporal"); q_dim: question
    embedding size; width: channels of every level; head_dim: features before the 1x1 logit
    (the paper: 128); prior: initial answer probability (positive-cell fraction); out_stride:
    1 decodes back to full resolution (the paper), 2 stops at half resolution and upsamples the
    logits bilinearly (the full-resolution transposed conv and head are most of a question's
    cost; answers are objects tens of cells wide)."""

    in_channels: int = 64 + 20
    q_dim: int = 64
    width: int = 32
    head_dim: int = 32
    prior: float = 0.01
    out_stride: int = 1

    def __post_init__(self) -> None:
        if self.out_stride not in (1, 2):
            raise ValueError(f"out_stride must be 1 or 2, not {self.out_stride}")


class LingUNet(nn.Module, Checkpointable):
    """Per-cell answer logits from a memory map and question embeddings (see module doc)."""

    config_class = LingUNetConfig
    levels = 3

    def __init__(self, config: LingUNetConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or LingUNetConfig()
        c = cfg.width
        self.enc = nn.ModuleList(
            nn.Sequential(
                nn.Conv2d(cfg.in_channels if i == 0 else c, c, 3, 2, 1),
                nn.LeakyReLU(0.1, inplace=True),
            )
            for i in range(self.levels)
        )
        self.text_kernels = nn.ModuleList(nn.Linear(cfg.q_dim, c * c) for _ in range(self.levels))
        # Decoder: deepest skip up, then [up, skip] concatenated; last one to full resolution.
        n_dec = self.levels if cfg.out_stride == 1 else self.levels - 1
        self.dec = nn.ModuleList(
            nn.ConvTranspose2d(c if i == 0 else 2 * c, c, 3, 2, 1) for i in range(n_dec)
        )
        self.head = nn.Sequential(
            nn.Conv2d(c if cfg.out_stride == 1 else 2 * c, cfg.head_dim, 1),
            nn.LeakyReLU(0.1, inplace=True),
            nn.Conv2d(cfg.head_dim, 1, 1),
        )
        nn.init.constant_(self.head[-1].bias, prior_bias(cfg.prior))

    def encode(self, memory: torch.Tensor) -> list[torch.Tensor]:
        """memory: (B, in_channels, H, W) -> the three levels' features, (B, width, H/2^l, W/2^l)
        for l = 1, 2, 3 (sizes rounded up)."""
        feats, x = [], memory
        for enc in self.enc:
            x = enc(x)
            feats.append(x)
        return feats

    def decode(
        self, enc: list[torch.Tensor], q: torch.Tensor, size: tuple[int, int]
    ) -> torch.Tensor:
        """enc: `encode`'s levels with batch 1 (shared) or Q; q: (Q, q_dim) -> logits (Q, H, W)."""
        c = self.config.width
        qn = F.normalize(q, dim=-1)  # (Q, q_dim), L2-normalised as the appendix
        skips = []
        for feat, fc in zip(enc, self.text_kernels, strict=True):
            k = fc(qn).view(-1, c, c)  # (Q, c_out, c_in): one 1x1 kernel per question
            if feat.shape[0] == 1:  # shared encoder pass: one (Q*c, c) @ (c, h*w) product
                skips.append(torch.einsum("qoc,chw->qohw", k, feat[0]))  # (Q, c, h, w)
            else:
                skips.append(torch.einsum("qoc,qchw->qohw", k, feat))  # (Q, c, h, w)
        sizes = [*(s.shape[-2:] for s in skips[-2::-1]), torch.Size(size)]  # decoder outputs
        x = skips[-1]  # (Q, c, H/8, W/8)
        for i, dec in enumerate(self.dec):
            x = F.leaky_relu(dec(x, output_size=sizes[i]), 0.1)  # (Q, c, 2x the size, rounded)
            if i < self.levels - 1:
                x = torch.cat([x, skips[-2 - i]], dim=1)  # (Q, 2c, ...) with the next skip
        logits = self.head(x)  # (Q, 1, H / out_stride, W / out_stride)
        if self.config.out_stride != 1:
            logits = F.interpolate(logits.float(), size=tuple(size), mode="bilinear",
                                   align_corners=False)  # fmt: skip
        return logits[:, 0]  # (Q, H, W)

    def forward(self, memory: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """memory: (B, in_channels, H, W), q: (B, q_dim) -> logits (B, H, W); a question a map."""
        return self.decode(self.encode(memory), q, (memory.shape[-2], memory.shape[-1]))

    def answer_batch(self, memory: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """Several questions about one memory, the encoder run once.

        memory: (1, in_channels, H, W) or (in_channels, H, W); q: (Q, q_dim) -> logits (Q, H, W).
        """
        if memory.dim() == 3:
            memory = memory.unsqueeze(0)  # (1, C, H, W)
        if memory.shape[0] != 1:
            raise ValueError(f"answer_batch takes one memory, got a batch of {memory.shape[0]}")
        return self.decode(self.encode(memory), q, (memory.shape[-2], memory.shape[-1]))
