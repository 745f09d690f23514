"""Training data from tour files: one house at a time, frames and ground truth in RAM.

A house's tour (``storage.tourfile``) gives frames with ground-truth instance ids; its ground truth
gives the top-down instance map and each instance's category. From them:

- egocentric labels: class id of each pixel's instance (0 = void);
- per-step observed cells (``sim.groundtruth.observed_cells``), from which the paper's 20-step
  short tours with 250x250 crops and their questions are cut (``sim.short_tours``).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from sim.groundtruth import observed_cells
from storage.conventions import Intrinsics, category_id
from storage.tourfile import GroundTruth, read_frames, read_ground_truth

__all__ = ["HouseData", "class_lut", "load_house", "tour_files"]

log = logging.getLogger(__name__)


@dataclass
class HouseData:
    """rgb (T, H, W, 3) uint8; depth_mm (T, H, W) uint16; c2w (T, 4, 4) float64;
    labels (T, H, W) uint8 class ids; observed: per step, flat cells of ``gt.geom``."""

    path: Path
    rgb: np.ndarray
    depth_mm: np.ndarray
    c2w: np.ndarray
    labels: np.ndarray
    intr: Intrinsics
    gt: GroundTruth
    observed: list[np.ndarray]
    # the poses the models see: ``c2w``, or a noisy copy (`with_pose_noise`); ground truth,
    # observed cells and answers always use the exact ``c2w``
    c2w_model: np.ndarray | None = None

    def model_poses(self) -> np.ndarray:
        return self.c2w if self.c2w_model is None else self.c2w_model

    def with_pose_noise(self, noise: str, seed: int) -> HouseData:
        """The house with noisy poses for the models (`models.pose_noise`)."""
        from models.pose_noise import PoseNoise

        f = PoseNoise.parse(noise).stream(seed)
        self.c2w_model = np.stack([f(c) for c in self.c2w])
        return self

    def __len__(self) -> int:
        return len(self.rgb)

    @property
    def categories(self) -> dict[int, str]:
        return {int(k): v["category"] for k, v in self.gt.instances.items()}

    def tensors(
        self, idx: np.ndarray | list[int], height: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """rgb (B, 3, H, W) float in [0, 1], depth_m (B, 1, H, W) of frames ``idx``; with
        ``height``, depth (B, 2, H, W) with each pixel's height above the camera of the models'
        poses (`models.encoder.height_above_camera`, what an encoder with the height input
        reads)."""
        rgb = torch.from_numpy(self.rgb[idx]).permute(0, 3, 1, 2).float() / 255.0
        depth = torch.from_numpy(self.depth_mm[idx].astype(np.float32) / 1000.0)[:, None]
        if height:
            from models.encoder import height_above_camera

            up = height_above_camera(depth, self.intr, self.model_poses()[idx])
            depth = torch.cat([depth, up], 1)
        return rgb, depth


def tour_files(folder: str | Path) -> list[Path]:
    files = sorted(Path(folder).glob("*.mcap"))
    if not files:
        raise FileNotFoundError(f"no .mcap tours in {folder}; make them with `emqa sim dataset`")
    return files


def class_lut(instances: dict) -> np.ndarray:
    """(65536,) uint8: a ground truth's instance id -> class id (0 where no instance)."""
    lut = np.zeros(65536, np.uint8)
    for k, v in instances.items():
        lut[int(k)] = category_id(v["category"])
    return lut


def load_house(
    path: str | Path, every: int = 1, max_frames: int | None = None, observed: bool = True
) -> HouseData:
    """Read a tour with ground truth: every ``every``-th frame, and (``observed``) the observed
    cells of every frame."""
    path = Path(path)
    gt = read_ground_truth(path)
    if gt is None:
        raise ValueError(f"{path} has no ground truth (emqa.map); training needs simulator tours")
    lut = class_lut(gt.instances)
    rgb, depth, c2w, labels, cells = [], [], [], [], []
    intr = None
    for i, f in enumerate(read_frames(path)):
        if max_frames is not None and i >= max_frames:
            break
        if observed:
            cells.append(observed_cells(f.depth_m, f.intr, f.c2w, gt.geom))
        if i % every:
            continue
        intr = f.intr
        rgb.append(f.rgb)
        depth.append(np.clip(np.rint(f.depth_m * 1000), 0, 65535).astype(np.uint16))
        c2w.append(f.c2w)
        labels.append(lut[f.instances] if f.instances is not None else np.zeros_like(depth[-1]))
    if intr is None:
        raise ValueError(f"{path} has no frames")
    log.debug("loaded %s: %d frames", path.name, len(rgb))
    return HouseData(
        path,
        np.stack(rgb),
        np.stack(depth),
        np.stack(c2w),
        np.stack(labels).astype(np.uint8),
        intr,
        gt,
        cells,
    )
