"""``emqa train --recipe RECIPE.json``: from nothing to a weights folder, in one command.

A recipe is the whole way to a shipped model, written down once: the tours it trains on
(generated here, by `sim.world.write_tour`), every training stage with its options, and the
calibration on val houses. Running it again resumes: tours already written are kept, stages
already recorded in ``train_log.json`` are skipped (`lab.train.train`), and a calibration
already recorded is not repeated. ``train_log.json`` keeps the recipe itself and its sha256, so
a weights folder says exactly which recipe made it.

The form (every key but ``data`` and ``stages`` optional; ``note`` is free text on the
choices; ``world`` holds `sim.world.WorldConfig` fields, nested configs as objects; every train
block's ``world.categories`` sets the models' classes)::

    {
      "name": "emqa-30",
      "world": {"categories": "all", "clutter": true},          # shared by every data entry
      "data": [
        {"split": "train", "houses": 24, "seed_base": 0, "max_frames": 1500,
         "world": {"model_variety": 0.3}},          # merged into the shared one, key by key
        {"split": "val", "houses": 1, "seed_base": 500, "max_frames": 1500}
      ],
      "stages": [
        {"stage": "encoder", "minutes": 60, "recolour": 0.5, "height": true},
        {"stage": "memory", "minutes": 47}, {"stage": "qa", "minutes": 80},
        {"stage": "egobuffer", "minutes": 15}
      ],                  # a stage's budget: "minutes" (wall clock) or "steps" (any machine)
      "pose_noise": "none", "feat_upsample": 4,
      "calibrate": {"split": "val", "houses": 12, "seed_base": 500, "max_frames": 800}
    }

Tours go to ``WORK/data/{train,val}/`` (the layout `emqa train --data` reads), calibration
tours to ``WORK/calibrate/``.
"""

from __future__ import annotations

import dataclasses
import enum
import hashlib
import json
import logging
import os
import typing
from collections.abc import Callable
from pathlib import Path
from typing import Any

from lab._stage import Budget

__all__ = ["Recipe", "RecipeError", "load_recipe", "run_recipe"]

log = logging.getLogger(__name__)

_SPLITS = ("train", "val", "test")
_STAGE_OPTIONS = {
    "encoder": {"minutes", "recolour", "height", "lr", "init"},
    "memory": {"minutes"},
    "context": {"minutes"},
    "height": {"minutes"},
    "qa": {"minutes"},
    "egobuffer": {"minutes"},
}


class RecipeError(ValueError):
    """A recipe that cannot be run as written; the message names the key and the value."""


@dataclasses.dataclass(frozen=True)
class DataSpec:
    """One block of generated houses: seeds ``seed_base`` .. ``seed_base + houses - 1``."""

    split: str
    houses: int
    seed_base: int = 0
    max_frames: int | None = None
    world: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class StageSpec:
    stage: str
    budget: Budget  # minutes (machine-dependent) or steps
    options: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class CalibrateSpec:
    split: str = "val"
    houses: int = 12
    seed_base: int = 500
    max_frames: int | None = 800
    world: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Recipe:
    name: str
    data: tuple[DataSpec, ...]
    stages: tuple[StageSpec, ...]
    calibrate: CalibrateSpec | None
    pose_noise: str = "none"
    feat_upsample: int | None = None
    text: str = ""  # the recipe file as read, for the training log

    @property
    def num_classes(self) -> int:
        """The models' classes (void included): every category the train tours label."""
        from storage.conventions import NUM_CLASSES, PAPER_NUM_CLASSES, CategorySet

        sets = {world_config(d.world).categories for d in self.data if d.split == "train"}
        if len(sets) != 1:
            raise RecipeError(f"recipe.data's train blocks label different categories: {sets}")
        return NUM_CLASSES if sets.pop() is CategorySet.ALL else PAPER_NUM_CLASSES

    @property
    def sha256(self) -> str:
        return hashlib.sha256(self.text.encode()).hexdigest()


def _keys(where: str, d: Any, allowed: set[str], required: set[str] = frozenset()) -> dict:
    if not isinstance(d, dict):
        raise RecipeError(f"{where} must be an object, not {type(d).__name__}")
    unknown = sorted(set(d) - allowed)
    if unknown:
        raise RecipeError(f"{where}: unknown keys {unknown}; known: {sorted(allowed)}")
    missing = sorted(required - set(d))
    if missing:
        raise RecipeError(f"{where}: missing keys {missing}")
    return d


def _split(where: str, s: Any) -> str:
    if s not in _SPLITS:
        raise RecipeError(f"{where}.split must be one of {list(_SPLITS)}, not {s!r}")
    return s


def _count(where: str, n: Any, minimum: int = 1) -> int:
    if not isinstance(n, int) or isinstance(n, bool) or n < minimum:
        raise RecipeError(f"{where} must be an integer >= {minimum}, not {n!r}")
    return n


def load_recipe(path: str | Path) -> Recipe:
    """Read and check a recipe file; `RecipeError` names what is wrong, before anything runs."""
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as e:
        raise RecipeError(f"recipe {path}: {e.strerror}") from None
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as e:
        raise RecipeError(f"recipe {path}: not JSON ({e})") from None
    top = _keys("recipe", raw, {"name", "note", "world", "data", "stages", "pose_noise",
                                "feat_upsample", "calibrate"}, {"data", "stages"})  # fmt: skip
    shared_world = _keys("recipe.world", top.get("world", {}), _world_fields())
    data = []
    for i, d in enumerate(top["data"]):
        where = f"recipe.data[{i}]"
        d = _keys(where, d, {"split", "houses", "seed_base", "max_frames", "world"},
                  {"split", "houses"})  # fmt: skip
        world = _merge(shared_world, _keys(f"{where}.world", d.get("world", {}), _world_fields()))
        mf = d.get("max_frames")
        mf = None if mf is None else _count(f"{where}.max_frames", mf)
        houses = _count(f"{where}.houses", d["houses"])
        seed_base = _count(f"{where}.seed_base", d.get("seed_base", 0), 0)
        spec = DataSpec(_split(where, d["split"]), houses, seed_base, mf, world)
        world_config(spec.world, where)  # checked now, not after hours of training
        data.append(spec)
    if not any(d.split == "train" for d in data):
        raise RecipeError("recipe.data has no train block: the stages train on DATA/train")
    if len({world_config(d.world).categories for d in data}) != 1:
        raise RecipeError("recipe.data's blocks label different categories (world.categories):"
                          " the models learn one set")  # fmt: skip
    stages = []
    for i, s in enumerate(top["stages"]):
        where = f"recipe.stages[{i}]"
        if not isinstance(s, dict) or s.get("stage") not in _STAGE_OPTIONS:
            raise RecipeError(f"{where}.stage must be one of {sorted(_STAGE_OPTIONS)}, "
                              f"not {s.get('stage') if isinstance(s, dict) else s!r}")  # fmt: skip
        s = _keys(where, s, {"stage", "steps"} | _STAGE_OPTIONS[s["stage"]], {"stage"})
        if ("minutes" in s) == ("steps" in s):
            raise RecipeError(f"{where} needs a budget: minutes or steps, exactly one")
        if "minutes" in s:
            minutes = s["minutes"]
            if not isinstance(minutes, int | float) or isinstance(minutes, bool) or minutes <= 0:
                raise RecipeError(f"{where}.minutes must be a positive number, not {minutes!r}")
            budget = Budget(minutes=float(minutes))
        else:
            steps = s["steps"]
            if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
                raise RecipeError(f"{where}.steps must be a whole number of at least 1, "
                                  f"not {steps!r}")  # fmt: skip
            budget = Budget(steps=steps)
        opts = {k: v for k, v in s.items() if k not in ("stage", "minutes", "steps")}
        stages.append(StageSpec(s["stage"], budget, opts))
    cal = None
    if "calibrate" in top:
        c = _keys("recipe.calibrate", top["calibrate"],
                  {"split", "houses", "seed_base", "max_frames", "world"})  # fmt: skip
        world = _merge(shared_world, _keys("recipe.calibrate.world", c.get("world", {}),
                                           _world_fields()))  # fmt: skip
        cal = CalibrateSpec(_split("recipe.calibrate", c.get("split", "val")),
                            _count("recipe.calibrate.houses", c.get("houses", 12)),
                            _count("recipe.calibrate.seed_base", c.get("seed_base", 500), 0),
                            c.get("max_frames", 800), world)  # fmt: skip
        if cal.split == "test":
            raise RecipeError("recipe.calibrate.split is test: calibrate on val houses; test "
                              "houses only report")  # fmt: skip
        world_config(cal.world, "recipe.calibrate")
    fu = top.get("feat_upsample")
    if fu not in (None, 1, 2, 4):
        raise RecipeError(f"recipe.feat_upsample must be 1, 2 or 4, not {fu!r}")
    return Recipe(str(top.get("name", path.stem)), tuple(data), tuple(stages), cal,
                  str(top.get("pose_noise", "none")), fu, text)  # fmt: skip


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` merged into ``base``, nested objects key by key."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _world_fields() -> set[str]:
    from sim.world import WorldConfig

    return {f.name for f in dataclasses.fields(WorldConfig)}


def _build(cls: type, d: dict[str, Any], where: str) -> Any:
    """A (possibly nested) frozen dataclass from a JSON object; unknown keys are an error."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise RecipeError(f"{where}: {cls.__name__} has no fields {unknown}")
    kwargs = {}
    for k, v in d.items():
        t = hints[k]
        if dataclasses.is_dataclass(t) and isinstance(v, dict):
            kwargs[k] = _build(t, v, f"{where}.{k}")
        elif isinstance(t, type) and issubclass(t, enum.Enum):
            try:
                kwargs[k] = t(v)
            except ValueError:
                raise RecipeError(f"{where}.{k} must be one of {[m.value for m in t]}, "
                                  f"not {v!r}") from None  # fmt: skip
        else:
            kwargs[k] = tuple(v) if isinstance(v, list) else v
    try:
        return cls(**kwargs)
    except (TypeError, ValueError) as e:
        raise RecipeError(f"{where}: {e}") from None


def world_config(world: dict[str, Any], where: str = "recipe") -> Any:
    """The `sim.world.WorldConfig` a recipe's ``world`` object describes."""
    from sim.world import WorldConfig

    return _build(WorldConfig, world, f"{where}.world")


DATA_MANIFEST = "recipe-data.json"  # under WORK/data: what its tours are


def _write_data(
    recipe: Recipe, work: Path, say: Callable[[str], None], workers: int | None = None
) -> Path:
    """Write the recipe's tours under ``work/data``. ``WORK/data/recipe-data.json`` lists them
    (split, seed, frames, a hash of the world): a folder holding another recipe's tours, or
    tours without that list, is refused rather than trained on."""
    from lab._tours import TourJob, write_tours

    root = work / "data"
    jobs = []
    for spec in recipe.data:
        cfg = world_config(spec.world)
        jobs += [TourJob(seed, root / spec.split / f"{spec.split}-{seed:05d}.mcap", spec.split,
                         cfg, spec.max_frames)
                 for seed in range(spec.seed_base, spec.seed_base + spec.houses)]  # fmt: skip
    manifest = {"tours": [{"path": f"{j.split}/{j.path.name}", "split": j.split, "seed": j.seed,
                           "max_frames": j.max_frames,
                           "world": hashlib.blake2b(repr(j.world).encode(),
                                                    digest_size=8).hexdigest()}
                          for j in jobs]}  # fmt: skip
    listed = root / DATA_MANIFEST
    if listed.is_file():
        if json.loads(listed.read_text()) != manifest:
            raise RecipeError(f"{root} holds another recipe's tours ({listed} differs from this "
                              "recipe's data); choose another --work")  # fmt: skip
    elif any(root.glob("*/*.mcap")):
        raise RecipeError(f"{root} holds tours no recipe listed (no {DATA_MANIFEST}); choose "
                          "another --work")  # fmt: skip
    else:
        root.mkdir(parents=True, exist_ok=True)
        listed.write_text(json.dumps(manifest, indent=1) + "\n")
    for spec in recipe.data:
        (root / spec.split).mkdir(parents=True, exist_ok=True)
    write_tours(jobs, workers, lambda m: say(f"data: {m}"))
    return root


def run_recipe(
    recipe: Recipe,
    out: str | Path,
    work: str | Path,
    say: Callable[[str], None] = log.info,
    restart: bool = False,
    device: str = "cpu",
    workers: int | None = None,
) -> dict:
    """Run ``recipe`` into the weights folder ``out`` with its tours under ``work``; resumable.
    Returns the training log (``out/train_log.json``) with the recipe in it. ``workers``: tours
    written at once (default: one a core)."""
    from lab.train import train

    out, work = Path(out), Path(work)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.json"
    if log_path.exists():
        previous = json.loads(log_path.read_text()).get("recipe", {}).get("sha256")
        if previous is not None and previous != recipe.sha256 and not restart:
            raise RecipeError(f"{out} was made by another recipe (sha256 {previous[:12]}); "
                              f"choose another --out or pass --restart")  # fmt: skip
    data = _write_data(recipe, work, say, workers)
    stage_names = [s.stage for s in recipe.stages]
    if len(set(stage_names)) != len(stage_names):
        raise RecipeError(f"recipe.stages names a stage twice: {stage_names}")
    enc = next((s.options for s in recipe.stages if s.stage == "encoder"), {})
    kwargs: dict[str, Any] = {"num_classes": recipe.num_classes}
    if device != "cpu":
        kwargs["device"] = device
    record = train(data, out, stage_names, {s.stage: s.budget for s in recipe.stages}, say,
                   restart=restart, pose_noise=recipe.pose_noise,
                   encoder_recolour=float(enc.get("recolour", 0.0)),
                   encoder_height=bool(enc.get("height", False)),
                   feat_upsample=recipe.feat_upsample, encoder_init=enc.get("init"),
                   encoder_lr=float(enc.get("lr", 2e-3)), **kwargs)  # fmt: skip
    record["recipe"] = {"name": recipe.name, "sha256": recipe.sha256,
                        "recipe": json.loads(recipe.text)}  # fmt: skip
    log_path.write_text(json.dumps(record, indent=1) + "\n")
    if recipe.calibrate is not None and ("calibration" not in record or restart):
        record["calibration"] = _calibrate(recipe.calibrate, out, work, say, workers)
        log_path.write_text(json.dumps(record, indent=1) + "\n")
    return record


def _calibrate(
    spec: CalibrateSpec,
    out: Path,
    work: Path,
    say: Callable[[str], None],
    workers: int | None = None,
) -> dict:
    from lab.calibrate import calibrate, write_calibration
    from lab.evaluate import tour_files

    say(f"calibrate: {spec.houses} {spec.split} houses from seed {spec.seed_base}")
    tours = tour_files(spec.split, spec.houses, spec.seed_base, work / "calibrate",
                       spec.max_frames, world=world_config(spec.world),
                       workers=workers or os.cpu_count())  # fmt: skip
    result = calibrate(tours, out)
    write_calibration(out, result)
    return {"split": spec.split, "houses": spec.houses, "seed_base": spec.seed_base,
            "max_frames": spec.max_frames, "best": result["best"]}  # fmt: skip
