"""World options of ``emqa sim tour``, ``emqa sim dataset`` and ``emqa eval``: the sensor model
(``sim.sensor``) and how the camera is carried (``sim.tour``: motion preset, height, pitch, roll).

The choices are spelled here so that building the parser imports neither the renderer nor
OpenCV; ``tests/service/test_cli_world.py`` checks them against the enums.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

__all__ = [
    "CATEGORY_SETS",
    "MOTIONS",
    "SENSORS",
    "add_content_options",
    "add_world_options",
    "with_content",
    "world_config",
]

SENSORS = ("none", "kinect")  # sim.sensor.SensorPreset
MOTIONS = ("level", "handheld", "robot")  # sim.tour.Motion
CATEGORY_SETS = ("paper", "all")  # storage.conventions.CategorySet


def add_content_options(p: argparse.ArgumentParser) -> None:
    """Add --categories and --clutter (``sim.world.WorldConfig``, placed by ``sim.extras``)."""
    p.add_argument("--categories", choices=CATEGORY_SETS, default="paper",
                   help="the categories the houses hold and label: the paper's 12 (default, "
                   "the world the shipped weights know) or all 30")  # fmt: skip
    p.add_argument("--clutter", action="store_true",
                   help="small things on tables, desks and counters and things on walls "
                   "(void unless of one of the world's categories)")  # fmt: skip


def with_content(args: argparse.Namespace, cfg: Any) -> Any:
    """``cfg`` (a `sim.world.WorldConfig`) with the categories and clutter of ``args``."""
    return dataclasses.replace(cfg, categories=args.categories, clutter=args.clutter)


def add_world_options(p: argparse.ArgumentParser) -> None:
    """Add --sensor, --sensor-without, --motion, --camera-height, --camera-pitch, --camera-roll,
    --lamps and --ambient-occlusion to ``p``."""
    p.add_argument("--sensor", choices=SENSORS, default="none",
                   help="frames as this sensor records them (default: the renderer's)")  # fmt: skip
    p.add_argument("--sensor-without", default=None, metavar="EFFECT[,EFFECT]",
                   help="the sensor's effects to leave out, e.g. motion_blur,jpeg "
                   "(sim.sensor.EFFECTS)")  # fmt: skip
    p.add_argument("--lamps", type=int, default=0, help="extra lamps per room (default 0)")
    p.add_argument("--ambient-occlusion", type=float, default=0.0, metavar="S",
                   help="screen-space ambient occlusion of strength S in [0, 1] "
                   "(default 0: off)")  # fmt: skip
    p.add_argument("--motion", choices=MOTIONS, default="level",
                   help="how the camera is carried: level (1.5 m, 15 degrees down), handheld "
                   "(1.2-1.7 m, wobbling), robot (0.3-1 m, level)")  # fmt: skip
    for name, what in (("height", "height above the floor, m"),
                       ("pitch", "pitch, degrees down"), ("roll", "roll, degrees")):  # fmt: skip
        p.add_argument(f"--camera-{name}", default=None, metavar="X[,Y]",
                       help=f"the camera's {what}: one value or a range LOW,HIGH (each tour "
                       "draws from it; default: the motion's; a negative one as "
                       f"--camera-{name}=-X,Y)")  # fmt: skip


def world_config(args: argparse.Namespace, base: Any = None) -> Any:
    """``base`` (a `sim.world.WorldConfig`, default one) with the world options of ``args``;
    ValueError naming the option when one is malformed or impossible."""
    from sim.render import LightConfig
    from sim.sensor import EFFECTS, SensorConfig
    from sim.tour import camera_config, parse_range
    from sim.world import WorldConfig

    base = base or WorldConfig()
    ranges = {
        f"{key}": parse_range(text, f"--camera-{flag}")
        for flag, key in (("height", "height_m"), ("pitch", "pitch_deg"), ("roll", "roll_deg"))
        if (text := getattr(args, f"camera_{flag}")) is not None
    }
    try:
        camera = camera_config(args.motion, **ranges)
    except ValueError as exc:
        raise ValueError(f"--motion/--camera-*: {exc}") from exc
    tour = dataclasses.replace(base.tour, camera=camera)
    sensor = SensorConfig.preset(args.sensor)
    if args.sensor_without:
        if args.sensor == "none":
            raise ValueError("--sensor-without needs a --sensor to take effects from")
        without = args.sensor_without.split(",")
        unknown = sorted(set(without) - set(EFFECTS))
        if unknown:
            raise ValueError(f"--sensor-without: no effect {', '.join(unknown)}; the effects "
                             f"are {', '.join(EFFECTS)}")  # fmt: skip
        sensor = dataclasses.replace(sensor, **dict.fromkeys(without, False))
    try:
        light = LightConfig(lamps_per_room=args.lamps, ambient_occlusion=args.ambient_occlusion)
    except ValueError as exc:
        raise ValueError(f"--lamps/--ambient-occlusion: {exc}") from exc
    return dataclasses.replace(base, tour=tour, sensor=sensor, light=light)
