"""Egocentric features to top-down cells: lift with depth, move to the world, z-buffer from above.

For each frame: pixels of the feature map are lifted with the depth sampled at the feature
resolution and the intrinsics scaled to it (`storage.conventions.Intrinsics.scaled`), moved to the
world with ``c2w`` and binned into the cells of a `MapGeometry` (rows along world +y, columns along
+x). Dropped: invalid depth (<= 0, NaN, inf, beyond ``max_depth_m``), cells outside the map and
points more than ``max_above_camera_m`` (0.5 m, as SMNet) above the camera. Per frame and cell the
pixel with the highest world z wins (a z-buffer seen from above); ties go to the lowest pixel
index (row-major), so the result is deterministic.

Features may come coarser than the projection's pixels (``feat_upsample`` f: a (h, w) feature map
stands for the (f*h, f*w) map that bilinear upsampling, ``align_corners=False``, would make): the
winners are then chosen at the fine resolution and only their features are interpolated, so that
the cost of a finer projection grows with the cells it fills rather than with its pixels.

Geometry is computed in float64 (as `storage.conventions.backproject`), features keep their dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
import torch.nn.functional as F

from storage.conventions import Intrinsics, MapGeometry

__all__ = [
    "MAX_ABOVE_CAMERA_M",
    "Lifted",
    "Projection",
    "downsample_depth",
    "frame_points",
    "lift",
    "project",
    "upsampled_at",
]

MAX_ABOVE_CAMERA_M = 0.5


@dataclass(frozen=True)
class Projection:
    """Winning pixels of a batch of frames, sorted by (frame, cell); one row per observed cell.

    frame: (N,) int64 frame index within the batch; cell: (N,) int64 flat cell ``row*cols+col``;
    feats: (N, C) features of the winning pixels; height_m: (N,) float64 their world z;
    pixel: (N,) int64 flat index ``v*w+u`` of the winning pixel in the projection's image (the
    features' resolution times ``feat_upsample``), whose ``(h, w)`` is ``image_size``.
    """

    frame: torch.Tensor
    cell: torch.Tensor
    feats: torch.Tensor
    height_m: torch.Tensor
    pixel: torch.Tensor
    n_frames: int
    image_size: tuple[int, int] = (0, 0)

    def for_frame(self, i: int) -> tuple[torch.Tensor, torch.Tensor]:
        """(cells (n,), feats (n, C)) of frame ``i``."""
        lo, hi = self.frame_bounds()[i : i + 2].tolist()
        return self.cell[lo:hi], self.feats[lo:hi]

    def at_winners(self, image: torch.Tensor) -> torch.Tensor:
        """(B, C, H, W) per-pixel values of the projected frames -> (N, C) their values at
        each row's winning pixel (``pixel`` indexes the projection's image: ``image`` is
        resized to it bilinearly if its size differs, as the encoder enlarges its logits).
        """
        b, c = image.shape[:2]
        if b != self.n_frames:
            raise ValueError(f"{b} images for a projection of {self.n_frames} frames")
        if tuple(image.shape[-2:]) != self.image_size:
            image = F.interpolate(image, size=self.image_size, mode="bilinear",
                                  align_corners=False)  # fmt: skip
        return image.reshape(b, c, -1)[self.frame, :, self.pixel]  # (N, C)

    def frame_bounds(self) -> torch.Tensor:
        """(n_frames + 1,) offsets: frame i's rows are ``[b[i], b[i+1])``."""
        counts = torch.bincount(self.frame, minlength=self.n_frames)
        return torch.cat([counts.new_zeros(1), counts.cumsum(0)])


def downsample_depth(depth_m: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Depth at a lower resolution by an integer factor: the nearest valid depth in each block.

    depth_m: (B, 1, H, W) metres, 0 = invalid -> (B, 1, height, width); H = f*height, W = f*width.
    The minimum valid depth of each f x f block (0 if none is valid): averaging would invent
    "flying" points between a foreground edge and the background behind it.
    """
    h, w = depth_m.shape[-2:]
    if (h, w) == (height, width):
        return depth_m
    f = h // height
    if f * height != h or f * width != w:
        raise ValueError(f"depth {h}x{w} is not an integer multiple of features {height}x{width}")
    d = torch.where(torch.isfinite(depth_m) & (depth_m > 0), depth_m, torch.inf)
    d = -F.max_pool2d(-d, f)  # (B, 1, height, width): min over each f x f block
    return torch.where(torch.isfinite(d), d, torch.zeros_like(d))


def frame_points(depth_m: torch.Tensor, intr: Intrinsics, c2w: torch.Tensor) -> torch.Tensor:
    """World points of every pixel, float64.

    depth_m: (B, 1, h, w) metres at the resolution ``intr`` describes; c2w: (B, 4, 4) or (4, 4).
    Returns (B, h*w, 3) world points, pixels in row-major order.
    """
    b, _, h, w = depth_m.shape
    if (intr.width, intr.height) != (w, h):
        raise ValueError(f"intrinsics are for {intr.width}x{intr.height}, depth is {w}x{h}")
    dev = depth_m.device
    c2w = torch.as_tensor(c2w, dtype=torch.float64, device=dev).expand(b, 4, 4)
    v, u = torch.meshgrid(
        torch.arange(h, dtype=torch.float64, device=dev),
        torch.arange(w, dtype=torch.float64, device=dev),
        indexing="ij",
    )
    z = depth_m.reshape(b, h * w).to(torch.float64)  # (B, h*w)
    x = ((u.reshape(-1) - intr.cx) / intr.fx) * z
    y = ((v.reshape(-1) - intr.cy) / intr.fy) * z
    pts = torch.stack([x, y, z], dim=-1)  # (B, h*w, 3) optical frame
    return pts @ c2w[:, :3, :3].transpose(1, 2) + c2w[:, None, :3, 3]  # (B, h*w, 3) world


def _valid(
    depth: torch.Tensor,
    pts: torch.Tensor,
    c2w: torch.Tensor,
    max_depth_m: float | None,
    max_above_camera_m: float,
) -> torch.Tensor:
    """(B, h*w) bool: valid depth, within range, not too far above the camera."""
    b = depth.shape[0]
    d = depth.reshape(b, -1)  # (B, h*w)
    ok = torch.isfinite(d) & (d > 0)
    if max_depth_m is not None:
        ok &= d <= max_depth_m
    cam_z = torch.as_tensor(c2w, dtype=torch.float64, device=depth.device).expand(b, 4, 4)[:, 2, 3]
    return ok & (pts[..., 2] <= cam_z[:, None] + max_above_camera_m)


@dataclass(frozen=True)
class Lifted:
    """A batch of frames' pixels at the projection's resolution (h, w), in the world: what
    `project` bins. pts: (B, h*w, 3) float64 world points, pixels in row-major order; ok:
    (B, h*w) bool, the points kept (valid depth, within range, not too far above the camera)."""

    pts: torch.Tensor
    ok: torch.Tensor
    h: int
    w: int

    def extent(self) -> tuple[float, float, float, float] | None:
        """World ``(xmin, ymin, xmax, ymax)`` of the kept points, or None if there are none:
        what a map must hold for `project` to drop no point as out of the map."""
        if not bool(self.ok.any()):
            return None
        xy = self.pts[..., :2][self.ok]  # (n, 2)
        lo, hi = xy.min(0).values.tolist(), xy.max(0).values.tolist()
        return lo[0], lo[1], hi[0], hi[1]


def lift(
    depth_m: torch.Tensor,
    intr: Intrinsics,
    c2w: torch.Tensor | np.ndarray,
    h: int,
    w: int,
    max_depth_m: float | None = None,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
) -> Lifted:
    """The pixels of a (h, w) projection in the world. depth_m: (B, 1, H, W) metres at the
    full resolution ``intr`` describes, H, W integer multiples of h, w (sampled down with
    `downsample_depth`); c2w: (B, 4, 4) or (4, 4) camera-to-world."""
    depth = downsample_depth(depth_m, h, w)  # (B, 1, h, w)
    intr_f = intr if (intr.width, intr.height) == (w, h) else intr.scaled(w, h)
    c2w_t = torch.as_tensor(c2w, dtype=torch.float64, device=depth_m.device)
    pts = frame_points(depth, intr_f, c2w_t)  # (B, h*w, 3)
    return Lifted(pts, _valid(depth, pts, c2w_t, max_depth_m, max_above_camera_m), h, w)


def upsampled_at(feats: torch.Tensor, factor: int, pixel: torch.Tensor) -> torch.Tensor:
    """Rows of ``F.interpolate(feats, scale_factor=factor, mode="bilinear",
    align_corners=False)`` at flat pixels of the batch, without making the whole map.

    feats: (B, C, h, w); pixel: (N,) int64 ``b*(H*W) + v*W + u`` with H, W = factor*h, factor*w.
    Returns (N, C) in feats' dtype.
    """
    b, c, h, w = feats.shape
    flat = feats.permute(0, 2, 3, 1).reshape(b * h * w, c)  # (B*h*w, C) HWC
    if factor == 1:
        return flat[pixel]
    big_w = factor * w
    frame, rest = pixel // (factor * h * big_w), pixel % (factor * h * big_w)

    def taps(i: torch.Tensor, n: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        src = ((i.to(feats.dtype) + 0.5) * (1.0 / factor) - 0.5).clamp_min(0.0)  # as interpolate
        lo = src.long()
        return lo, (lo + 1).clamp_max(n - 1), (src - lo.to(feats.dtype))[:, None]

    y0, y1, ly = taps(rest // big_w, h)
    x0, x1, lx = taps(rest % big_w, w)
    base = frame * (h * w)

    def rows(y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
        return flat.index_select(0, base + y * w + x)  # (N, C)

    top = torch.lerp(rows(y0, x0), rows(y0, x1), lx)  # lerp: half the passes of (1-t)a + tb
    return top.lerp_(torch.lerp(rows(y1, x0), rows(y1, x1), lx), ly)


def project(
    feats: torch.Tensor,
    depth_m: torch.Tensor,
    intr: Intrinsics,
    c2w: torch.Tensor | np.ndarray,
    geom: MapGeometry,
    max_depth_m: float | None = None,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
    feat_upsample: int = 1,
    lifted: Lifted | None = None,
) -> Projection:
    """Project a batch of feature maps onto the map's cells, highest point winning per cell.

    feats: (B, C, h, w), standing for their bilinear upsampling by ``feat_upsample`` (the
    module's docstring); depth_m: (B, 1, H, W) metres at the full resolution ``intr``
    describes, H, W integer multiples of the projection's ``feat_upsample * (h, w)`` (sampled
    down with `downsample_depth`); c2w: (B, 4, 4) or (4, 4) camera-to-world. ``lifted``: the
    same frames' `lift` at the projection's resolution, when already made (the map was grown
    to its extent), else made here. Returns a `Projection` sorted by (frame, cell).
    """
    b, h0, w0 = feats.shape[0], *feats.shape[-2:]
    h, w = feat_upsample * h0, feat_upsample * w0
    if lifted is None:
        lifted = lift(depth_m, intr, c2w, h, w, max_depth_m, max_above_camera_m)
    elif (lifted.h, lifted.w) != (h, w) or lifted.pts.shape[0] != b:
        raise ValueError(f"lifted {lifted.pts.shape[0]} frames at {lifted.w}x{lifted.h}, "
                         f"the projection is of {b} at {w}x{h}")  # fmt: skip
    pts, ok = lifted.pts, lifted.ok  # (B, h*w, 3), (B, h*w)
    col = torch.floor((pts[..., 0] - geom.origin_x) / geom.cell_m)
    row = torch.floor((pts[..., 1] - geom.origin_y) / geom.cell_m)
    ok = ok & (row >= 0) & (row < geom.rows) & (col >= 0) & (col < geom.cols)
    n_cells = geom.rows * geom.cols
    flat_cell = row.clamp(0, geom.rows - 1).long() * geom.cols + col.clamp(0, geom.cols - 1).long()
    frame_ix, pix = ok.nonzero(as_tuple=True)  # (n,) each: kept points, sorted by (frame, pixel)
    key = frame_ix * n_cells + flat_cell[frame_ix, pix]  # (n,) one key per (frame, cell)
    uniq, group = torch.unique(key, sorted=True, return_inverse=True)  # (N,), (n,)
    z = pts[frame_ix, pix, 2]  # (n,) world heights
    n = uniq.numel()
    zmax = torch.full((n,), -torch.inf, dtype=z.dtype, device=z.device)
    zmax = zmax.scatter_reduce(0, group, z, reduce="amax")  # (N,) highest z per (frame, cell)
    flat_pix = frame_ix * (h * w) + pix  # (n,) index into the batch's pixels
    cand = torch.where(z == zmax[group], flat_pix, torch.iinfo(torch.int64).max)
    win = torch.full((n,), torch.iinfo(torch.int64).max, dtype=torch.int64, device=z.device)
    win = win.scatter_reduce(0, group, cand, reduce="amin")  # (N,) lowest winning pixel
    return Projection(
        frame=uniq // n_cells,
        cell=uniq % n_cells,
        feats=upsampled_at(feats, feat_upsample, win),  # (N, C)
        height_m=pts.reshape(-1, 3)[win, 2],  # (N,)
        pixel=win % (h * w),
        n_frames=b,
        image_size=(h, w),
    )
