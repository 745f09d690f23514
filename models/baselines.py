"""The paper's baselines (Sec. 5 and the appendix), kept small.

- `LangOnly`: a LingUNet on the 20 temporal channels and the question, no memory features.
- `EgoSemSegMap`: per-frame segmentation argmax projected to the map with the same projection
  (highest point per cell); a cell answers if its latest winning pixel's class is the category.
- `smnet_decoder_answer`: the memory decoder's top-down argmax equals the category.
- `EgoBuffer` (``avg`` / ``gru`` / ``attn``): egocentric features pooled to one vector per frame,
  condensed over the buffer (mean of the feature volumes / GRU / question-conditioned scaled
  dot-product attention), joined with the question and decoded by 5 transposed convs to a
  ``map_size`` square; full tours run in 20-frame chunks whose maps `stitch_chunks` places
  centred on each chunk's mean camera position.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models._checkpoint import Checkpointable
from models.lingunet import LingUNet, LingUNetConfig
from models.losses import prior_bias
from models.memory import SceneMemory, SceneMemoryModel
from models.projection import project
from models.temporal import N_SEGMENTS
from storage.conventions import Intrinsics, MapGeometry, category_id

__all__ = [
    "EgoBuffer",
    "EgoBufferConfig",
    "EgoBufferMode",
    "EgoSemSegMap",
    "LangOnly",
    "LangOnlyConfig",
    "egobuffer_feats",
    "smnet_decoder_answer",
    "stitch_chunks",
]


@dataclass(frozen=True)
class LangOnlyConfig:
    n_segments: int = N_SEGMENTS
    q_dim: int = 64
    width: int = 32
    head_dim: int = 32
    prior: float = 0.01


class LangOnly(nn.Module, Checkpointable):
    """LingUNet on the temporal channels only: temporal (B, S, H, W), q (B, q_dim) -> (B, H, W)."""

    config_class = LangOnlyConfig

    def __init__(self, config: LangOnlyConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or LangOnlyConfig()
        self.net = LingUNet(
            LingUNetConfig(cfg.n_segments, cfg.q_dim, cfg.width, cfg.head_dim, cfg.prior)
        )

    def forward(self, temporal: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        return self.net(temporal, q)

    def answer_batch(self, temporal: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """temporal (1, S, H, W), q (Q, q_dim) -> logits (Q, H, W)."""
        return self.net.answer_batch(temporal, q)


class EgoSemSegMap:
    """Top-down map of projected egocentric class predictions: labels (rows*cols,) int64, the
    class of the latest frame's winning pixel per cell (0 = void / never seen)."""

    def __init__(self, geom: MapGeometry, device: str | torch.device = "cpu") -> None:
        self.geom = geom
        self.labels = torch.zeros(geom.rows * geom.cols, dtype=torch.int64, device=device)

    def update(
        self, seg_logits: torch.Tensor, depth_m: torch.Tensor, intr: Intrinsics, c2w: torch.Tensor
    ) -> None:
        """seg_logits: (B, K, H, W); depth_m: (B, 1, H', W') (a multiple of H, W); c2w (B, 4, 4)."""
        labels = seg_logits.argmax(1, keepdim=True).to(torch.float64)  # (B, 1, H, W)
        proj = project(labels, depth_m, intr, c2w, self.geom)
        bounds = proj.frame_bounds().tolist()
        for i in range(proj.n_frames):  # frame order: later frames overwrite
            lo, hi = bounds[i], bounds[i + 1]
            self.labels[proj.cell[lo:hi]] = proj.feats[lo:hi, 0].long()

    def answer(self, category: str) -> torch.Tensor:
        """(rows, cols) bool: cells whose projected class is ``category``."""
        return (self.labels == category_id(category)).reshape(self.geom.rows, self.geom.cols)


@torch.no_grad()
def smnet_decoder_answer(
    model: SceneMemoryModel, state: SceneMemory, category: str
) -> torch.Tensor:
    """(rows, cols) bool: observed cells the memory decoder labels ``category``."""
    logits = model.decode(model.decoder_input(state))  # (1, K, rows, cols)
    return (logits[0].argmax(0) == category_id(category)) & state.observed_map()


class EgoBufferMode(StrEnum):
    AVG = "avg"
    GRU = "gru"
    ATTN = "attn"


EGOBUFFER_FEAT_UPSAMPLE = 2


def egobuffer_feats(feats: torch.Tensor) -> torch.Tensor:
    """The encoder's network features (B, C, h, w), before its ``feat_upsample``, as the
    EgoBuffer heads read them: enlarged bilinearly by 2 (the resolution the shipped heads were
    trained at), whatever resolution the memory projects at."""
    return F.interpolate(
        feats, scale_factor=EGOBUFFER_FEAT_UPSAMPLE, mode="bilinear", align_corners=False
    )


@dataclass(frozen=True)
class EgoBufferConfig:
    """mode: how the buffer is condensed; feat_dim: egocentric feature channels; width: the
    per-frame conv net's channels; embed_dim: the tour vector; dec_width: decoder channels;
    map_size: the output square's side in cells (the paper: 250)."""

    mode: str = EgoBufferMode.AVG.value
    feat_dim: int = 64
    width: int = 32
    embed_dim: int = 128
    q_dim: int = 64
    dec_width: int = 16
    map_size: int = 250
    prior: float = 0.01


class EgoBuffer(nn.Module, Checkpointable):
    """EgoBuffer-Avg/GRU/Attn: feats (B, T, C, h, w), q (B, q_dim) -> logits (B, S, S)."""

    config_class = EgoBufferConfig
    n_deconv = 5

    def __init__(self, config: EgoBufferConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or EgoBufferConfig()
        self.mode = EgoBufferMode(cfg.mode)
        convs: list[nn.Module] = []
        for i in range(4):
            convs += [
                nn.Conv2d(cfg.feat_dim if i == 0 else cfg.width, cfg.width, 3, 2, 1),
                nn.ReLU(),
            ]
        self.frame_net = nn.Sequential(
            *convs,
            nn.AdaptiveAvgPool2d((3, 4)),
            nn.Flatten(),
            nn.Linear(cfg.width * 12, cfg.embed_dim),
        )
        if self.mode is EgoBufferMode.GRU:
            self.gru = nn.GRU(cfg.embed_dim, cfg.embed_dim, batch_first=True)
        if self.mode is EgoBufferMode.ATTN:
            self.query = nn.Linear(cfg.q_dim, cfg.embed_dim)
            self.key = nn.Linear(cfg.embed_dim, cfg.embed_dim)
        self.seed = math.ceil(cfg.map_size / 2**self.n_deconv)
        self.fc = nn.Linear(cfg.embed_dim + cfg.q_dim, cfg.dec_width * self.seed**2)
        self.deconvs = nn.Sequential(
            *(
                layer
                for _ in range(self.n_deconv)
                for layer in (nn.ConvTranspose2d(cfg.dec_width, cfg.dec_width, 4, 2, 1), nn.ReLU())
            )
        )
        self.out = nn.Conv2d(cfg.dec_width, 1, 1)
        nn.init.constant_(self.out.bias, prior_bias(cfg.prior))

    def tour_vector(self, feats: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """feats (B, T, C, h, w), q (B, q_dim) -> (B, embed_dim)."""
        b, t = feats.shape[:2]
        if self.mode is EgoBufferMode.AVG:
            return self.frame_net(feats.mean(1))  # mean of the volumes, then the conv net
        per_step = self.frame_net(feats.flatten(0, 1)).view(b, t, -1)  # (B, T, D)
        if self.mode is EgoBufferMode.GRU:
            return self.gru(per_step)[1][0]  # final hidden state, (B, D)
        query = self.query(F.normalize(q, dim=-1)).unsqueeze(1)  # (B, 1, D)
        keys = self.key(per_step)  # (B, T, D)
        return F.scaled_dot_product_attention(query, keys, per_step)[:, 0]  # (B, D)

    def forward(self, feats: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        cfg, b = self.config, feats.shape[0]
        x = self.fc(torch.cat([self.tour_vector(feats, q), q], dim=-1))
        x = x.view(b, cfg.dec_width, self.seed, self.seed)  # (B, dec_width, s, s)
        x = self.deconvs(x)  # (B, dec_width, 32 s, 32 s)
        off = (x.shape[-1] - cfg.map_size) // 2
        x = x[..., off : off + cfg.map_size, off : off + cfg.map_size]  # centre crop to S x S
        return self.out(x)[:, 0]  # (B, S, S)

    def answer_batch(self, feats: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
        """One chunk, Q questions, without Q copies of the chunk: feats (T, C, h, w),
        q (Q, q_dim) -> logits (Q, S, S); equals ``forward`` on the chunk repeated Q times."""
        cfg, n = self.config, q.shape[0]
        if self.mode is EgoBufferMode.ATTN:
            per_step = self.frame_net(feats)  # (T, D), question-independent
            query = self.query(F.normalize(q, dim=-1)).unsqueeze(1)  # (Q, 1, D)
            keys = self.key(per_step).expand(n, -1, -1)  # (Q, T, D)
            vec = F.scaled_dot_product_attention(query, keys, per_step.expand(n, -1, -1))[:, 0]
        else:
            vec = self.tour_vector(feats[None], q[:1]).expand(n, -1)  # (Q, D): q is not used
        x = self.fc(torch.cat([vec, q], dim=-1)).view(n, cfg.dec_width, self.seed, self.seed)
        if self.deconvs[0].weight.is_contiguous(memory_format=torch.channels_last):
            x = x.contiguous(memory_format=torch.channels_last)  # match a channels-last decoder
        x = self.deconvs(x)  # (Q, dec_width, 32 s, 32 s)
        off = (x.shape[-1] - cfg.map_size) // 2
        x = x[..., off : off + cfg.map_size, off : off + cfg.map_size]  # centre crop to S x S
        return self.out(x)[:, 0]  # (Q, S, S)


def stitch_chunks(
    chunk_probs: torch.Tensor, centres_xy: np.ndarray | torch.Tensor, geom: MapGeometry
) -> torch.Tensor:
    """Place chunk maps on a tour's map, each centred on its chunk's mean camera position.

    chunk_probs: (N, S, S) probabilities in world-aligned cells of ``geom.cell_m`` (rows along
    +y, columns along +x); centres_xy: (N, 2) world x, y. Returns (rows, cols): the maximum over
    the chunks covering each cell (0 where none does); cells outside ``geom`` are cut off.
    """
    n, s, _ = chunk_probs.shape
    out = chunk_probs.new_zeros(geom.rows, geom.cols)
    centres = np.asarray(centres_xy, dtype=np.float64).reshape(n, 2)
    for i in range(n):
        c0 = round((centres[i, 0] - geom.origin_x) / geom.cell_m - s / 2)
        r0 = round((centres[i, 1] - geom.origin_y) / geom.cell_m - s / 2)
        rs, cs = max(r0, 0), max(c0, 0)
        re, ce = min(r0 + s, geom.rows), min(c0 + s, geom.cols)
        if rs >= re or cs >= ce:
            continue
        patch = chunk_probs[i, rs - r0 : re - r0, cs - c0 : ce - c0]
        out[rs:re, cs:ce] = torch.maximum(out[rs:re, cs:ce], patch)
    return out
