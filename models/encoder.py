"""RedNet-style RGB-D encoder-decoder: egocentric segmentation logits and per-pixel features.

As RedNet (Jiang et al. 2018), RGB and depth each get their own stem and the two are fused by
addition; unlike RedNet, one shared ResNet trunk follows the fused stem (RedNet runs two full
ResNet-34 branches), and the decoder is light: bilinear upsampling, an additive skip from each
encoder level and one 3x3 conv per level. The default widths (half a ResNet-18's, one BasicBlock
per stage) cost ~1.3 GFLOP for a 240x320 frame (docs/models.md has the measured speeds).

Shapes: ``rgb (B, 3, H, W)`` float in [0, 1], ``depth_m (B, 1, H, W)`` metres (0 = invalid) ->
``seg_logits (B, 13, H, W)`` and ``feats (B, feat_dim, H'/s, W'/s)`` for ``s = out_stride`` and
``H' = round(H * input_scale)`` (rounded up: ``ceil(H'/s)``). With ``height_input`` the depth
stem reads two channels, ``(B, 2, H, W)``: the depth and each pixel's height above its camera
(`height_above_camera`, what `RGBDEncoder.depth_input` appends), the height channel of HHA
(Gupta et al. 2014) for a world whose floor is not known, only its up axis (world +z).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from models._checkpoint import Checkpointable
from storage.conventions import PAPER_NUM_CLASSES, Intrinsics

__all__ = ["BasicBlock", "EncoderConfig", "RGBDEncoder", "height_above_camera"]

_RGB_MEAN = (0.485, 0.456, 0.406)
_RGB_STD = (0.229, 0.224, 0.225)
_DEPTH_MEAN_M = 2.0
_DEPTH_STD_M = 1.5
_HEIGHT_SCALE_M = 1.0


@dataclass(frozen=True)
class EncoderConfig:
    """Widths and depths of `RGBDEncoder`.

    widths: channels of the four ResNet stages (strides 4, 8, 16, 32).
    blocks: BasicBlocks per stage.
    stem_width: channels of the two stems (stride 2).
    feat_dim: channels of the feature map handed to the projection.
    out_stride: 1, 2 or 4: resolution of the feature map relative to the (scaled) input.
    input_scale: the frames are resized by this factor before the network (0.5: a 240x320 frame
        runs at 120x160, a quarter of the cost, with the whole view as context); logits come
        back at the frame's size, features at ``round(H * input_scale) / out_stride``.
    feat_upsample: the feature map is enlarged bilinearly by this factor after the network (no
        parameters: denser projection for the cost of an interpolation; training the
        segmentation never pays for it). `models.projection.project` can do it for the winning
        pixels only (``forward(..., upsample=False)`` and its ``feat_upsample``).
    height_input: the depth stem also reads each pixel's height above the camera (world z,
        metres), so that a table top and a bed are told apart by how high they are, whatever
        their colour and wherever they fall in the frame.
    """

    widths: tuple[int, int, int, int] = (32, 64, 128, 256)
    blocks: tuple[int, int, int, int] = (1, 1, 1, 1)
    stem_width: int = 32
    feat_dim: int = 64
    out_stride: int = 2
    num_classes: int = PAPER_NUM_CLASSES  # void + the categories it knows (checkpoints keep theirs)
    input_scale: float = 1.0
    feat_upsample: int = 1
    height_input: bool = False

    def __post_init__(self) -> None:
        if self.out_stride not in (1, 2, 4):
            raise ValueError(f"out_stride must be 1, 2 or 4, not {self.out_stride}")
        if len(self.widths) != 4 or len(self.blocks) != 4:
            raise ValueError(f"need four stages, got widths={self.widths} blocks={self.blocks}")
        if not 0.1 <= self.input_scale <= 1.0:
            raise ValueError(f"input_scale must be in [0.1, 1], not {self.input_scale}")


def _conv_bn_relu(cin: int, cout: int, k: int = 3, stride: int = 1) -> nn.Sequential:
    return nn.Sequential(
        nn.Conv2d(cin, cout, k, stride, k // 2, bias=False),
        nn.BatchNorm2d(cout),
        nn.ReLU(inplace=True),
    )


class BasicBlock(nn.Module):
    """ResNet BasicBlock: two 3x3 convs with BN and an identity (or 1x1 strided) shortcut."""

    def __init__(self, cin: int, cout: int, stride: int = 1) -> None:
        super().__init__()
        self.conv1 = nn.Conv2d(cin, cout, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(cout)
        self.conv2 = nn.Conv2d(cout, cout, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(cout)
        self.shortcut: nn.Module = nn.Identity()
        if stride != 1 or cin != cout:
            self.shortcut = nn.Sequential(
                nn.Conv2d(cin, cout, 1, stride, bias=False), nn.BatchNorm2d(cout)
            )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x: (B, cin, H, W) -> (B, cout, H/stride, W/stride)."""
        y = F.relu(self.bn1(self.conv1(x)), inplace=True)
        y = self.bn2(self.conv2(y))
        return F.relu(y + self.shortcut(x), inplace=True)


def _stage(cin: int, cout: int, n: int, stride: int) -> nn.Sequential:
    return nn.Sequential(
        BasicBlock(cin, cout, stride), *(BasicBlock(cout, cout) for _ in range(n - 1))
    )


class _Up(nn.Module):
    """Decoder level: 1x1 to the skip's width, bilinear upsample to its size, add, 3x3 conv."""

    def __init__(self, cin: int, cout: int) -> None:
        super().__init__()
        self.reduce = nn.Conv2d(cin, cout, 1, bias=False)
        self.fuse = _conv_bn_relu(cout, cout)

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        """x: (B, cin, h, w), skip: (B, cout, H, W) -> (B, cout, H, W)."""
        x = F.interpolate(
            self.reduce(x), size=skip.shape[-2:], mode="bilinear", align_corners=False
        )
        return self.fuse(x + skip)


def height_above_camera(
    depth_m: torch.Tensor, intr: Intrinsics, c2w: torch.Tensor | np.ndarray
) -> torch.Tensor:
    """(B, 1, H, W) float32: each pixel's world z minus its camera's, in metres (0 where the
    depth is invalid). depth_m (B, 1, H, W) metres, ``intr`` of any resolution (scaled to H x W),
    c2w (B, 4, 4) camera-to-world (world +z up). float32 throughout (a micrometre at 10 m;
    float64 made it a tenth of a training step)."""
    h, w = depth_m.shape[-2:]
    if (intr.width, intr.height) != (w, h):
        intr = intr.scaled(w, h)
    dev = depth_m.device
    rot_z = torch.as_tensor(c2w, device=dev)[:, 2, :3].to(torch.float64)  # (B, 3): world z of axes
    u = (torch.arange(w, dtype=torch.float64, device=dev) - intr.cx) / intr.fx  # (W,) x / depth
    v = (torch.arange(h, dtype=torch.float64, device=dev) - intr.cy) / intr.fy  # (H,) y / depth
    col = (rot_z[:, :1] * u).float()[:, None, :]  # (B, 1, W)
    row = (rot_z[:, 1:2] * v + rot_z[:, 2:3]).float()[:, :, None]  # (B, H, 1)
    d = depth_m[:, 0].float()
    up = d * (col + row)  # (B, H, W): world z above the camera
    valid = torch.isfinite(d) & (d > 0)
    return torch.where(valid, up, 0.0)[:, None]


class RGBDEncoder(nn.Module, Checkpointable):
    """RGB-D encoder-decoder giving segmentation logits and a feature map (see module doc)."""

    config_class = EncoderConfig

    def __init__(self, config: EncoderConfig | None = None) -> None:
        super().__init__()
        self.config = cfg = config or EncoderConfig()
        w, s = cfg.widths, cfg.stem_width
        self.rgb_stem = _conv_bn_relu(3, s, 7, 2)
        self.depth_stem = _conv_bn_relu(1 + int(cfg.height_input), s, 7, 2)
        self.pool = nn.MaxPool2d(3, 2, 1)
        self.layer1 = _stage(s, w[0], cfg.blocks[0], 1)
        self.layer2 = _stage(w[0], w[1], cfg.blocks[1], 2)
        self.layer3 = _stage(w[1], w[2], cfg.blocks[2], 2)
        self.layer4 = _stage(w[2], w[3], cfg.blocks[3], 2)
        self.up3 = _Up(w[3], w[2])
        self.up2 = _Up(w[2], w[1])
        self.up1 = _Up(w[1], w[0])
        self.to_feat = _conv_bn_relu(w[0], cfg.feat_dim)
        # Stride 4 -> out_stride: 2x2 transposed convs, with a 1x1 skip from the stride-2 stem.
        n_up = {4: 0, 2: 1, 1: 2}[cfg.out_stride]
        self.upsample = nn.ModuleList(
            nn.Sequential(
                nn.ConvTranspose2d(cfg.feat_dim, cfg.feat_dim, 2, 2, bias=False),
                nn.BatchNorm2d(cfg.feat_dim),
                nn.ReLU(inplace=True),
            )
            for _ in range(n_up)
        )
        self.stem_skip = nn.Conv2d(s, cfg.feat_dim, 1) if n_up else None
        self.classifier = nn.Conv2d(cfg.feat_dim, cfg.num_classes, 1)
        self.register_buffer("rgb_mean", torch.tensor(_RGB_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("rgb_std", torch.tensor(_RGB_STD).view(1, 3, 1, 1), persistent=False)

    def forward(
        self, rgb: torch.Tensor, depth_m: torch.Tensor, upsample: bool = True
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """rgb: (B, 3, H, W) in [0, 1], depth_m: (B, 1, H, W) metres (with ``height_input``
        (B, 2, H, W), `depth_input`'s) -> (seg_logits (B, num_classes, H, W),
        feats (B, feat_dim, h, w)): h, w the network's ``ceil(round(H * input_scale) /
        out_stride)`` times ``feat_upsample``, or without ``upsample`` before it
        (`upsample_feats` makes them)."""
        if rgb.shape[-2:] != depth_m.shape[-2:]:
            raise ValueError(
                f"rgb {tuple(rgb.shape)} and depth {tuple(depth_m.shape)} differ in size"
            )
        want = 1 + int(self.config.height_input)
        if depth_m.dim() != 4 or depth_m.shape[1] != want:
            raise ValueError(
                f"this encoder reads {want} depth channel(s) (height_input="
                f"{self.config.height_input}), got depth {tuple(depth_m.shape)}"
                + (": pass depth_input(depth_m, intr, c2w)" if want == 2 else "")
            )
        out_size = rgb.shape[-2:]
        rgb, depth_m = self.scale_input(rgb, depth_m)
        logits, feats = self.forward_scaled(rgb, depth_m)
        if logits.shape[-2:] != out_size:
            logits = F.interpolate(logits, size=out_size, mode="bilinear", align_corners=False)
        return logits, self.upsample_feats(feats) if upsample else feats

    def upsample_feats(self, feats: torch.Tensor) -> torch.Tensor:
        """The network's features (B, C, h, w) enlarged bilinearly by ``feat_upsample``."""
        f = self.config.feat_upsample
        if f == 1:
            return feats
        return F.interpolate(feats, scale_factor=f, mode="bilinear", align_corners=False)

    def depth_input(
        self, depth_m: torch.Tensor, intr: Intrinsics, c2w: torch.Tensor | np.ndarray
    ) -> torch.Tensor:
        """What this encoder reads for depth_m (B, 1, H, W): the depth itself, or with
        ``height_input`` the depth and `height_above_camera` (B, 2, H, W)."""
        if not self.config.height_input:
            return depth_m
        return torch.cat([depth_m, height_above_camera(depth_m, intr, c2w).to(depth_m.dtype)], 1)

    def scale_input(
        self, rgb: torch.Tensor, depth_m: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Frames resized by ``input_scale``: area for colour, nearest for depth (no mixing of
        holes into valid depth)."""
        if self.config.input_scale == 1.0:
            return rgb, depth_m
        size = tuple(max(1, round(n * self.config.input_scale)) for n in rgb.shape[-2:])
        return (F.interpolate(rgb, size=size, mode="area"),
                F.interpolate(depth_m, size=size, mode="nearest"))  # fmt: skip

    def forward_scaled(
        self, rgb: torch.Tensor, depth_m: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The network on frames already at its input size: logits at that size, features at
        its 1 / out_stride, before ``feat_upsample`` (training's cheap path)."""
        x_rgb = (rgb - self.rgb_mean) / self.rgb_std
        x_d = (depth_m[:, :1] - _DEPTH_MEAN_M) / _DEPTH_STD_M
        if self.config.height_input:  # metres above the camera: floor ~ -1.5, ceiling ~ +1
            x_d = torch.cat([x_d, depth_m[:, 1:2] / _HEIGHT_SCALE_M], 1)
        stem = self.rgb_stem(x_rgb) + self.depth_stem(x_d)  # (B, s, H/2, W/2): RedNet's fusion
        e1 = self.layer1(self.pool(stem))  # (B, w0, H/4, W/4)
        e2 = self.layer2(e1)  # (B, w1, H/8, W/8)
        e3 = self.layer3(e2)  # (B, w2, H/16, W/16)
        e4 = self.layer4(e3)  # (B, w3, H/32, W/32)
        d = self.up1(self.up2(self.up3(e4, e3), e2), e1)  # (B, w0, H/4, W/4)
        feats = self.to_feat(d)  # (B, feat_dim, H/4, W/4)
        for i, up in enumerate(self.upsample):
            feats = up(feats)  # doubles H and W
            if i == 0 and self.stem_skip is not None:
                feats = feats[..., : stem.shape[-2], : stem.shape[-1]] + self.stem_skip(stem)
        h = -(-rgb.shape[-2] // self.config.out_stride)
        w = -(-rgb.shape[-1] // self.config.out_stride)
        feats = feats[..., :h, :w]  # (B, feat_dim, ceil(H/s), ceil(W/s))
        logits = F.interpolate(
            self.classifier(feats), size=rgb.shape[-2:], mode="bilinear", align_corners=False
        )  # (B, num_classes, H, W)
        return logits, feats
