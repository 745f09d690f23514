"""One house, furnished, toured and rendered, with its ground truth: ``emqa sim tour``.

generate_world (plan: house, furniture, tour poses) -> render_tour (frames, observed cells)
-> ground truth (top-down maps, questions) -> one MCAP tour file (``storage.tourfile``).
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim import furniture, textures
from sim.extras import furnish_extras
from sim.groundtruth import observed_cells, semantic_from_instances
from sim.house import House, HouseConfig, build_structure, generate_house
from sim.mesh import SceneObject
from sim.placement import Placement, furnish, to_scene_objects
from sim.questions import generate_questions, seen_steps
from sim.render import LightConfig, Lighting, Renderer
from sim.sensor import SensorConfig, SensorState
from sim.tour import Pose2D, TourConfig, camera_poses, plan_tour
from storage.conventions import CELL_M, CategorySet, Intrinsics, MapGeometry, category_id

__all__ = ["World", "WorldConfig", "generate_world", "write_tour"]

log = logging.getLogger(__name__)
SPLITS = ("train", "val", "test")
FRAME_PERIOD_NS = 100_000_000  # 10 frames/s: 10 cm steps at walking pace


@dataclass(frozen=True)
class WorldConfig:
    width: int = 320
    height: int = 240
    hfov_deg: float = 90.0
    cell_m: float = CELL_M
    house: HouseConfig = field(default_factory=HouseConfig)
    tour: TourConfig = field(default_factory=TourConfig)
    # each placed model a variant of its catalog model (sim.placement): its scale per axis
    # within 1 +- model_variety, its colours per channel within 1 +- 2 model_variety; for
    # training data (0: the catalog models as they are, as val and test tours are made)
    model_variety: float = 0.0
    # the frames as a sensor records them (sim.sensor; off: the renderer's frames); ground
    # truth (observed cells, questions, instance frames) stays the renderer's
    sensor: SensorConfig = field(default_factory=SensorConfig)
    # extra lamps and ambient occlusion (sim.render; off: the lighting as it always was)
    light: LightConfig = field(default_factory=LightConfig)
    # the categories the world places and labels (PAPER: the paper's 12, the shipped weights'
    # world; ALL: the 30 of storage.conventions) and clutter (small void things on tables,
    # desks and counters, things on walls); both placed by sim.extras, both off by default
    categories: CategorySet = CategorySet.PAPER
    clutter: bool = False

    def __post_init__(self) -> None:
        object.__setattr__(self, "categories", CategorySet(self.categories))  # "all" -> ALL

    @property
    def intrinsics(self) -> Intrinsics:
        return Intrinsics.from_hfov(self.width, self.height, self.hfov_deg)


@dataclass
class World:
    """A furnished house and its tour, ready to render."""

    seed: int
    split: str
    config: WorldConfig
    house: House
    placements: list[Placement]
    objects: list[SceneObject]
    lighting: Lighting
    poses2d: list[Pose2D]
    c2w: list[np.ndarray]
    geom: MapGeometry
    clutter: list[Placement] = field(default_factory=list)  # void: instance 0 (sim.extras)

    @property
    def instance_categories(self) -> dict[int, str]:
        return {p.instance_id: p.category for p in self.placements}


def generate_world(seed: int, split: str = "train", config: WorldConfig | None = None) -> World:
    """Plan a world for ``seed``: house, furniture from the ``split`` pool, tour, lighting."""
    if split not in SPLITS:
        raise ValueError(f"split must be one of {', '.join(SPLITS)}, got {split!r}")
    cfg = config or WorldConfig()
    house = generate_house(seed, cfg.house)
    rng = np.random.default_rng([seed, SPLITS.index(split), 0xF0])
    placements = furnish(house, rng, split, furniture, cfg.model_variety)
    clutter: list[Placement] = []
    if cfg.categories is not CategorySet.PAPER or cfg.clutter:  # a generator of their own
        xrng = np.random.default_rng([seed, SPLITS.index(split), 0xE7])
        more, clutter = furnish_extras(house, placements, xrng, split, furniture,
                                       cfg.categories, cfg.clutter, cfg.model_variety)  # fmt: skip
        placements = placements + more
    objects = build_structure(house, rng, textures) + to_scene_objects(placements + clutter)
    ceiling = cfg.house.wall_height_m
    lighting = Lighting.random(rng, [r.rect.centre for r in house.rooms], ceiling)
    if cfg.light.lamps_per_room:
        rects = [(r.rect.x0, r.rect.y0, r.rect.x1, r.rect.y1) for r in house.rooms]
        lamp_rng = np.random.default_rng([seed, SPLITS.index(split), 0x1A4])
        lighting = lighting.with_lamps(lamp_rng, rects, cfg.light.lamps_per_room)
    poses2d, _ = plan_tour(house, [p for p in placements if p.blocks], rng, cfg.tour)
    jitter_rng = np.random.default_rng([seed, 0x7177])
    c2w = camera_poses(poses2d, cfg.tour, jitter_rng, np.random.default_rng([seed, 0xCA3E7A]))
    m = 0.1
    cell = cfg.cell_m
    geom = MapGeometry.covering(
        np.floor(-m / cell) * cell,
        np.floor(-m / cell) * cell,
        house.width + m,
        house.depth + m,
        cell,
    )
    return World(seed, split, cfg, house, placements, objects, lighting, poses2d, c2w, geom,
                 clutter)  # fmt: skip


def write_tour(
    seed: int,
    out: str | Path,
    split: str = "train",
    config: WorldConfig | None = None,
    max_frames: int | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> dict:
    """Generate, render and write a tour with its ground truth to ``out``; return a summary."""
    from storage.tourfile import GroundTruth, TourFrame, TourWriter

    t0 = time.perf_counter()
    world = generate_world(seed, split, config)
    cfg = world.config
    intr = cfg.intrinsics
    n = len(world.c2w) if max_frames is None else min(max_frames, len(world.c2w))
    observed: list[np.ndarray] = []
    render_s = 0.0
    sensor_rng = np.random.default_rng([seed, SPLITS.index(split), 0x5E4])
    sensor = SensorState(cfg.sensor, intr, sensor_rng)
    with Renderer(intr, light=cfg.light) as renderer, TourWriter(out) as writer:
        renderer.set_scene(world.objects, world.lighting)
        writer.write_metadata(
            "emqa.tour",
            {
                "generator": "emqa.sim",
                "seed": str(seed),
                "split": split,
                "width": str(cfg.width),
                "height": str(cfg.height),
                "hfov_deg": str(cfg.hfov_deg),
                "rooms": str(len(world.house.rooms)),
                "area_m2": f"{world.house.area_m2:.2f}",
                **({"model_variety": str(cfg.model_variety)} if cfg.model_variety else {}),
                **({"categories": cfg.categories.value} if cfg.categories != "paper" else {}),
                **({"clutter": "true"} if cfg.clutter else {}),
                **({"sensor": ",".join(cfg.sensor.enabled)} if cfg.sensor.enabled else {}),
                **({"camera": repr(cfg.tour.camera)} if not cfg.tour.camera.fixed else {}),
            },
        )
        for i in range(n):
            t = time.perf_counter()
            frame = renderer.render(world.c2w[i])
            render_s += time.perf_counter() - t
            prev = world.c2w[i - 1] if i else None
            rgb, depth_m = sensor.apply(frame.rgb, frame.depth_m, world.c2w[i], prev)
            writer.write_frame(
                TourFrame(
                    i,
                    i * FRAME_PERIOD_NS,
                    rgb,
                    depth_m,
                    intr,
                    world.c2w[i],
                    frame.instance,
                )
            )
            observed.append(observed_cells(frame.depth_m, intr, world.c2w[i], world.geom))
            if progress is not None:
                progress(i + 1, n)
        inst_map, _height = renderer.render_topdown(world.geom, cfg.house.wall_height_m - 0.05)
        cats = world.instance_categories
        sem = semantic_from_instances(inst_map, {k: category_id(v) for k, v in cats.items()})
        seen = seen_steps(observed, inst_map)
        questions = generate_questions(seen, cats)
        obs_map = np.zeros(world.geom.rows * world.geom.cols, bool)
        for cells in observed:
            obs_map[cells] = True
        instances = {
            p.instance_id: {
                "category": p.category,
                "key": p.key,
                "name": p.name,
                "room": p.room,
                "position_m": [round(p.x, 4), round(p.y, 4), round(p.z, 4)],
                "yaw_rad": round(p.yaw, 5),
            }
            for p in world.placements
        }
        writer.write_ground_truth(
            GroundTruth(
                world.geom,
                sem,
                inst_map,
                instances,
                questions,
                {"seed": str(seed), "split": split},
                observed_map=obs_map.reshape(world.geom.rows, world.geom.cols),
            )
        )
    total_s = time.perf_counter() - t0
    placed = Counter(p.category for p in world.placements)
    return {
        "path": str(out),
        "seed": seed,
        "split": split,
        "frames": n,
        "tour_steps": len(world.c2w),
        "rooms": len(world.house.rooms),
        "room_types": [r.type.value for r in world.house.rooms],
        "area_m2": round(world.house.area_m2, 2),
        "instances": dict(sorted(placed.items())),
        "instances_seen": dict(sorted(Counter(cats[i] for i in seen).items())),
        "questions": dict(Counter(q["type"] for q in questions)),
        "map": {"rows": world.geom.rows, "cols": world.geom.cols, "cell_m": world.geom.cell_m},
        "render_fps": round(n / render_s, 1) if render_s > 0 else None,
        "total_s": round(total_s, 1),
    }
