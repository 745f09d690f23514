"""LingUNet question answering on the memory (the paper's appendix, after Blukis et al. 2018).

Three stride-2 3x3 conv levels encode the map; the L2-normalised question embedding generates,
through one FC layer per level, a 1x1 conv kernel applied to that level's features (the
language-conditioned skips); three stride-2 transposed convs bring the deepest skip back to full
resolution, each concatenated with the next shallower skip; a 1x1 conv block then gives one
answer logit per cell (sigmoid at inference). The last bias starts at log(p / (1 - p)).
No normalisation layers: a cell's answer then depends on its neighbourhood only, not on how much
empty map surrounds it (instance norm would change every answer as the map grows).

Global context (``global_context``, the shipped heads): "where did you first see the sofa?"
compares every sofa of the tour, but a cell's receptive field is a few dozen cells wide. So
the deepest conditioned skip (1/8 resolution) gets, added everywhere, a small MLP of its
per-channel maximum over the blocks holding observed cells: what the question's kernel found
anywhere on the map (e.g. the earliest time bin with sofa-like features). Unobserved blocks are
left out, so the service's crop of the map answers as the whole map does; the MLP's last layer
starts at zero, so a trained plain LingUNet loads into it unchanged.

Decoder prior (``decoder_prior``, the shipped heads): the answer logit is a learnt blend
``a * own + b * prior + c`` of the LingUNet's own logit and the log-odds of the asked category
in the memory decoder's top-down map (`decoder_prior_logits`; the SMNetDecoder baseline
thresholds the same map). The heads then start from the decoded map's answer and learn what
the category alone does not say: which of its instances a first/last question means, and where
the decoded map is wrong. The three blend weights (``prior_mix``, starting at 1, 1, 0) are
meant to train faster than the rest (the qa stage gives them a larger learning rate), so that a
head can find the blend in a few hundred steps; `emqa calibrate` then picks b / a on whole
val tours (`lab.calibrate.calibrate`). The prior is added at full resolution, after the
half-resolution logits are upsampled.

The encoder depends on the memory only, so `LingUNet.answer_batch` runs it once for all the
questions about one memory; the per-question part (text kernels + decoder) is batched.

Inference on one shared encoding takes `_decode_taps`, the same function computed differently
(equal in fp32 up to rounding; tested): each question's 1x1 text kernel is folded into the
weights of the layer that reads its skip, so the skip is never materialised; each stride-2
transposed conv is one matrix product per tap followed by four phase sums, and the
half-resolution part stays split in those four phases until the 1-channel logits. On the
2-core CPU this halves a question's decoder time (bf16, 500x500 map: 15 -> 8 ms), mostly by
moving less memory; the half-resolution part runs in bands of rows whose intermediates stay in
the caches (1000x1000: 88 -> 33 ms). Questions go through it one at a time: every part of it
is per question and memory-bound, and 8 questions together measured 0.7-1.1x the speed of 8
one by one.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from models._checkpoint import Checkpointable
from models.losses import prior_bias

__all__ = ["LingUNet", "LingUNetConfig", "decoder_prior_logits"]


@dataclass(frozen=True)
class LingUNetConfig:
    """in_channels: memory channels (+ 20 temporal for "Ours+temporal"); q_dim: question
    embedding size; width: channels of every level; head_dim: features before the 1x1 logit
    (the paper: 128); prior: initial answer probability (positive-cell fraction); out_stride:
    1 decodes back to full resolution (the paper), 2 stops at half resolution and upsamples the
    logits bilinearly (the full-resolution transposed conv and head are most of a question's
    cost; answers are objects tens of cells wide); global_context: the deepest conditioned skip
    also gets, through a small MLP, its per-channel maximum over the map's observed blocks
    (module doc); decoder_prior: the logits are blended with the asked category's log-odds in
    the decoded map (module doc; `decode`'s ``prior``)."""

    in_channels: int = 64 + 20
    q_dim: int = 64
    width: int = 32
    head_dim: int = 32
    prior: float = 0.01
    out_stride: int = 1
    global_context: bool = False
    decoder_prior: bool = False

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
        if cfg.global_context:
            self.glob = nn.Sequential(nn.Linear(c, c), nn.LeakyReLU(0.1, inplace=True),
                                      nn.Linear(c, c))  # fmt: skip
            nn.init.zeros_(self.glob[-1].weight)  # starts as the plain LingUNet
            nn.init.zeros_(self.glob[-1].bias)
        if cfg.decoder_prior:  # (own, prior, offset): starts as the sum of the two log-odds
            self.prior_mix = nn.Parameter(torch.tensor([1.0, 1.0, 0.0]))

    def encode(self, memory: torch.Tensor) -> list[torch.Tensor]:
        """memory: (B, in_channels, H, W) -> the three levels' features, (B, width, H/2^l, W/2^l)
        for l = 1, 2, 3 (sizes rounded up); with ``global_context`` a fourth entry, (B, 1, H/8,
        W/8) bool: the 8x8 blocks holding any non-zero input (observed cells)."""
        feats, x = [], memory
        for enc in self.enc:
            x = enc(x)
            feats.append(x)
        if self.config.global_context:
            seen = (memory != 0).any(1, keepdim=True).float()
            feats.append(F.max_pool2d(seen, 8, 8, ceil_mode=True) > 0)
        return feats

    def _global(self, s3: torch.Tensor, blocks: torch.Tensor) -> torch.Tensor:
        """The global-context term of the deepest skip: s3 (Q, c, h, w) conditioned features,
        blocks (1 or Q, 1, h, w) bool -> (Q, c), the MLP of each channel's maximum over the
        observed blocks (zero where none is)."""
        masked = s3.float().masked_fill(~blocks.bool(), float("-inf")).amax(dim=(-2, -1))
        pooled = torch.where(torch.isfinite(masked), masked, torch.zeros_like(masked))
        return self.glob(pooled.to(self.glob[0].weight.dtype))

    def decode(
        self,
        enc: list[torch.Tensor],
        q: torch.Tensor,
        size: tuple[int, int],
        taps: bool = False,
        prior: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """enc: `encode`'s levels with batch 1 (shared) or Q; q: (Q, q_dim) -> logits (Q, H, W).

        ``taps``: compute it as `_decode_taps` where that applies (one shared encoding,
        ``out_stride`` 2, no autograd), one question at a time. ``prior`` (Q, H, W): each
        question's decoder prior (its category's row of `decoder_prior_logits`), required with
        ``decoder_prior`` and refused without."""
        if self.config.decoder_prior != (prior is not None):
            raise ValueError("this LingUNet " + ("needs each question's decoder prior"
                             if self.config.decoder_prior else "takes no decoder prior"))
        shared = enc[0].shape[0] == 1 and self.config.out_stride == 2
        if taps and shared and not torch.is_grad_enabled():
            logits = torch.cat([self._decode_taps(enc, q[i : i + 1], size)
                                for i in range(len(q))])  # fmt: skip
        else:
            logits = self._decode(enc, q, size)
        if prior is None:
            return logits
        a, b, c = self.prior_mix.to(logits.dtype)
        return a * logits + b * prior.to(logits.dtype) + c

    def _decode(
        self, enc: list[torch.Tensor], q: torch.Tensor, size: tuple[int, int]
    ) -> torch.Tensor:
        """`decode` as written (autograd, any batch), without the prior."""
        c = self.config.width
        qn = F.normalize(q, dim=-1)  # (Q, q_dim), L2-normalised as the appendix
        skips = []
        for feat, fc in zip(enc[: self.levels], self.text_kernels, strict=True):
            k = fc(qn).view(-1, c, c)  # (Q, c_out, c_in): one 1x1 kernel per question
            if feat.shape[0] == 1:  # shared encoder pass: one (Q*c, c) @ (c, h*w) product
                skips.append(torch.einsum("qoc,chw->qohw", k, feat[0]))  # (Q, c, h, w)
            else:
                skips.append(torch.einsum("qoc,qchw->qohw", k, feat))  # (Q, c, h, w)
        sizes = [*(s.shape[-2:] for s in skips[-2::-1]), torch.Size(size)]  # decoder outputs
        x = skips[-1]  # (Q, c, H/8, W/8)
        if self.config.global_context:
            x = x + self._global(x, enc[self.levels])[:, :, None, None].to(x.dtype)
        for i, dec in enumerate(self.dec):
            x = F.leaky_relu(dec(x, output_size=sizes[i]), 0.1)  # (Q, c, 2x the size, rounded)
            if i < self.levels - 1:
                x = torch.cat([x, skips[-2 - i]], dim=1)  # (Q, 2c, ...) with the next skip
        logits = self.head(x)  # (Q, 1, H / out_stride, W / out_stride)
        if self.config.out_stride != 1:
            logits = F.interpolate(logits.float(), size=tuple(size), mode="bilinear",
                                   align_corners=False)  # fmt: skip
        return logits[:, 0]  # (Q, H, W)

    def _decode_taps(
        self, enc: list[torch.Tensor], q: torch.Tensor, size: tuple[int, int]
    ) -> torch.Tensor:
        """`decode` for one shared encoding and ``out_stride`` 2, without autograd (module doc).

        Works channels-last, in the dtype of ``enc`` (autocast off: the kernels are folded in
        fp32, then cast): levels as (h, w, c) matrices."""
        with torch.autocast("cpu", enabled=False):
            return self._decode_taps_fp(enc, q, size)

    def _decode_taps_fp(
        self, enc: list[torch.Tensor], q: torch.Tensor, size: tuple[int, int]
    ) -> torch.Tensor:
        c, nq = self.config.width, q.shape[0]
        dt = enc[0].dtype
        qn = F.normalize(q.float(), dim=-1)
        k1, k2, k3 = (fc(qn).view(nq, c, c) for fc in self.text_kernels)  # (Q, out, in)
        f1, f2, f3 = (e[0].permute(1, 2, 0) for e in enc[: self.levels])  # (h, w, c) each
        (h1, w1), (h2, w2), (h3, w3) = (f.shape[:2] for f in (f1, f2, f3))
        # dec[0] on k3 f3: the kernel folded into the taps; columns (ky, kx, question, out)
        wt0 = torch.einsum("qij,iokl->jklqo", k3, self.dec[0].weight).reshape(c, -1).to(dt)
        g0 = (f3.reshape(-1, c) @ wt0).view(h3, w3, 3, 3, nq * c)
        if self.config.global_context:  # + the constant map u: its taps, the same everywhere
            s3 = torch.einsum("qij,jhw->qihw", k3.to(dt), enc[2][0])
            u = self._global(s3, enc[self.levels][0])  # (Q, c)
            gu = torch.einsum("qi,iokl->klqo", u.float(), self.dec[0].weight).reshape(3, 3, -1)
            g0 = g0 + gu.to(dt)
        x = _phases(g0).permute(0, 2, 1, 3, 4).reshape(2 * h3, 2 * w3, nq, c)[:h2, :w2]
        x = F.leaky_relu(x + self.dec[0].bias.to(dt), 0.1)  # (h2, w2, Q, c)
        # dec[1] on [x, k2 f2]: x's taps plus f2's through the folded kernels
        wt1 = self.dec[1].weight  # (2c, c, 3, 3): (in, out, ky, kx)
        wx = wt1[:c].permute(0, 2, 3, 1).reshape(c, 9 * c).to(dt)  # columns (ky, kx, out)
        ws = torch.einsum("qij,iokl->jqklo", k2, wt1[c:]).reshape(c, -1).to(dt)
        b1 = self.dec[1].bias.to(dt).repeat(nq)
        # head on [z, k1 f1], f1 split into the same four phases: (h2, w2, py, px, c)
        w_head = self.head[0].weight[:, :, 0, 0]  # (head_dim, 2c)
        hd = w_head.shape[0]
        wz = w_head[:, :c].t().to(dt)  # (c, head_dim)
        wf = torch.einsum("qij,hi->jqh", k1, w_head[:, c:]).reshape(c, -1).to(dt)
        bh, wl = self.head[0].bias.to(dt), self.head[2].weight.view(1, hd).t().to(dt)
        f1p = F.pad(f1, (0, 0, 0, 2 * w2 - w1, 0, 2 * h2 - h1)).view(h2, 2, w2, 2, c)
        logits = x.new_empty(h2, w2, 2, 2, nq)
        # in bands of rows, so that each band's intermediates stay in the caches
        band = max(4, _BAND_ELEMENTS // (w2 * 9 * c * nq))
        for r0 in range(0, h2, band):
            r1 = min(h2, r0 + band)
            e1 = min(h2, r1 + 1)  # one more input row: the odd output rows read it
            g1 = (x[r0:e1].reshape(-1, c) @ wx).view(e1 - r0, w2, nq, 9 * c)
            g1 = g1 + (f2[r0:e1].reshape(-1, c) @ ws).view(e1 - r0, w2, nq, 9 * c)
            g1 = g1.view(e1 - r0, w2, nq, 3, 3, c).permute(0, 1, 3, 4, 2, 5)
            z = _phases(g1.reshape(e1 - r0, w2, 3, 3, -1))[: r1 - r0]
            z = F.leaky_relu(z + b1, 0.1)  # (rows, w2, py, px, Q * c)
            fb = f1p[r0:r1].permute(0, 2, 1, 3, 4).reshape(-1, c)
            y = (z.reshape(-1, c) @ wz).view(r1 - r0, w2, 2, 2, nq, hd)
            y = F.leaky_relu(y + (fb @ wf).view(r1 - r0, w2, 2, 2, nq, hd) + bh, 0.1)
            logits[r0:r1] = (y.reshape(-1, hd) @ wl).view(r1 - r0, w2, 2, 2, nq)
        logits = logits.permute(4, 0, 2, 1, 3).reshape(nq, 1, 2 * h2, 2 * w2)[..., :h1, :w1]
        logits = logits.float() + self.head[2].bias.float()
        logits = F.interpolate(logits, size=tuple(size), mode="bilinear", align_corners=False)
        return logits[:, 0]  # (Q, H, W)

    def forward(
        self, memory: torch.Tensor, q: torch.Tensor, prior: torch.Tensor | None = None
    ) -> torch.Tensor:
        """memory: (B, in_channels, H, W), q: (B, q_dim) [, prior (B, H, W)] -> logits
        (B, H, W); a question a map."""
        size = (memory.shape[-2], memory.shape[-1])
        return self.decode(self.encode(memory), q, size, prior=prior)

    def answer_batch(
        self, memory: torch.Tensor, q: torch.Tensor, prior: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Several questions about one memory, the encoder run once.

        memory: (1, in_channels, H, W) or (in_channels, H, W); q: (Q, q_dim) [, prior
        (Q, H, W)] -> logits (Q, H, W).
        """
        if memory.dim() == 3:
            memory = memory.unsqueeze(0)  # (1, C, H, W)
        if memory.shape[0] != 1:
            raise ValueError(f"answer_batch takes one memory, got a batch of {memory.shape[0]}")
        size = (memory.shape[-2], memory.shape[-1])
        return self.decode(self.encode(memory), q, size, prior=prior)


PRIOR_EPS = 1e-4  # class probabilities clipped to [eps, 1 - eps] before their log-odds


def decoder_prior_logits(class_probs: torch.Tensor) -> torch.Tensor:
    """The priors of every category: the log-odds of each class in the decoded map.

    class_probs: (1, K, H, W) `SceneMemoryModel.class_probs` (zero off the observed cells) ->
    (K, H, W) float32, log(p / (1 - p)) with p clipped to [PRIOR_EPS, 1 - PRIOR_EPS] (about
    -9.2 where p is 0: unobserved cells); a question's prior is its category's row."""
    p = class_probs[0].float().clamp(PRIOR_EPS, 1.0 - PRIOR_EPS)
    return torch.log(p) - torch.log1p(-p)


_BAND_ELEMENTS = 1 << 21  # a band's (rows, w2, Q, 9c) tap products: 4 MB in bf16


def _phases(g: torch.Tensor) -> torch.Tensor:
    """The four output phases of a 3x3, stride-2, padding-1 transposed conv from its taps.

    g: (h, w, 3, 3, C), the input times each tap's weights -> (h, w, py, px, C): output pixel
    (2m + py, 2n + px). Output row 2m takes tap 1 at input row m; row 2m + 1 takes tap 2 at m
    and tap 0 at m + 1 (zero past the last row); columns alike."""
    h, w = g.shape[:2]
    p = g.new_empty(h, w, 2, 2, g.shape[-1])
    p[:, :, 0, 0] = g[:, :, 1, 1]
    p[:, :, 0, 1] = g[:, :, 1, 2]
    p[:, :-1, 0, 1] += g[:, 1:, 1, 0]
    p[:, :, 1, 0] = g[:, :, 2, 1]
    p[:-1, :, 1, 0] += g[1:, :, 0, 1]
    p[:, :, 1, 1] = g[:, :, 2, 2]
    p[:, :-1, 1, 1] += g[:, 1:, 2, 0]
    p[:-1, :, 1, 1] += g[1:, :, 0, 2]
    p[:-1, :-1, 1, 1] += g[1:, 1:, 0, 0]
    return p
