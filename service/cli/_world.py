"""World options of ``emqa sim tour``, ``emqa sim dataset`` and ``emqa eval``: the sensor model
(``sim.sensor``) and how the camera is carried (``sim.tour``: motion preset, height, pitch, roll).

The choices are spelled here so that building the parser imports neither the renderer nor
OpenCV; ``tests/service/test_cli_world.py`` checks them against the enums.
"""

from __future__ import annotations

import argparse
import dataclasses
from typing import Any

__all__ = ["MOTIONS", "SENSORS", "add_world_options", "world_config"]

SENSORS = ("none", "kinect")  # sim.sensor.SensorPreset
MOTIONS = ("level", "handheld", "robot")  # sim.tour.Motion


def add_world_options(p: argparse.ArgumentParser) -> None:
    """Add --sensor, --motion, --camera-height, --camera-pitch and --camera-roll to ``p``."""
    p.add_argument("--sensor", choices=SENSORS, default="none",
                   help="frames as this sensor records them (default: the renderer's)")  # fmt: skip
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
    from sim.sensor import SensorConfig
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
    return dataclasses.replace(base, tour=tour, sensor=SensorConfig.preset(args.sensor))
