"""``emqa bench sim``: rendering speed on furnished, textured houses."""

from __future__ import annotations

import dataclasses
import os
import platform
import time

from sim.render import Renderer
from sim.world import WorldConfig, generate_world

__all__ = ["bench_render"]


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def bench_render(
    seeds: list[int], frames: int = 300, width: int = 320, height: int = 240,
    config: WorldConfig | None = None,
) -> dict:  # fmt: skip
    """Frames/s of ``Renderer.render`` along each house's tour (scene upload not counted), in
    worlds of ``config`` (default: the default world) at ``width`` x ``height``."""
    cfg = dataclasses.replace(config or WorldConfig(), width=width, height=height)
    houses = []
    for seed in seeds:
        t0 = time.perf_counter()
        world = generate_world(seed, "train", cfg)
        plan_s = time.perf_counter() - t0
        with Renderer(cfg.intrinsics) as r:
            t1 = time.perf_counter()
            r.set_scene(world.objects, world.lighting)
            upload_s = time.perf_counter() - t1
            poses = world.c2w[:frames]
            r.render(poses[0])  # warm-up
            t2 = time.perf_counter()
            for c2w in poses:
                r.render(c2w)
            fps = len(poses) / (time.perf_counter() - t2)
        houses.append(
            {
                "seed": seed,
                "rooms": len(world.house.rooms),
                "area_m2": round(world.house.area_m2, 1),
                "pieces": len(world.placements),
                "clutter": len(world.clutter),
                "triangles": sum(o.mesh.triangles for o in world.objects),
                "plan_s": round(plan_s, 2),
                "upload_s": round(upload_s, 2),
                "frames": len(poses),
                "render_fps": round(fps, 1),
            }
        )
    return {
        "bench": "sim.render",
        "width": width,
        "height": height,
        "render_fps_mean": round(sum(h["render_fps"] for h in houses) / len(houses), 1),
        "houses": houses,
        "machine": {
            "cpu": _cpu_model(),
            "threads": os.cpu_count(),
            "python": platform.python_version(),
        },
    }
