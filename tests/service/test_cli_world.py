"""The world options of ``emqa sim tour`` / ``sim dataset`` / ``eval``: sensor and camera."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from service.cli import main
from service.cli._world import MOTIONS, SENSORS
from sim.sensor import SensorPreset
from sim.tour import CameraConfig, Motion


def test_the_options_choices_are_the_enums():
    """test that the CLI's spelled-out choices are exactly the sensor presets and motions."""
    assert tuple(p.value for p in SensorPreset) == SENSORS
    assert tuple(m.value for m in Motion) == MOTIONS


def test_sim_tour_writes_a_robot_tour_through_the_kinect_sensor(tmp_path: Path):
    """test that --motion robot --camera-height 0.6 --sensor kinect give a tour whose camera
    rides at 0.6 m, level, with sensed depth, and say so in the tour's metadata."""
    from storage.tourfile import read_frames

    out = tmp_path / "t.mcap"
    argv = ["sim", "tour", "--seed", "3", "--out", str(out), "--width", "64", "--height", "48",
            "--max-frames", "3", "--motion", "robot", "--camera-height", "0.6",
            "--sensor", "kinect"]  # fmt: skip
    assert main(argv) == 0
    frames = list(read_frames(out))
    assert len(frames) == 3
    for f in frames:
        assert abs(f.c2w[2, 3] - 0.6) < 1e-9 and abs(f.c2w[2, 0]) < 1e-9  # height, no roll
        valid = f.depth_m[f.depth_m > 0]
        assert valid.size == 0 or (valid.min() >= 0.4 and valid.max() <= 5.0)
    with open(out, "rb") as fh:
        meta = [dict(m.metadata) for m in make_reader(fh).iter_metadata() if m.name == "emqa.tour"]
    assert any("range_cut" in m.get("sensor", "") for m in meta)
    assert any("height_m=(0.6, 0.6)" in m.get("camera", "") for m in meta)


def test_bad_camera_options_exit_2_naming_the_option(tmp_path: Path, capsys):
    """test that a malformed or impossible camera range stops sim tour, sim dataset and eval
    with exit code 2 and a sentence naming it, before anything is written."""
    out = tmp_path / "t.mcap"
    cases = [
        (["sim", "tour", "--seed", "1", "--out", str(out), "--camera-height", "tall"],
         "--camera-height"),
        (["sim", "dataset", "--houses", "1", "--out", str(tmp_path / "d"),
          "--camera-height", "1.7,1.2"], "height_m"),
        (["eval", "--houses", "1", "--camera-roll", "1,2,3"], "--camera-roll"),
        (["eval", "--houses", "1", "--motion", "robot", "--camera-pitch", "0,120"], "pitch_deg"),
        (["eval", "--houses", "1", "--sensor", "kinect", "--sensor-without", "blur"],
         "motion_blur"),
        (["eval", "--houses", "1", "--sensor-without", "jpeg"], "needs a --sensor"),
        (["eval", "--houses", "1", "--ambient-occlusion", "2"], "ambient_occlusion"),
    ]  # fmt: skip
    for argv, named in cases:
        assert main(argv) == 2, argv
        assert named in capsys.readouterr().err
    assert not out.exists() and not (tmp_path / "d").exists()


def test_eval_keeps_tours_of_another_camera_apart_in_its_cache(tmp_path: Path):
    """test that tour_files reuses the default world's cached tour under its old name and writes
    another camera's tour under a name of its own."""
    from lab.evaluate import tour_files
    from sim.world import WorldConfig

    default = tmp_path / "test-01000-2.mcap"
    default.write_bytes(b"cached")
    assert tour_files("test", 1, 1000, tmp_path, 2) == [default]
    low = WorldConfig(width=64, height=48)
    low = dataclasses.replace(low, tour=dataclasses.replace(
        low.tour, camera=CameraConfig(height_m=(0.5, 0.5))))  # fmt: skip
    (other,) = tour_files("test", 1, 1000, tmp_path, 2, world=low)
    assert other != default and other.name.startswith("test-01000-2-") and other.is_file()
    assert default.read_bytes() == b"cached"
    from storage.tourfile import read_frames

    assert np.allclose([f.c2w[2, 3] for f in read_frames(other)], 0.5)


def test_world_options_build_the_world_config():
    """test that the options turn into the sensor (less the effects left out), the camera and
    the light of the world config, and that no option gives the default world."""
    from service.cli import _parser
    from service.cli._world import world_config
    from sim.render import LightConfig
    from sim.sensor import SensorConfig
    from sim.world import WorldConfig

    plain = _parser().parse_args(["eval", "--houses", "1"])
    assert world_config(plain) == WorldConfig()
    args = _parser().parse_args(["eval", "--houses", "1", "--sensor", "kinect",
                                 "--sensor-without", "motion_blur,jpeg", "--motion", "handheld",
                                 "--camera-roll=-5,5", "--lamps", "2",
                                 "--ambient-occlusion", "0.5"])  # fmt: skip
    cfg = world_config(args)
    kinect = SensorConfig.preset("kinect")
    assert cfg.sensor == dataclasses.replace(kinect, motion_blur=False, jpeg=False)
    assert cfg.tour.camera == dataclasses.replace(CameraConfig.preset("handheld"),
                                                  roll_deg=(-5.0, 5.0))  # fmt: skip
    assert cfg.light == LightConfig(lamps_per_room=2, ambient_occlusion=0.5)
