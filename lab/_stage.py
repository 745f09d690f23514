"""What the training stages share: a resumable budget in minutes or in steps (`_Stage`,
`Budget`), checkpoints that grow into larger modules (`_grow_into`), the stream of loaded houses
(`_houses`), the autocast they train under, and the window sizes.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from lab.data import HouseData, load_house, tour_files
from models.pipeline import native_bf16

SAVE_EVERY_S = 180.0
SHORT_LEN = 20
CROP = 250
# the qa stage's second phase: (steps, crop cells) windows closer to whole tours
QA_LONG_WINDOWS = ((100, 320), (200, 400), (400, 512))
# the memories' height gate (`PipelineConfig.height_gate_m`), written into pipeline.json
HEIGHT_GATE_M = 0.05


@dataclass(frozen=True)
class Budget:
    """How long a stage trains: wall-clock ``minutes`` (what it learns depends on the machine:
    a step costs three times as long in fp32 on AVX2 as in AMX bf16) or optimiser ``steps``
    (the same on every machine). Exactly one is set."""

    minutes: float | None = None
    steps: int | None = None

    def __post_init__(self) -> None:
        if (self.minutes is None) == (self.steps is None):
            raise ValueError("a budget is minutes or steps, exactly one of them")
        if self.minutes is not None and not self.minutes > 0:
            raise ValueError(f"a budget's minutes must be positive, not {self.minutes}")
        if self.steps is not None and (isinstance(self.steps, bool) or self.steps < 1):
            raise ValueError(f"a budget's steps must be at least 1, not {self.steps}")

    @staticmethod
    def of(value: float | Budget) -> Budget:
        """``value`` as a budget: a number is minutes."""
        return value if isinstance(value, Budget) else Budget(minutes=float(value))

    def __str__(self) -> str:
        return f"{self.steps} steps" if self.steps is not None else f"{self.minutes:g} min"


class _Stage:
    """Budget (`Budget`), resumable state and a log for one stage."""

    def __init__(
        self, name: str, out: Path, budget: float | Budget, say: Callable[[str], None]
    ) -> None:
        self.name, self.out, self.say = name, out, say
        self.state_path = out / ".train" / f"{name}.pt"
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        self.budget = Budget.of(budget)
        self.budget_s = math.inf if self.budget.minutes is None else self.budget.minutes * 60.0
        self.prev_s = 0.0
        self.step = 0
        self.t0 = time.perf_counter()
        self.last_save = self.t0

    @property
    def elapsed_s(self) -> float:
        return self.prev_s + time.perf_counter() - self.t0

    def done(self) -> bool:
        if self.budget.steps is not None:
            return self.step >= self.budget.steps
        return self.elapsed_s >= self.budget_s

    @property
    def fraction(self) -> float:
        """How much of the budget is spent, in [0, 1] (schedules decay over it)."""
        if self.budget.steps is not None:
            return min(self.step / self.budget.steps, 1.0)
        return min(self.elapsed_s / self.budget_s, 1.0)

    def past(self, minutes: float, of_minutes: float) -> bool:
        """Whether a phase that starts at minute ``minutes`` of a stage's default
        ``of_minutes`` has begun: at that minute of a minutes budget, at that share of a steps
        budget."""
        if self.budget.steps is not None:
            return self.step >= self.budget.steps * minutes / of_minutes
        return self.elapsed_s >= minutes * 60.0

    def uncount(self, seconds: float) -> None:
        """Leave ``seconds`` (spent building memories, not training) out of the budget."""
        self.prev_s -= seconds

    def resume(self, modules: dict[str, torch.nn.Module | torch.optim.Optimizer]) -> None:
        if not self.state_path.exists():
            return
        st = torch.load(self.state_path, weights_only=True, map_location="cpu")  # any device's
        for k, m in modules.items():
            if isinstance(m, torch.optim.Optimizer):
                fresh = m.state_dict()
                try:
                    m.load_state_dict(st[k])
                    ok = all(v.shape == p.shape for g in m.param_groups for p in g["params"]
                             for v in m.state.get(p, {}).values() if v.dim())  # fmt: skip
                except ValueError:
                    ok = False
                if not ok:  # its model gained parameters or grew: the moments start afresh
                    m.load_state_dict(fresh)
                    self.say(f"{self.name}: {k} starts afresh (its parameters changed)")
                continue
            res = m.load_state_dict(_grow_into(m, st[k], k, self.say), strict=False)
            if res.unexpected_keys:
                raise RuntimeError(f"{self.state_path}: {k} has no parameters "
                                   f"{res.unexpected_keys}")  # fmt: skip
            if res.missing_keys:  # added since the state was saved (e.g. a zero-init branch)
                self.say(f"{self.name}: {k} keeps its initial {res.missing_keys}")
        self.step, self.prev_s = int(st["step"]), float(st["elapsed_s"])
        self.say(f"{self.name}: resumed at step {self.step} ({self.prev_s / 60:.1f} min done)")

    def tick(self, modules: dict, losses: dict[str, list[float]], every: int) -> bool:
        """Count a step, log the recent mean losses every ``every`` steps, save the state when
        due; True when the budget is spent."""
        self.step += 1
        if self.step % every == 0:
            recent = " ".join(f"{n} {np.mean(v[-every:]):.3f}" for n, v in losses.items() if v)
            spent = (f"{self.step}/{self.budget.steps} steps, {self.elapsed_s / 60:.1f} min"
                     if self.budget.steps is not None
                     else f"{self.elapsed_s / 60:.1f}/{self.budget_s / 60:.1f} min")  # fmt: skip
            self.say(f"{self.name} step {self.step} {recent} {spent}")
        self.maybe_save(modules)
        return self.done()

    def maybe_save(self, modules: dict, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last_save < SAVE_EVERY_S:
            return
        self.last_save = now
        st = {k: m.state_dict() for k, m in modules.items()}
        st["step"], st["elapsed_s"] = self.step, self.elapsed_s
        tmp = self.state_path.with_suffix(".tmp")
        torch.save(st, tmp)
        tmp.replace(self.state_path)


def _grow_into(
    module: torch.nn.Module, saved: dict[str, torch.Tensor], name: str, say: Callable[[str], None]
) -> dict[str, torch.Tensor]:
    """``saved`` with each tensor that is smaller than the module's along one dimension (a layer
    that gained input channels, appended last) padded to the module's size with zeros: the
    grown module starts as the saved one computed, and its new inputs start unused."""
    own = module.state_dict()
    out = dict(saved)
    for key, t in saved.items():
        cur = own.get(key)
        if cur is None or cur.shape == t.shape:
            continue
        diff = [d for d in range(t.dim()) if t.shape[d] != cur.shape[d]]
        if t.dim() != cur.dim() or len(diff) != 1 or t.shape[diff[0]] > cur.shape[diff[0]]:
            raise RuntimeError(f"{name}.{key}: saved {tuple(t.shape)}, now {tuple(cur.shape)}")
        grown = torch.zeros_like(cur)
        grown.narrow(diff[0], 0, t.shape[diff[0]]).copy_(t)
        out[key] = grown
        say(f"{name}.{key} grew from {tuple(t.shape)} to {tuple(cur.shape)} (new part zero)")
    return out


HOUSE_CACHE_BYTES = 6 << 30  # loaded houses kept for the next pass (`_houses`)


def _houses(
    folder: Path,
    rng: np.random.Generator,
    every: int,
    observed: bool,
    pose_noise: str = "none",
    cache_bytes: int = HOUSE_CACHE_BYTES,
):
    """Endless shuffled stream of loaded houses, the next one loading in a thread; the folder is
    listed again after each pass, so tours written meanwhile join in. Houses are kept in memory
    while they fit in ``cache_bytes`` (the arrays' sizes), so that later passes do not decode
    the tours again beside the training, on its cores (the encoder stage's 500-frame houses:
    219 MiB and 6-7 s to load each on a 2-core Xeon, against ~35 s for its 30 steps there; all
    12 fit). ``pose_noise``: the models see noisy poses (a new draw each time a house comes
    round)."""
    pool = ThreadPoolExecutor(1)
    order: list[Path] = []
    kept: dict[Path, HouseData] = {}
    kept_bytes = 0

    def nxt() -> Path:
        if not order:
            files = tour_files(folder)
            order.extend(files[i] for i in rng.permutation(len(files)))
        return order.pop()

    def fetch(path: Path):
        if path in kept:
            done: Future = Future()
            done.set_result(kept[path])
            return done
        return pool.submit(load_house, path, every, None, observed)

    fut = fetch(nxt())
    while True:
        house = fut.result()
        size = _house_bytes(house)
        if house.path not in kept and kept_bytes + size <= cache_bytes:
            kept[house.path] = house
            kept_bytes += size
        fut = fetch(nxt())
        if pose_noise != "none":
            house.with_pose_noise(pose_noise, int(rng.integers(1 << 31)))
        yield house


def _house_bytes(house: HouseData) -> int:
    return sum(a.nbytes for a in (house.rgb, house.depth_mm, house.labels, house.c2w)) + sum(
        o.nbytes for o in house.observed
    )


def _autocast(device: torch.device | None = None) -> torch.autocast:
    """bf16 where the CPU computes it natively (the shipped runs: AMX); fp32 elsewhere, where
    emulated bf16 is several times slower (`models.pipeline.native_bf16`). On a CUDA
    ``device``: bf16 (its tensor cores; no loss scaling needed, unlike fp16)."""
    if device is not None and device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=native_bf16())
