"""Table 1 of the paper: every method on full held-out tours, scored in both output spaces.

One pass over a tour's frames feeds every method. The shared encoder runs once a frame: its
features update the scene memory (read by Ours, Ours+temporal, SMNetDecoder and, through the
temporal channels, LangOnly) and fill 20-frame EgoBuffer chunks (each chunk's 250 x 250 answer
map is stitched by pose as soon as the chunk is full); its segmentation logits update the
EgoSemSeg map. After the pass every method gives one binary top-down answer per question
(probability >= ``threshold`` for the learnt ones), moved onto the ground-truth grid: the memory
grows on the lattice of world (0, 0), the ground truth has its own origin, both on the same
2 cm lattice (`to_grid` checks it). Scores (`lab.metrics`) count the tour's observed cells
only. Egocentric: per question up to ``ego_frames`` frames, evenly spaced among those showing at
least ``ego_min_pixels`` answer pixels, are read again and the top-down answer is carried to
their pixels (`egocentric_lookup`); per-frame scores are averaged per question.

The weights folder's layout and the untrained stand-ins are in `lab._evalmodels`
(`load_models`); a method whose files are missing is reported as skipped. The pass over a tour's
frames is `lab.ingest`, the methods' answers from it `lab.outputs`; `lab.calibrate` fits the
thresholds and weights that ship with the heads on val tours.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lab._evalmodels import (
    Method,
    Models,
    RandomSizes,
    load_models,
)
from lab.ingest import (
    EvalConfig,
    Progress,
    _channels_last,
    _ingest_tour,
    _Ingested,
    _reporting,
    _Timer,
)
from lab.metrics import (
    EgoSampling,
    QuestionScores,
    mask_scores,
    mean_sem,
    score_tour,
    summarise,
)
from lab.outputs import _binarise, _has_prior, _topdown_outputs, set_prior_weight, set_timing_weight
from models.pipeline import (
    Pipeline,
)
from storage.tourfile import (
    TourFrame,
    read_frames,
    read_ground_truth,
)

__all__ = ["QUESTION_TYPES", "evaluate", "evaluate_tour", "format_table", "tour_files"]

log = logging.getLogger(__name__)


QUESTION_TYPES = ("spatial", "first", "last")


@torch.no_grad()
def evaluate_tour(
    path: str | Path,
    models: Models,
    methods: Sequence[Method],
    config: EvalConfig | None = None,
    timer: _Timer | None = None,
    progress: Progress | None = None,
    sweep: Sequence[float] | None = None,
    prior_weights: Sequence[float] = (),
    timing_weights: Sequence[float] = (),
) -> dict:
    """Every method in ``methods`` (all loaded in ``models``) on one tour file's questions:
    {method: [QuestionScores]}; with ``sweep``, {threshold: {method: [top-down IoU]}} instead
    (`_sweep_topdown`)."""
    cfg, timer = config or EvalConfig(), timer or _Timer()
    ing = _ingest_tour(path, models, methods, cfg, timer, progress)
    if ing is None:
        return {m: [] for m in methods}
    if sweep is not None:
        return _sweep_topdown(ing, models, methods, cfg, timer, sweep, prior_weights,
                              timing_weights)  # fmt: skip
    return _score_tour(ing, models, methods, cfg, timer, progress)


def _score_masks(
    ing: _Ingested,
    models: Models,
    cfg: EvalConfig,
    preds: dict[str, np.ndarray],
    progress: Progress | None = None,
) -> dict[str, list[QuestionScores]]:
    """`score_tour` on the tour's ground truth, answer pixels and frames (read once more)."""

    def frames() -> Iterator[TourFrame]:
        return _reporting(read_frames(ing.path), progress, f"{ing.label} egocentric", ing.n_frames)

    sampling = EgoSampling(cfg.ego_frames, cfg.ego_min_pixels)
    return score_tour(frames, ing.gt, preds, ing.pixels, sampling,
                      models.ingest.cfg.max_above_camera_m)  # fmt: skip


# the name a method's egocentric-threshold answers are scored under beside its own
EGO_SUFFIX = "@egocentric"


def _score_tour(
    ing: _Ingested,
    models: Models,
    methods: Sequence[Method],
    cfg: EvalConfig,
    timer: _Timer,
    progress: Progress | None = None,
) -> dict[Method, list[QuestionScores]]:
    """Top-down and egocentric scores, each view at the method's threshold for it."""
    got = _topdown_outputs(ing, models, methods, cfg, timer)
    preds = {m.value: _binarise(o, None, ing.state, ing.gt) for m, o in got.items()}
    ego = {m: o.ego_threshold for m, o in got.items()
           if o.ego_threshold is not None and o.ego_threshold != o.threshold}  # fmt: skip
    for m, t in ego.items():  # scored under a name of its own, its egocentric scores kept
        preds[f"{m.value} {EGO_SUFFIX}"] = _binarise(got[m], t, ing.state, ing.gt)
    scores = _score_masks(ing, models, cfg, preds, progress)
    out = {}
    for m in methods:
        own = scores[m.value]
        if m in ego:
            other = scores[f"{m.value} {EGO_SUFFIX}"]
            own = [dataclasses.replace(a, egocentric=b.egocentric)
                   for a, b in zip(own, other, strict=True)]  # fmt: skip
        out[m] = own
    return out


def _sweep_egocentric(
    ing: _Ingested,
    models: Models,
    methods: Sequence[Method],
    cfg: EvalConfig,
    timer: _Timer,
    thresholds: Sequence[float],
    progress: Progress | None = None,
) -> dict[float, dict[Method, list[float]]]:
    """{threshold: {method: [egocentric IoU]}} over the questions that have egocentric frames
    (one answer per question, one pass over the frames for every threshold); the methods
    that answer with probabilities only (the learnt heads)."""
    got = _topdown_outputs(ing, models, methods, cfg, timer)
    run = [m for m in methods if not got[m].binary]
    preds = {f"{m.value}@{t:g}": _binarise(got[m], t, ing.state, ing.gt)
             for m in run for t in thresholds}  # fmt: skip
    scores = _score_masks(ing, models, cfg, preds, progress)
    return {t: {m: [s.egocentric.iou for s in scores[f"{m.value}@{t:g}"]
                    if s.egocentric is not None] for m in run}
            for t in thresholds}  # fmt: skip


def _sweep_topdown(
    ing: _Ingested,
    models: Models,
    methods: Sequence[Method],
    cfg: EvalConfig,
    timer: _Timer,
    sweep: Sequence[float],
    prior_weights: Sequence[float] = (),
    timing_weights: Sequence[float] = (),
) -> dict:
    """{threshold: {method: [top-down IoU]}} (one ingestion and one answer per question for
    every threshold), and with ``prior_weights`` also {(threshold, r): {method: [top-down
    IoU]}} for the methods whose heads have a decoder prior, their blend's prior weight set to
    r times its own-logit weight (`set_prior_weight`), and with ``timing_weights``
    {(threshold, r, d): ...} for those of them with temporal features (Ours+temporal), their
    ``instance_timing`` set to d, r also None (the blend as loaded); everything set is
    restored after."""
    gt, state = ing.gt, ing.state
    cfgs = {m: h.cfg for m, h in models.heads.items() if isinstance(h, Pipeline)}
    observed = gt.observed_map.astype(bool)
    truth = [np.isin(gt.instance_map, a) & observed for a in ing.answers]
    out: dict = {}

    def score(run: Sequence[Method], key: Callable[[float], Any]) -> None:
        got = _topdown_outputs(ing, models, run, cfg, timer)
        for t in sweep:
            out[key(t)] = {m: [mask_scores(p, g, observed).iou for p, g in
                               zip(_binarise(got[m], t, state, gt), truth, strict=True)]
                           for m in run}  # fmt: skip

    score(methods, lambda t: t)
    blended = [m for m in methods if _has_prior(models.heads[m])]
    timed = [m for m in blended if models.heads[m].cfg.use_temporal] if timing_weights else []
    for r in [None, *prior_weights] if blended else ():
        saved = {m: models.heads[m].lingunet.prior_mix.detach().clone() for m in blended}
        for m in blended if r is not None else ():
            set_prior_weight(models.heads[m].lingunet, r)
        try:
            if r is not None:
                score(blended, lambda t, r=r: (t, r))
            for d in timing_weights if timed else ():
                for m in timed:
                    set_timing_weight(models.heads[m], d)
                score(timed, lambda t, r=r, d=d: (t, r, d))
        finally:
            for m, mix in saved.items():
                models.heads[m].lingunet.prior_mix.data.copy_(mix)
            for m in timed:
                models.heads[m].cfg = cfgs[m]
    return out


# -- the table ------------------------------------------------------------------------------
@dataclass
class _TourProgress:
    progress: Progress | None
    label: str

    def __call__(self, done: int, total: int) -> None:
        if self.progress is not None:
            self.progress(self.label, done, total)


def tour_files(
    split: str,
    houses: int,
    seed_base: int,
    cache_dir: str | Path,
    max_frames: int | None = None,
    world: Any = None,
    progress: Progress | None = None,
    workers: int | None = None,
) -> list[Path]:
    """Tours of ``houses`` generated houses (seeds ``seed_base``, +1, ...) from ``split``'s
    furniture pool, written by `sim.world.write_tour` as ``cache_dir/SPLIT-SEED-FRAMES.mcap``
    (``-WORLD.mcap``, a hash of ``world``, when it is not the default); files already there are
    reused. ``world``: a `sim.world.WorldConfig` (default one). ``workers`` > 1 writes that many
    tours at once (`lab._tours`), without ``progress``."""
    import hashlib

    from sim.world import WorldConfig

    world = world or WorldConfig()
    tag = ""
    if world != WorldConfig():
        tag = "-" + hashlib.blake2b(repr(world).encode(), digest_size=4).hexdigest()
    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    paths = [cache / f"{split}-{seed_base + k:05d}-{max_frames if max_frames else 'all'}{tag}.mcap"
             for k in range(houses)]  # fmt: skip
    from lab._tours import TourJob, write_tour_file, write_tours

    jobs = [TourJob(seed_base + k, p, split, world, max_frames) for k, p in enumerate(paths)]
    if workers is not None and workers > 1:
        write_tours(jobs, workers, log.info)
        return paths
    for job in jobs:
        if not job.path.is_file():
            log.info("writing %s", job.path)
            write_tour_file(job, _TourProgress(progress, f"{split} {job.seed} tour"))
    return paths


def evaluate(
    tours: Sequence[str | Path],
    weights: str | Path | None = None,
    *,
    random_init: bool = False,
    sizes: RandomSizes | None = None,
    methods: Sequence[str] | None = None,
    config: EvalConfig | None = None,
    progress: Progress | None = None,
) -> dict[str, Any]:
    """Every method (or those named in ``methods``) on the tour files' questions.

    Returns ``{"houses", "questions", "weights", "random_init", "shared_s", "wall_s",
    "cpu_s", "methods": {name: {"topdown", "egocentric", "by_type": {type: top-down metrics},
    "by_category": {category: top-down metrics},
    "wall_s"} or {"skipped": reason}}}``, metrics as `lab.metrics.summarise` gives them
    (fractions; egocentric over the questions that have egocentric frames). A method's
    ``wall_s`` is the time in its own parts; the shared encoder + memory ingestion is
    ``shared_s``, the whole run (file reading included) ``wall_s`` / ``cpu_s`` at the top.
    """
    t0, c0 = time.perf_counter(), time.process_time()
    wanted = list(dict.fromkeys(Method(m) for m in methods)) if methods else list(Method)
    models = load_models(weights, random_init, sizes)
    _channels_last(models)
    run = [m for m in wanted if m in models.heads]
    timer = _Timer()
    results: dict[Method, list[QuestionScores]] = {m: [] for m in run}
    n_questions = 0
    for k, path in enumerate(tours):
        log.info("evaluating %s (%d/%d)", path, k + 1, len(tours))
        if run:
            tour = evaluate_tour(path, models, run, config, timer, progress)
            for m, scores in tour.items():
                results[m] += scores
            n_questions += len(tour[run[0]])
        else:
            gt = read_ground_truth(path)
            n_questions += len(gt.questions) if gt else 0
    out: dict[str, Any] = {}
    for m in wanted:
        if m not in results:
            out[m.value] = {"skipped": models.skipped.get(m, "not loaded")}
            continue
        scores = results[m]
        out[m.value] = {
            "topdown": summarise([s.topdown for s in scores]),
            "egocentric": summarise([s.egocentric for s in scores if s.egocentric is not None]),
            "by_type": {
                t: summarise([s.topdown for s in scores if s.type == t]) for t in QUESTION_TYPES
            },
            "by_category": {
                c: summarise([s.topdown for s in scores if s.category == c])
                for c in sorted({s.category for s in scores})
            },
            "wall_s": round(timer.seconds.get(m, 0.0), 2),
        }
    paired = {f"{a.value} - {b.value}": _paired(results[a], results[b])
              for a, b in PAIRED if a in results and b in results}  # fmt: skip
    return {
        "houses": len(tours),
        "questions": n_questions,
        "weights": None if random_init else str(weights),
        "random_init": random_init,
        "pose_noise": (config or EvalConfig()).pose_noise,
        "fast_path": (config or EvalConfig()).fast,
        "thresholds": {m.value: t for m, t in models.thresholds.items()},
        "egocentric_thresholds": {m.value: t for m, t in models.egocentric_thresholds.items()},
        "shared_s": round(timer.seconds.get("shared", 0.0), 2),
        "wall_s": round(time.perf_counter() - t0, 2),
        "cpu_s": round(time.process_time() - c0, 2),
        "methods": out,
        "paired": paired,
    }


# the methods `evaluate` compares question by question (the targets' comparisons)
PAIRED = (
    (Method.OURS_TEMPORAL, Method.OURS),
    (Method.OURS_TEMPORAL, Method.SMNET_DECODER),
)


def _paired(a: Sequence[QuestionScores], b: Sequence[QuestionScores]) -> dict[str, Any]:
    """Two methods' top-down IoU on the same questions, question by question: for all the
    questions and for each type, ``{"diff": mean of a - b, "diff_sem": its standard error,
    "wins", "losses", "n"}`` (wins / losses: questions where a's IoU is higher / lower by more
    than 1e-9). The paired standard error is much smaller than either method's own where the
    two answer alike, so it says whether a difference is more than the questions' sampling."""
    out: dict[str, Any] = {}
    for t in ("all", *QUESTION_TYPES):
        d = [x.topdown.iou - y.topdown.iou for x, y in zip(a, b, strict=True)
             if t == "all" or x.type == t]  # fmt: skip
        mean, sem = mean_sem(d)
        out[t] = {"diff": None if np.isnan(mean) else mean,
                  "diff_sem": None if np.isnan(sem) else sem,
                  "wins": int(sum(v > 1e-9 for v in d)), "losses": int(sum(v < -1e-9 for v in d)),
                  "n": len(d)}  # fmt: skip
    return out


def _cell(d: dict[str, Any], key: str) -> str:
    if d.get(key) is None:
        return "-"
    return f"{100 * d[key]:.2f} ± {100 * d[f'{key}_sem']:.2f}"


def format_table(result: dict[str, Any]) -> str:
    """Table 1 as text (percent, mean ± s.e.), then the top-down metrics by question type."""
    keys = ("iou", "recall", "precision")
    w = max(len(m) for m in result["methods"]) + 2
    head = f"{'':{w}}{'top-down':^42}{'egocentric':^42}"
    sub = f"{'method':{w}}" + "".join(f"{k:>14}" for k in keys) * 2 + f"{'s':>8}"
    shorts = f"{result['short_tours']} short tours, " if "short_tours" in result else ""
    lines = [f"{result['houses']} houses, {shorts}{result['questions']} questions", head, sub]
    for name, r in result["methods"].items():
        if "skipped" in r:
            lines.append(f"{name:{w}}skipped: {r['skipped']}")
            continue
        cells = [_cell(r[space], k) for space in ("topdown", "egocentric") for k in keys]
        lines.append(f"{name:{w}}" + "".join(f"{c:>14}" for c in cells) + f"{r['wall_s']:>8.1f}")
    lines += [
        "",
        f"{'':{w}}" + "".join(f"{t:^42}" for t in QUESTION_TYPES),
        f"{'method':{w}}" + "".join(f"{k:>14}" for k in keys) * 3,
    ]
    for name, r in result["methods"].items():
        if "skipped" not in r:
            cells = [_cell(r["by_type"][t], k) for t in QUESTION_TYPES for k in keys]
            lines.append(f"{name:{w}}" + "".join(f"{c:>14}" for c in cells))
    scored = {n: r for n, r in result["methods"].items() if "by_category" in r}
    cats = sorted({c for r in scored.values() for c in r["by_category"]})
    if scored and cats:
        w3 = max(len(c) for c in cats) + 8
        lines += ["", "top-down IoU by category (questions)",
                  f"{'category':{w3}}" + "".join(f"{n:>16}" for n in scored)]  # fmt: skip
        for c in cats:
            n = next(r["by_category"][c]["n"] for r in scored.values() if c in r["by_category"])
            cells = [_cell(r["by_category"][c], "iou") if c in r["by_category"] else "-"
                     for r in scored.values()]  # fmt: skip
            lines.append(f"{f'{c} ({n})':{w3}}" + "".join(f"{x:>16}" for x in cells))
    pairs = result.get("paired") or {}
    if pairs:
        w2 = max(len(p) for p in pairs) + 2
        lines += ["", "top-down IoU, question by question (difference, wins / losses)",
                  f"{'':{w2}}" + "".join(f"{t:>24}" for t in ("all", *QUESTION_TYPES))]  # fmt: skip
        for name, by in pairs.items():
            cells = [f"{_cell({'d': v['diff'], 'd_sem': v['diff_sem']}, 'd')} "
                     f"{v['wins']}/{v['losses']}" for v in by.values()]  # fmt: skip
            lines.append(f"{name:{w2}}" + "".join(f"{c:>24}" for c in cells))
    return "\n".join(lines)
