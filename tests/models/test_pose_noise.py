"""The pose noise models have the stated statistics."""

from __future__ import annotations

import math

import numpy as np
import pytest

from models.pose_noise import DRIFT_SIGMA, INDEPENDENT_SIGMA, PoseNoise


def _walk(n: int, seed: int = 0) -> list[np.ndarray]:
    """Camera poses along a wandering ground path: 0.1 m steps, turns of up to 9 degrees."""
    rng = np.random.default_rng(seed)
    poses, heading, pos = [], 0.0, np.zeros(3)
    pos[2] = 1.5
    for _ in range(n):
        heading += math.radians(rng.choice([-9.0, 0.0, 9.0]))
        pos = pos + 0.1 * np.array([math.cos(heading), math.sin(heading), 0.0])
        c2w = np.eye(4)
        c, s = math.cos(heading), math.sin(heading)
        c2w[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
        c2w[:3, 3] = pos
        poses.append(c2w)
    return poses


def _heading(c2w: np.ndarray) -> float:
    return math.atan2(c2w[1, 0], c2w[0, 0])


@pytest.mark.parametrize("k", [0.5, 1.0])
def test_independent_noise_statistics(k: float) -> None:
    truth = _walk(20000)
    noisy = list(map(PoseNoise.parse(f"independent:{k}").stream(seed=1), truth))
    err = np.array([n[:3, 3] - t[:3, 3] for n, t in zip(noisy, truth, strict=True)])
    assert np.abs(err[:, :2].mean(0)).max() < 0.002
    np.testing.assert_allclose(err[:, :2].std(0), k * INDEPENDENT_SIGMA["xy_m"], rtol=0.05)
    assert np.abs(err[:, 2]).max() == 0  # the height is kept
    dyaw = np.array([(_heading(n) - _heading(t) + math.pi) % (2 * math.pi) - math.pi
                     for n, t in zip(noisy, truth, strict=True)])  # fmt: skip
    assert math.degrees(dyaw.std()) == pytest.approx(k * INDEPENDENT_SIGMA["yaw_deg"], rel=0.05)
    r = noisy[123][:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    # errors do not add up along the tour
    assert err[-5000:, :2].std() == pytest.approx(err[:5000, :2].std(), rel=0.1)


def test_drift_grows_along_the_tour_and_starts_exact() -> None:
    truth = _walk(400, seed=3)
    errs = []
    for seed in range(60):
        noisy = list(map(PoseNoise.parse("drift").stream(seed=seed), truth))
        np.testing.assert_array_equal(noisy[0], truth[0])
        errs.append([np.linalg.norm(noisy[i][:2, 3] - truth[i][:2, 3]) for i in (1, 40, 400 - 1)])
    e = np.array(errs)  # (runs, 3)
    first_step_sigma = DRIFT_SIGMA["xy_m"] + DRIFT_SIGMA["xy_frac"] * 0.1
    rms1 = math.sqrt((e[:, 0] ** 2).mean() / 2)  # per ground axis
    assert rms1 == pytest.approx(first_step_sigma, rel=0.25)
    assert e[:, 1].mean() > 4 * e[:, 0].mean() and e[:, 2].mean() > 2 * e[:, 1].mean()


def test_parse_and_no_noise() -> None:
    assert str(PoseNoise.parse("independent:0.5")) == "independent:0.5"
    assert str(PoseNoise.parse("drift")) == "drift:1" and str(PoseNoise.parse("none")) == "none"
    p = _walk(3)[2]
    assert np.array_equal(PoseNoise.parse("none").stream()(p), p)
    for bad in ("independent", "gauss:1", "independent:x", "drift:-1"):
        with pytest.raises(ValueError, match="pose noise"):
            PoseNoise.parse(bad)
