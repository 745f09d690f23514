"""Pictures of a generated world for the docs: frames (RGB, depth, instances) and the
ground-truth top-down semantic map with the tour drawn on it (``emqa sim pictures``)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from sim.groundtruth import semantic_from_instances
from sim.house import House
from sim.render import Renderer
from sim.world import WorldConfig, generate_world
from storage.conventions import CATEGORIES, MapGeometry, category_id, map_to_image

__all__ = ["PALETTE", "colour_instances", "colour_semantic", "make_pictures"]

# one colour per class id (0 = void), RGB
PALETTE = np.array(
    [
        [40, 40, 40],
        [166, 86, 40],
        [247, 129, 191],
        [77, 175, 74],
        [255, 255, 51],
        [228, 26, 28],
        [55, 126, 184],
        [255, 127, 0],
        [152, 78, 163],
        [153, 153, 153],
        [27, 158, 119],
        [102, 102, 204],
        [102, 194, 165],
        # the 18 categories after the paper's 12
        *([255, 215, 0], [0, 0, 139], [176, 224, 230], [188, 143, 143], [0, 206, 209],
          [245, 245, 220], [70, 130, 180], [0, 128, 128], [25, 25, 25], [192, 192, 255],
          [255, 99, 71], [128, 0, 0], [210, 105, 30], [0, 255, 127], [160, 82, 45],
          [135, 206, 250], [85, 107, 47], [255, 0, 255]),
    ],
    np.uint8,
)  # fmt: skip


def colour_semantic(sem: np.ndarray) -> np.ndarray:
    """(rows, cols) class ids -> (rows, cols, 3) uint8 RGB."""
    return PALETTE[np.clip(sem, 0, len(PALETTE) - 1)]


def colour_instances(inst: np.ndarray) -> np.ndarray:
    """(H, W) instance ids -> (H, W, 3) uint8 RGB, a stable colour per id, black for 0."""
    rng = np.random.default_rng(12345)
    lut = rng.integers(60, 256, (int(inst.max()) + 1, 3)).astype(np.uint8)
    lut[0] = 0
    return lut[inst]


def colour_depth(depth_m: np.ndarray, max_m: float = 8.0) -> np.ndarray:
    d = np.clip(depth_m / max_m * 255, 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(255 - d, cv2.COLORMAP_VIRIDIS)[:, :, ::-1]
    rgb[depth_m <= 0] = 0
    return rgb


def _legend(height: int, num_classes: int = 13) -> np.ndarray:
    """The colours of void and the first ``num_classes - 1`` categories."""
    img = np.full((max(height, 8 + 20 * num_classes), 150, 3), 255, np.uint8)
    for i, name in enumerate(("void", *CATEGORIES[: num_classes - 1])):
        y = 8 + i * 20
        cv2.rectangle(img, (6, y), (22, y + 14), PALETTE[i].tolist(), -1)
        cv2.putText(img, name, (28, y + 12), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
    return img


def draw_path(img: np.ndarray, geom: MapGeometry, xy: np.ndarray, colour=(0, 0, 0)) -> None:
    """Draw world points (N, 2) on a map image made by ``map_to_image`` (rows flipped)."""
    row, col = geom.cells_of(xy[:, 0], xy[:, 1])
    pts = np.stack([col, geom.rows - 1 - row], axis=1).astype(np.int32)
    cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
    cv2.circle(img, tuple(int(v) for v in pts[0]), 6, (0, 160, 0), -1)
    cv2.circle(img, tuple(int(v) for v in pts[-1]), 6, (200, 0, 0), -1)


def draw_walls(img: np.ndarray, geom: MapGeometry, house: House) -> None:
    """Room outlines (light grey) on a map image made by ``map_to_image``, doors left open."""

    def px(x: float, y: float) -> tuple[int, int]:
        row, col = geom.cells_of(np.array([x]), np.array([y]))
        return int(col[0]), int(geom.rows - 1 - row[0])

    for room in house.rooms:
        r = room.rect
        cv2.rectangle(img, px(r.x0, r.y0), px(r.x1, r.y1), (200, 200, 200), 2)
    for d in house.doors:
        a = (d.c, d.lo) if d.axis == "x" else (d.lo, d.c)
        b = (d.c, d.hi) if d.axis == "x" else (d.hi, d.c)
        cv2.line(img, px(*a), px(*b), tuple(int(v) for v in PALETTE[0]), 4)


def make_pictures(
    seed: int, out_dir: Path, split: str = "train", frames: int = 4,
    config: WorldConfig | None = None,
) -> list[Path]:  # fmt: skip
    """Write ``frames`` frames (RGB | depth | instances) and the top-down map with the tour."""
    out_dir.mkdir(parents=True, exist_ok=True)
    world = generate_world(seed, split, config)
    intr = world.config.intrinsics
    written: list[Path] = []
    with Renderer(intr) as r:
        r.set_scene(world.objects, world.lighting)
        idx = np.linspace(0, len(world.c2w) - 1, frames + 2)[1:-1].astype(int)
        rows = []
        for i in idx:
            f = r.render(world.c2w[i])
            rows.append(
                np.concatenate(
                    [f.rgb, colour_depth(f.depth_m), colour_instances(f.instance)], axis=1
                )
            )
        path = out_dir / f"frames_seed{seed}.png"
        cv2.imwrite(str(path), cv2.cvtColor(np.concatenate(rows, axis=0), cv2.COLOR_RGB2BGR))
        written.append(path)
        inst, _ = r.render_topdown(world.geom, world.config.house.wall_height_m - 0.05)
    cats = {k: category_id(v) for k, v in world.instance_categories.items()}
    img = np.ascontiguousarray(map_to_image(colour_semantic(semantic_from_instances(inst, cats))))
    draw_walls(img, world.geom, world.house)
    xy = np.array([[p.x, p.y] for p in world.poses2d])
    draw_path(img, world.geom, xy)
    if img.shape[0] >= 270:
        legend = _legend(img.shape[0], len(world.config.categories.categories) + 1)
        pad = np.full((legend.shape[0] - img.shape[0], img.shape[1], 3), 255, np.uint8)
        img = np.concatenate([np.concatenate([img, pad]), legend], axis=1)
    path = out_dir / f"topdown_seed{seed}.png"
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    written.append(path)
    return written
