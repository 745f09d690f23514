"""The default world is the one the shipped weights and the recorded figures were made from:
every switch that adds to it (`WorldConfig.categories`, `WorldConfig.clutter`) is off by default,
and with them off a seed gives exactly the world it gave before they existed."""

import hashlib

import numpy as np
import pytest

from sim.groundtruth import semantic_from_instances
from sim.house import HouseConfig
from sim.render import Renderer
from sim.world import World, WorldConfig, generate_world
from storage.conventions import category_id

SMALL = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=4, max_area_m2=60.0))

# (seed, split, config, plan hash, top-down ground truth hash, middle frame hash), recorded
# from the worlds as they were before the 30 categories and the clutter were added
RECORDED = [
    (5, "train", SMALL, "e3b7c5e9533f8b66", "8d558bd9c322afc5", "4a1d8dba473a6798"),
    (1, "train", WorldConfig(), "27d3afc72fda9ac7", "114601e82e33b8fa", "f91fc2439933639d"),
]
RECORDED_VARIETY = "939243b7e4a3781d"  # seed 2, model_variety 0.2, a small house


def plan_hash(w: World) -> str:
    """A hash of everything a world's plan holds: placements, meshes, lighting, camera poses."""
    h = hashlib.sha256()
    for p in w.placements:
        h.update(f"{p.instance_id}|{p.category}|{p.key}|{p.room}|{p.x:.9f}|{p.y:.9f}|{p.z:.9f}|"
                 f"{p.yaw:.9f}|{p.size}".encode())  # fmt: skip
    for o in w.objects:
        h.update(f"{o.instance_id}|{o.category}|{o.top_down}|{o.name}".encode())
        h.update(np.ascontiguousarray(o.transform, np.float64).tobytes())
        for part in o.mesh.parts:
            h.update(part.positions.tobytes())
            h.update(part.normals.tobytes())
            h.update(part.uvs.tobytes())
            h.update(repr(part.material.color).encode())
            if part.material.texture is not None:
                h.update(part.material.texture.tobytes())
    h.update(repr(w.lighting).encode())
    for c in w.c2w:
        h.update(np.asarray(c, np.float64).tobytes())
    return h.hexdigest()[:16]


@pytest.mark.parametrize(("seed", "split", "cfg", "plan", "truth", "frame"), RECORDED)
def test_default_world_is_bit_identical_to_the_recorded_one(seed, split, cfg, plan, truth, frame):
    """test that a seed's default world, its top-down ground truth and a rendered frame are
    exactly what they were before the category and clutter switches existed."""
    w = generate_world(seed, split, cfg)
    assert plan_hash(w) == plan
    with Renderer(cfg.intrinsics) as r:
        r.set_scene(w.objects, w.lighting)
        inst, _top = r.render_topdown(w.geom, cfg.house.wall_height_m - 0.05)
        fr = r.render(w.c2w[len(w.c2w) // 2])
    cats = {k: category_id(v) for k, v in w.instance_categories.items()}
    sem = semantic_from_instances(inst, cats)
    assert hashlib.sha256(inst.tobytes() + sem.tobytes()).hexdigest()[:16] == truth
    rendered = fr.rgb.tobytes() + fr.depth_m.tobytes() + fr.instance.tobytes()
    assert hashlib.sha256(rendered).hexdigest()[:16] == frame


def test_default_training_world_with_variety_is_unchanged():
    """test that a training world with model variety plans exactly as it did before."""
    cfg = WorldConfig(model_variety=0.2, house=HouseConfig(max_rooms=4, max_area_m2=60.0))
    assert plan_hash(generate_world(2, "train", cfg)) == RECORDED_VARIETY
