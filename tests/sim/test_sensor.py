"""The sensor model against arithmetic: each effect does what it says and nothing else."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from sim import sensor
from sim.sensor import SensorConfig, SensorState, depth_frame, shadow_holes
from storage.conventions import Intrinsics

INTR = Intrinsics.from_hfov(160, 120, 90.0)  # fx = 80 px
DEPTH_EFFECTS = (
    "range_cut", "depth_noise", "disparity_steps", "edge_holes", "shadow_holes",
    "missing_returns", "misregistration",
)  # fmt: skip
COLOUR_EFFECTS = ("exposure", "white_balance", "vignetting", "colour_noise", "motion_blur", "jpeg")


def only(*effects: str, **params: object) -> SensorConfig:
    return dataclasses.replace(SensorConfig(), **dict.fromkeys(effects, True), **params)


def box_scene(near_m: float = 1.0, far_m: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """A wall at far_m with a box at near_m covering columns 60..99, rows 30..89; a textured
    mid-grey colour image."""
    depth = np.full((120, 160), far_m, np.float32)
    depth[30:90, 60:100] = near_m
    rng = np.random.default_rng(0)
    rgb = np.clip(rng.normal(150, 20, (120, 160, 3)), 0, 255).astype(np.uint8)
    return rgb, depth


def yaw(deg: float) -> np.ndarray:
    """(4, 4) c2w of a camera at the origin turned ``deg`` about its own y (down) axis."""
    a = math.radians(deg)
    c2w = np.eye(4)
    c2w[:3, :3] = [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
    return c2w


def test_default_config_returns_the_frame_and_draws_nothing():
    """test that with no effect on a frame comes back unchanged and the rng is not used."""
    rgb, depth = box_scene()
    rng = np.random.default_rng(5)
    state = SensorState(SensorConfig(), INTR, rng)
    out_rgb, out_depth = state.apply(rgb, depth, yaw(0), yaw(9))
    assert out_rgb is rgb and out_depth is depth
    assert SensorConfig().enabled == ()
    assert rng.random() == np.random.default_rng(5).random()


@pytest.mark.parametrize("effect", DEPTH_EFFECTS + COLOUR_EFFECTS)
def test_each_effect_changes_its_own_image_only(effect):
    """test that a depth effect leaves colour bit-identical and a colour effect leaves depth."""
    rgb, depth = box_scene(0.3 if effect == "range_cut" else 1.1, 3.1)  # not on a disparity step
    rgb[:20, :30] = 5  # a dark patch for missing returns
    cfg = only(effect, misregistration_px=20.0)  # several render pixels
    out_rgb, out_depth = SensorState(cfg, INTR, np.random.default_rng(1)).apply(
        rgb, depth, yaw(0), yaw(9)
    )
    if effect in DEPTH_EFFECTS:
        assert np.array_equal(out_rgb, rgb) and not np.array_equal(out_depth, depth)
    else:
        assert np.array_equal(out_depth, depth) and not np.array_equal(out_rgb, rgb)


def test_range_cut_drops_exactly_what_is_out_of_range():
    """test that depth below 0.4 m or beyond 5 m is dropped and the rest kept exactly."""
    depth = np.tile(np.linspace(0.1, 8.0, 160, dtype=np.float32), (120, 1))
    out = depth_frame(depth, np.zeros((120, 160, 3), np.uint8), INTR, only("range_cut"),
                      np.random.default_rng(0))  # fmt: skip
    inside = (depth >= 0.4) & (depth <= 5.0)
    assert np.array_equal(out[inside], depth[inside]) and np.all(out[~inside] == 0)


def test_depth_noise_grows_as_the_square_of_depth():
    """test that the depth noise has sigma k z^2 at 1 m and at 4 m, unbiased, with no holes."""
    cfg = only("depth_noise")
    rgb = np.zeros((120, 160, 3), np.uint8)
    for z in (1.0, 4.0):
        depth = np.full((120, 160), z, np.float32)
        out = depth_frame(depth, rgb, INTR, cfg, np.random.default_rng(2))
        err = out - z
        assert np.all(out > 0)
        assert abs(err.std() / (cfg.noise_k_per_m * z**2) - 1) < 0.08, (z, err.std())
        assert abs(err.mean()) < 0.1 * err.std() + 1e-4


def test_disparity_steps_quantise_depth_in_eighth_pixels():
    """test that quantised depth takes only values f b / (n / 8), the step growing as z^2."""
    cfg = only("disparity_steps")
    depth = np.tile(np.linspace(0.5, 4.5, 160, dtype=np.float32), (120, 1))
    out = depth_frame(depth, np.zeros((120, 160, 3), np.uint8), INTR, cfg, np.random.default_rng(0))
    fb = cfg.focal_px * cfg.baseline_m
    eighths = fb / out * 8
    assert np.allclose(eighths, np.round(eighths), atol=1e-3)
    assert np.all(np.abs(out - depth) <= depth**2 / fb * cfg.subpixel / 2 + 1e-4)
    for lo, hi in ((1.0, 1.05), (4.0, 4.2)):  # the step between distinct values, z^2 / (8 f b)
        ramp = np.tile(np.linspace(lo, hi, 160, dtype=np.float32), (120, 1))
        steps = np.diff(np.unique(depth_frame(ramp, np.zeros((120, 160, 3), np.uint8), INTR, cfg,
                                              np.random.default_rng(0))))  # fmt: skip
        want = ((lo + hi) / 2) ** 2 / fb * cfg.subpixel
        assert np.allclose(steps, want, rtol=0.06), (steps, want)


def test_edge_holes_lie_on_the_far_side_of_depth_edges():
    """test that edge holes fall on the wall beside the box's outline, never on the box and never
    far from the outline."""
    rgb, depth = box_scene()
    out = depth_frame(depth, rgb, INTR, only("edge_holes"), np.random.default_rng(3))
    lost = (out == 0) & (depth > 0)
    assert lost.sum() > 50
    assert not lost[30:90, 60:100].any()  # the box keeps its depth
    ring = np.zeros_like(lost)
    ring[24:96, 54:106] = True  # within 6 px of the box
    assert not (lost & ~ring).any()
    assert np.array_equal(out[~lost], depth[~lost])


def test_shadow_falls_left_of_a_near_box_as_wide_as_the_baseline_says():
    """test that the projector's shadow is a band left of the box, f b (1/z_near - 1/z_far) wide."""
    _, depth = box_scene(1.0, 3.0)
    shadow = shadow_holes(depth, INTR.fx, 0.075)
    width = INTR.fx * 0.075 * (1 / 1.0 - 1 / 3.0)  # 4 px
    cols = np.flatnonzero(shadow[60])
    assert (
        round(width) - 1 <= len(cols) <= round(width) and cols.max() == 59
    )  # just left of the box
    assert np.array_equal(cols, np.arange(cols.min(), 60))
    assert not shadow[:30].any() and not shadow[90:].any() and not shadow[:, 60:].any()


def test_missing_returns_take_dark_surfaces_and_spare_bright_ones():
    """test that a black region facing the camera loses most returns and a light one none."""
    depth = np.full((120, 160), 2.0, np.float32)
    rgb = np.full((120, 160, 3), 200, np.uint8)
    rgb[:, :80] = 8
    out = depth_frame(depth, rgb, INTR, only("missing_returns"), np.random.default_rng(4))
    assert (out[:, :80] == 0).mean() > 0.7
    assert (out[:, 80:] == 0).mean() == 0


def test_missing_returns_grow_toward_the_far_end_of_the_range():
    """test that returns of a light wall fail more at 4.8 m than at 4.2 m, and none at 3 m."""
    rgb = np.full((120, 160, 3), 200, np.uint8)
    lost = []
    for z in (3.0, 4.2, 4.8):
        out = depth_frame(np.full((120, 160), z, np.float32), rgb, INTR, only("missing_returns"),
                          np.random.default_rng(6))  # fmt: skip
        lost.append((out == 0).mean())
    assert lost[0] == 0 and 0 < lost[1] < lost[2] < 0.6


def test_misregistration_shifts_depth_against_colour():
    """test that the tour's colour-depth offset moves the depth image by that many pixels."""
    rgb, depth = box_scene()
    state = SensorState(only("misregistration", misregistration_px=20.0), INTR,
                        np.random.default_rng(7))  # fmt: skip
    dx, dy = (round(v) for v in state.offset_px)
    assert (dx, dy) != (0, 0)
    _, out = state.apply(rgb, depth)
    cols = np.flatnonzero(out[60] == 1.0)
    rows = np.flatnonzero(out[:, 80] == 1.0)
    assert (cols.min(), rows.min()) == (60 + dx, 30 + dy)


def test_vignetting_darkens_the_corners_to_the_configured_fraction():
    """test that a flat grey image keeps its centre and has corners at 75 % linear light."""
    rgb = np.full((120, 160, 3), 180, np.uint8)
    out = sensor.colour_frame(rgb, only("vignetting"), np.random.default_rng(0))
    lin = (out.astype(float) / 255) ** 2.2
    centre = (180 / 255) ** 2.2
    assert abs(lin[60, 80, 0] / centre - 1) < 0.02
    assert abs(lin[0, 0, 0] / centre - 0.75) < 0.02 and abs(lin[-1, -1, 1] / centre - 0.75) < 0.02


def test_auto_exposure_brings_dark_frames_up_with_a_lag():
    """test that exposure meters the first frame to the target and follows a sudden change of
    light only part of the way in one frame."""
    cfg = only("exposure", exposure_drift=0.0)
    state = SensorState(cfg, INTR, np.random.default_rng(0))
    depth = np.full((120, 160), 2.0, np.float32)
    dark = np.full((120, 160, 3), 70, np.uint8)
    out, _ = state.apply(dark, depth)
    assert abs(((out[0, 0, 0] / 255) ** 2.2) / cfg.exposure_target - 1) < 0.03
    bright = np.full((120, 160, 3), 150, np.uint8)
    out2, _ = state.apply(bright, depth)
    lin2 = (out2[0, 0, 0] / 255) ** 2.2
    assert lin2 > 1.5 * cfg.exposure_target  # not yet caught up
    for _ in range(30):
        out3, _ = state.apply(bright, depth)
    assert abs(((out3[0, 0, 0] / 255) ** 2.2) / cfg.exposure_target - 1) < 0.03


def test_colour_noise_is_unbiased_and_stronger_on_brighter_pixels():
    """test that shot and read noise keep the mean linear light and grow with the signal."""
    rgb = np.full((120, 160, 3), 60, np.uint8)
    rgb[:, 80:] = 200
    out = sensor.colour_frame(rgb, only("colour_noise"), np.random.default_rng(0)).astype(float)
    dark, light = out[:, :80], out[:, 80:]
    for part, v in ((dark, 60), (light, 200)):
        assert abs(((part / 255) ** 2.2).mean() / (v / 255) ** 2.2 - 1) < 0.01
    lin_dark, lin_light = (dark / 255) ** 2.2, (light / 255) ** 2.2
    assert 0 < lin_dark.std() < lin_light.std() < 0.03


def test_motion_blur_smears_along_the_turn_only_while_turning():
    """test that a camera turning between poses blurs a vertical edge sideways by about the
    motion during the exposure, and a still camera leaves the image as it was."""
    rgb = np.zeros((120, 160, 3), np.uint8)
    rgb[:, 80:] = 255
    depth = np.full((120, 160), 3.0, np.float32)
    cfg = only("motion_blur", exposure_s=0.1)  # the whole inter-frame motion
    still, _ = SensorState(cfg, INTR, np.random.default_rng(0)).apply(rgb, depth, yaw(0), yaw(0))
    assert np.array_equal(still, rgb)
    turned, _ = SensorState(cfg, INTR, np.random.default_rng(0)).apply(rgb, depth, yaw(0), yaw(5))
    row = turned[60, :, 0].astype(int)
    ramp = np.flatnonzero((row > 10) & (row < 245))
    expect = INTR.fx * math.tan(math.radians(5))  # 7 px
    assert expect - 2 <= len(ramp) <= expect + 2
    assert np.array_equal(turned[30, :, 0], turned[90, :, 0])  # nothing vertical


def test_jpeg_and_white_balance_change_colour_as_configured():
    """test that JPEG adds 8x8 block steps and white balance scales red and blue, not green."""
    rng = np.random.default_rng(0)
    rgb = np.clip(rng.normal(128, 30, (120, 160, 3)), 0, 255).astype(np.uint8)
    out = sensor.colour_frame(rgb, only("jpeg", jpeg_quality=30), rng).astype(float)
    d = np.abs(np.diff(out.mean(axis=2), axis=1))
    assert d[:, 7::8].mean() > 1.1 * np.delete(d, np.s_[7::8], axis=1).mean()
    flat = np.full((120, 160, 3), 128, np.uint8)
    wb = sensor.colour_frame(flat, only("white_balance"), rng, wb=(1.2, 1.0, 0.8)).astype(float)
    lin = (wb[0, 0] / 255) ** 2.2 / (128 / 255) ** 2.2
    assert np.allclose(lin, [1.2, 1.0, 0.8], atol=0.03)


def test_kinect_preset_turns_everything_on_and_bad_values_are_refused():
    """test that the kinect preset enables every effect and impossible parameters raise."""
    kinect = SensorConfig.preset("kinect")
    assert set(kinect.enabled) == set(DEPTH_EFFECTS + COLOUR_EFFECTS)
    assert SensorConfig.preset("none") == SensorConfig()
    with pytest.raises(ValueError, match="max_range_m"):
        SensorConfig(min_range_m=3.0, max_range_m=2.0)
    with pytest.raises(ValueError, match="jpeg_quality"):
        SensorConfig(jpeg_quality=101)
    with pytest.raises(ValueError):
        SensorConfig.preset("lidar")
