"""Pose noise of real recordings, for the robustness study (the paper's Sim2Real section).

Two models, applied to a tour's camera-to-world poses in frame order (z-up world):

- ``independent:K``: each frame's pose is off by its own error, as the LoCoBot actuation noise
  model: Gaussian on the two ground-plane axes (sigma ``K * 0.025`` m each) and on the heading
  (sigma ``K * 1.5`` degrees, a turn about the vertical through the camera); errors do not add up.
- ``drift[:K]``: visual odometry: each step's motion (the pose change since the previous frame)
  is perturbed (sigma ``K * (0.005 m + 2% of the step)`` per ground axis, ``K * 0.25`` degrees of
  heading) and the perturbed steps are integrated, so the error grows along the tour.

`PoseNoise.parse("independent:0.5")`; `noiser = noise.stream(seed)` then ``noiser(c2w)`` for
each frame in order.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["DRIFT_SIGMA", "INDEPENDENT_SIGMA", "PoseNoise"]

INDEPENDENT_SIGMA = {"xy_m": 0.025, "yaw_deg": 1.5}
DRIFT_SIGMA = {"xy_m": 0.005, "xy_frac": 0.02, "yaw_deg": 0.25}


def _yaw(theta: float) -> np.ndarray:
    c, s = math.cos(theta), math.sin(theta)
    r = np.eye(4)
    r[:2, :2] = [[c, -s], [s, c]]
    return r


@dataclass(frozen=True)
class PoseNoise:
    kind: str = "none"  # none | independent | drift
    scale: float = 1.0

    @classmethod
    def parse(cls, text: str) -> PoseNoise:
        """``none``, ``independent:K`` or ``drift[:K]``; ValueError naming the problem."""
        kind, _, k = text.strip().lower().partition(":")
        if kind not in ("none", "independent", "drift"):
            raise ValueError(f"pose noise {text!r}: expected none, independent:K or drift[:K]")
        if kind == "independent" and not k:
            raise ValueError(f"pose noise {text!r}: independent needs a multiplier, e.g. :1")
        try:
            scale = float(k) if k else 1.0
        except ValueError:
            raise ValueError(f"pose noise {text!r}: {k!r} is not a number") from None
        if not 0 <= scale <= 10:
            raise ValueError(f"pose noise {text!r}: the multiplier must be in [0, 10]")
        return cls(kind, scale)

    def __str__(self) -> str:
        return "none" if self.kind == "none" else f"{self.kind}:{self.scale:g}"

    def stream(self, seed: int = 0) -> Callable[[np.ndarray], np.ndarray]:
        """A function taking each frame's (4, 4) camera-to-world in order, giving the noisy
        one (float64)."""
        rng = np.random.default_rng(seed)
        k = self.scale
        if self.kind == "none" or k == 0:
            return lambda c2w: np.asarray(c2w, np.float64).copy()
        if self.kind == "independent":
            sxy, syaw = (
                k * INDEPENDENT_SIGMA["xy_m"],
                k * math.radians(INDEPENDENT_SIGMA["yaw_deg"]),
            )

            def independent(c2w: np.ndarray) -> np.ndarray:
                c2w = np.asarray(c2w, np.float64)
                dx, dy = rng.normal(0.0, sxy, 2)
                out = _yaw(rng.normal(0.0, syaw)) @ c2w  # turn about the world z axis ...
                out[:3, 3] = c2w[:3, 3]  # ... through the camera centre
                out[:2, 3] += (dx, dy)
                return out

            return independent
        prev_true: list[np.ndarray] = []
        prev_noisy: list[np.ndarray] = []

        def drift(c2w: np.ndarray) -> np.ndarray:
            c2w = np.asarray(c2w, np.float64)
            if not prev_true:
                prev_true.append(c2w)
                prev_noisy.append(c2w.copy())
                return c2w.copy()
            step = np.linalg.inv(prev_true[0]) @ c2w  # the motion in the previous camera frame
            # the step's world-frame translation and heading change, perturbed
            t_world = c2w[:3, 3] - prev_true[0][:3, 3]
            length = float(np.linalg.norm(t_world[:2]))
            sxy = k * (DRIFT_SIGMA["xy_m"] + DRIFT_SIGMA["xy_frac"] * length)
            dyaw = rng.normal(0.0, k * math.radians(DRIFT_SIGMA["yaw_deg"]))
            noisy = prev_noisy[0] @ step
            # rotate the accumulated frame about the previous noisy camera centre, then shift
            centre = prev_noisy[0][:3, 3]
            rot = _yaw(dyaw)
            noisy[:3, :3] = rot[:3, :3] @ noisy[:3, :3]
            noisy[:3, 3] = centre + rot[:3, :3] @ (noisy[:3, 3] - centre)
            noisy[:2, 3] += rng.normal(0.0, sxy, 2)
            prev_true[0], prev_noisy[0] = c2w, noisy
            return noisy.copy()

        return drift
