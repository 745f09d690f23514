from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from models.projection import downsample_depth, lift, project
from storage.conventions import Intrinsics, MapGeometry, backproject
from tests.models._model_helpers import camera_pose, random_frames

GEOM = MapGeometry(-4.0, -4.0, 0.02, 400, 400)


def _floor_depth(intr: Intrinsics, c2w: np.ndarray) -> np.ndarray:
    """(H, W) depth of the floor z = 0 (0 where a ray misses it)."""
    u, v = np.meshgrid(np.arange(intr.width), np.arange(intr.height))
    rays = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones_like(u, float)], -1)
    dz = rays @ c2w[2, :3]  # world z per unit optical depth
    with np.errstate(divide="ignore"):
        s = -c2w[2, 3] / dz
    return np.where(dz < 0, s, 0.0).astype(np.float32)


def _pixel_ids(h: int, w: int) -> torch.Tensor:
    """(1, 1, h, w) float features holding each pixel's flat index."""
    return torch.arange(h * w, dtype=torch.float64).reshape(1, 1, h, w)  # (1, 1, h, w)


def test_floor_seen_pitched_down_lands_where_arithmetic_says() -> None:
    """test that a flat floor seen from 1.5 m, pitched down, fills exactly the predicted cells."""
    intr = Intrinsics.from_hfov(40, 30, 90.0)
    c2w = camera_pose((0.3, -0.2, 1.5), yaw=0.4, pitch=math.radians(50))
    depth = _floor_depth(intr, c2w)
    assert (depth > 0).all()
    pts = backproject(depth, intr, c2w).reshape(-1, 3)
    rows, cols = GEOM.cells_of(pts[:, 0], pts[:, 1])
    inside = GEOM.inside(rows, cols)
    flat = rows[inside] * GEOM.cols + cols[inside]
    cell_of_pixel = dict(zip(np.flatnonzero(inside).tolist(), flat.tolist(), strict=True))
    proj = project(_pixel_ids(30, 40), torch.from_numpy(depth)[None, None], intr, c2w, GEOM)
    assert proj.cell.tolist() == sorted(set(flat.tolist()))
    # Each cell's winning pixel is one whose floor point lies in that cell.
    winners = proj.feats[:, 0].long().tolist()
    assert [cell_of_pixel[p] for p in winners] == proj.cell.tolist()
    assert torch.allclose(proj.height_m, torch.zeros_like(proj.height_m), atol=1e-6)


def test_highest_point_wins_and_points_above_camera_are_dropped() -> None:
    """test that in a cell seen along a vertical line the highest point at most 0.5 m above the
    camera wins, even where it is not the lowest pixel index."""
    intr = Intrinsics.from_hfov(9, 41, 60.0)  # odd width: column 4 is the optical axis
    # Rolled upside down: image rows run up the world, so the highest point has the largest v.
    c2w = camera_pose((0.0, 0.01, 1.5), roll=math.pi)
    depth = np.zeros((41, 9), np.float32)
    depth[:, 4] = 2.01  # a vertical pole at x = 2.01, y = 0.01
    z = 1.5 + (np.arange(41) - intr.cy) / intr.fy * 2.01  # world height of each row's point
    assert np.diff(z).min() > 0 and z.max() > 2.0
    best_v = int(np.flatnonzero(z <= 2.0).max())
    proj = project(_pixel_ids(41, 9), torch.from_numpy(depth)[None, None], intr, c2w, GEOM)
    row, col = GEOM.cells_of(np.array([2.01]), np.array([0.01]))
    assert proj.cell.tolist() == [int(row[0] * GEOM.cols + col[0])]
    assert int(proj.feats[0, 0]) == best_v * 9 + 4
    assert math.isclose(float(proj.height_m[0]), z[best_v], abs_tol=1e-6)


def test_batched_projection_matches_brute_force() -> None:
    """test that a batch of random frames gives, per frame and cell, the pixel a per-pixel loop
    picks: highest world z, ties to the lowest index, invalid and ceiling points dropped."""
    fr = random_frames(3, seed=1, h=12, w=16)
    feats = torch.randn(3, 5, 12, 16)
    depth = fr.depth_m.clone()
    depth[0, 0, :2] = 20.0  # far points leave the map
    proj = project(feats, depth, fr.intr, fr.c2w, GEOM)
    for f in range(3):
        c2w = fr.c2w[f].numpy()
        pts = backproject(depth[f, 0].numpy(), fr.intr, c2w).reshape(-1, 3)
        rows, cols = GEOM.cells_of(pts[:, 0], pts[:, 1])
        best: dict[int, tuple[float, int]] = {}
        for i, d in enumerate(depth[f, 0].reshape(-1).tolist()):
            if d <= 0 or pts[i, 2] > c2w[2, 3] + 0.5 or not GEOM.inside(rows[i], cols[i]):
                continue
            cell = int(rows[i] * GEOM.cols + cols[i])
            if cell not in best or pts[i, 2] > best[cell][0]:
                best[cell] = (pts[i, 2], i)
        cells, got = proj.for_frame(f)
        assert cells.tolist() == sorted(best)
        want = torch.stack([feats[f].reshape(5, -1)[:, best[c][1]] for c in sorted(best)])
        assert torch.equal(got, want)


def test_coarse_features_project_as_their_upsampled_map() -> None:
    """test that features handed over coarse with ``feat_upsample`` 2 and 4 (the winners chosen
    at the fine resolution, only theirs interpolated) give the projection of the whole
    bilinearly upsampled map: the same cells, pixels and heights, the same features to float
    rounding; and that the coarse map is not a stand-in for the fine one without the factor."""
    fr = random_frames(3, seed=2, h=48, w=64)
    for up in (2, 4):
        coarse = torch.randn(3, 6, 48 // (2 * up), 64 // (2 * up))
        fine = torch.nn.functional.interpolate(
            coarse, scale_factor=up, mode="bilinear", align_corners=False
        )
        want = project(fine, fr.depth_m, fr.intr, fr.c2w, GEOM)
        got = project(coarse, fr.depth_m, fr.intr, fr.c2w, GEOM, feat_upsample=up)
        for name in ("frame", "cell", "pixel", "height_m"):
            assert torch.equal(getattr(got, name), getattr(want, name)), (up, name)
        torch.testing.assert_close(got.feats, want.feats, rtol=0, atol=1e-5)
        plain = project(coarse, fr.depth_m, fr.intr, fr.c2w, GEOM)
        assert plain.cell.numel() < want.cell.numel()


def test_frames_lifted_once_project_as_lifted_inside() -> None:
    """test that a projection handed the frames' `lift` (as the pipeline makes it once, to grow
    the map and to project) equals one that lifts them itself, that the lift's extent holds
    every cell it fills, and that a lift of other frames or another resolution is refused."""
    fr = random_frames(3, seed=4, h=48, w=64)
    coarse = torch.randn(3, 6, 12, 16)
    lifted = lift(fr.depth_m, fr.intr, fr.c2w, 24, 32, max_depth_m=6.0)
    want = project(coarse, fr.depth_m, fr.intr, fr.c2w, GEOM, 6.0, feat_upsample=2)
    got = project(coarse, fr.depth_m, fr.intr, fr.c2w, GEOM, 6.0, feat_upsample=2, lifted=lifted)
    for name in ("frame", "cell", "pixel", "height_m", "feats"):
        assert torch.equal(getattr(got, name), getattr(want, name)), name
    x0, y0, x1, y1 = lifted.extent()
    rows, cols = got.cell // GEOM.cols, got.cell % GEOM.cols  # each filled cell's corner
    assert (GEOM.origin_x + cols * GEOM.cell_m >= x0 - GEOM.cell_m).all()
    assert (GEOM.origin_x + cols * GEOM.cell_m <= x1).all()
    assert (GEOM.origin_y + rows * GEOM.cell_m >= y0 - GEOM.cell_m).all()
    assert (GEOM.origin_y + rows * GEOM.cell_m <= y1).all()
    other = lift(fr.depth_m[:2], fr.intr, fr.c2w[:2], 24, 32)
    for wrong in (lift(fr.depth_m, fr.intr, fr.c2w, 48, 64), other):
        with pytest.raises(ValueError, match="lifted"):
            project(coarse, fr.depth_m, fr.intr, fr.c2w, GEOM, feat_upsample=2, lifted=wrong)


def test_half_resolution_features_use_scaled_intrinsics() -> None:
    """test that features at half resolution land where their block centre's ray hits the floor."""
    intr = Intrinsics.from_hfov(32, 24, 90.0)
    c2w = camera_pose((0.0, 0.0, 1.5), pitch=math.pi / 2)  # looking straight down
    depth = torch.full((1, 1, 24, 32), 1.5)
    proj = project(_pixel_ids(12, 16), depth, intr, c2w, GEOM)
    assert proj.cell.numel() == 12 * 16  # 2 cm cells, ~9 cm per feature pixel: all distinct
    pix = proj.feats[:, 0].long()
    u, v = (pix % 16).double(), (pix // 16).double()
    # Centre of feature pixel (u, v) is full-res coordinate (2u + 0.5, 2v + 0.5).
    full = intr
    x_cam = (2 * u + 0.5 - full.cx) / full.fx * 1.5
    y_cam = (2 * v + 0.5 - full.cy) / full.fy * 1.5
    world = torch.tensor(c2w[:3, :3]) @ torch.stack([x_cam, y_cam, torch.full_like(u, 1.5)])
    world += torch.tensor(c2w[:3, 3:4])
    rows, cols = GEOM.cells_of(world[0].numpy(), world[1].numpy())
    assert proj.cell.tolist() == (rows * GEOM.cols + cols).tolist()


def test_downsample_depth_keeps_nearest_valid() -> None:
    """test that depth sampling takes each block's smallest valid depth and 0 for all-invalid."""
    d = torch.tensor([[[[0.0, 2.0, 0.0, 0.0], [3.0, 1.5, 0.0, 0.0]]]])  # (1, 1, 2, 4)
    assert downsample_depth(d, 1, 2).flatten().tolist() == [1.5, 0.0]


def test_values_at_the_winners_are_the_winning_pixels_values() -> None:
    """test that `Projection.at_winners` reads each row's winning pixel of its own frame, and
    that an image of another size is resized bilinearly to the projection's first."""
    import torch.nn.functional as F

    from storage.conventions import Intrinsics, MapGeometry

    torch.manual_seed(0)
    intr = Intrinsics(40.0, 40.0, 16.0, 12.0, 32, 24)
    depth = 1.0 + torch.rand(2, 1, 24, 32)
    poses = [camera_pose((0.0, 0.0, 1.2), pitch=0.6),
             camera_pose((0.05, 0.0, 1.2), yaw=0.3, pitch=0.6)]  # fmt: skip
    c2w = torch.from_numpy(np.stack(poses))
    geom = MapGeometry(-3.0, -3.0, 0.02, 300, 300)
    feats = torch.rand(2, 4, 12, 16)
    proj = project(feats, depth, intr, c2w, geom, feat_upsample=2)
    assert proj.image_size == (24, 32) and len(proj.cell) > 100
    img = torch.rand(2, 5, 24, 32)
    got = proj.at_winners(img)
    want = torch.stack([img[f, :, p // 32, p % 32] for f, p in
                        zip(proj.frame.tolist(), proj.pixel.tolist(), strict=True)])  # fmt: skip
    assert torch.equal(got, want)
    small = torch.rand(2, 5, 12, 16)
    big = F.interpolate(small, size=(24, 32), mode="bilinear", align_corners=False)
    assert torch.equal(proj.at_winners(small), proj.at_winners(big))
    with pytest.raises(ValueError, match="3 images"):
        proj.at_winners(torch.rand(3, 5, 24, 32))
