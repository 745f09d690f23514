"""What ships with the heads, fitted on val tours (`calibrate`): answer thresholds, the decoder
prior's weight, the timing weight, per-class weights and the spatial prior; `write_*` put each
into a weights folder.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lab._evalmodels import (
    EGOCENTRIC_KEY,
    HEAD_FILES,
    THRESHOLDS_FILE,
    Method,
    Models,
    load_models,
)
from lab.evaluate import _sweep_egocentric, _sweep_topdown
from lab.ingest import EvalConfig, Progress, _channels_last, _ingest_tour, _Ingested, _Timer
from lab.metrics import (
    to_grid,
)
from lab.outputs import _has_prior, _map_input, set_prior_weight, set_timing_weight
from models.lingunet import LingUNet, decoder_prior_logits
from models.memory import SceneMemory
from models.pipeline import (
    CHECKPOINT_FILES,
    PIPELINE_FILE,
    Pipeline,
    blended_map,
    reweigh_classes,
    spatial_questions,
)
from models.question import question_category_ids

log = logging.getLogger(__name__)


# the decoder-prior weights `calibrate` tries, as ratios to each head's own-logit weight
PRIOR_WEIGHTS = (0.0, 0.5, 1.0, 1.5, 2.0, 3.0)
# the instance-timing weights it tries (`models.instances`: a logit penalty per unit of the
# tour's length by which an instance missed being the first / last one)
TIMING_WEIGHTS = (0.0, 5.0, 10.0, 20.0, 50.0, 200.0)
# the factors `fit_class_weights` tries on one class's weight at a time, and its passes
CLASS_WEIGHT_FACTORS = (0.5, 0.7, 1.4, 2.0)
CLASS_WEIGHT_ROUNDS = 2


@dataclass
class _FitTour:
    """One tour's parts of a decoder-prior head's answers that the class weights leave alone:
    ``own`` (Q, R, Cc) its LingUNet's logits without the prior (the blend's a * own + c), the
    unweighted map (1, K, R, Cc), and the truth moved onto the memory's grid."""

    state: SceneMemory
    texts: list[str]
    cats: torch.Tensor  # (Q,) category ids
    own: torch.Tensor
    blend: torch.Tensor
    observed: torch.Tensor  # (R, Cc) bool
    seen: torch.Tensor  # (R, Cc) bool, the ground truth's observed cells there
    truth: torch.Tensor  # (Q, R, Cc) bool
    n_truth: np.ndarray  # (Q,) each answer's cells on the whole ground-truth grid
    spatial: torch.Tensor  # (Q,) bool, the spatial questions


@torch.no_grad()
def _fit_tour(ing: _Ingested, head: Pipeline, method: Method) -> _FitTour:
    state, gt = ing.state, ing.gt
    seen = gt.observed_map.astype(bool)
    truth = [np.isin(gt.instance_map, a) & seen for a in ing.answers]
    observed = state.observed_map()
    mm = head.memory_model
    blend = blended_map(lambda: mm.class_probs(mm.decoder_input(state), observed).float(),
                        state, head.cfg.evidence_weight)  # fmt: skip
    x = _map_input(head, state, functools.cache(state.temporal_map))
    zero = torch.zeros(len(ing.texts), *observed.shape)
    own = torch.cat([head.lingunet.answer_batch(x, ing.q_emb[method][i : i + 4], zero[i : i + 4])
                     for i in range(0, len(ing.texts), 4)]).float()  # fmt: skip
    return _FitTour(
        state, ing.texts, question_category_ids(ing.texts), own, blend, observed,
        torch.from_numpy(to_grid(seen, gt.geom, state.geom)),
        torch.from_numpy(np.stack([to_grid(t, gt.geom, state.geom) for t in truth])),
        np.array([int(t.sum()) for t in truth]),
        spatial_questions(ing.texts),
    )  # fmt: skip


@torch.no_grad()
def _fit_question_ious(
    t: _FitTour,
    head: Pipeline,
    weights: Sequence[float],
    thresholds: Sequence[float],
    spatial_prior: float | None = None,
) -> np.ndarray:
    """(len(thresholds), Q) the top-down IoU of each of one tour's questions, the head's map's
    ``class_weights`` set to ``weights`` and its ``spatial_prior`` (None: the head's own), as
    `Pipeline.answer_many` answers."""
    b = float(head.lingunet.prior_mix[1])
    s = head.cfg.spatial_prior if spatial_prior is None else spatial_prior
    m = reweigh_classes(t.blend, weights)
    scale = torch.where(t.spatial, s, 1.0)[:, None, None]
    logits = t.own + b * scale * decoder_prior_logits(m)[t.cats]
    obs = t.observed.float()
    if head.uses_timing:
        labels = m[0].argmax(0) * t.observed
        logits = logits + head.timing_logits(t.state, t.texts, labels, None,
                                             torch.sigmoid(logits) * obs)  # fmt: skip
    probs = torch.sigmoid(logits) * obs
    out = np.zeros((len(thresholds), len(t.texts)))
    for k, thr in enumerate(thresholds):
        p = (probs >= thr) & t.seen
        inter = (p & t.truth).flatten(1).sum(1).numpy()
        union = p.flatten(1).sum(1).numpy() + t.n_truth - inter
        out[k] = np.where(union > 0, inter / np.maximum(union, 1), 1.0)
    return out


def _fit_ious(
    tours: Sequence[_FitTour],
    head: Pipeline,
    weights: Sequence[float],
    thresholds: Sequence[float],
    spatial_prior: float | None = None,
) -> np.ndarray:
    """(len(thresholds),) the head's mean top-down IoU over the tours' questions
    (`_fit_question_ious`)."""
    per = [_fit_question_ious(t, head, weights, thresholds, spatial_prior) for t in tours]
    return np.concatenate(per, axis=1).mean(1) if per else np.zeros(len(thresholds))


def _prior_fit(
    ingested: Sequence[_Ingested],
    models: Models,
    method: Method,
    parts: Sequence[_FitTour] | None,
    what: str,
) -> tuple[Pipeline, Sequence[_FitTour]]:
    """The decoder-prior head a fit works on and its tours' `_fit_tour` (``parts`` when
    already made); a ValueError naming ``what`` for a head without the prior."""
    head = models.heads[method]
    if not _has_prior(head):
        raise ValueError(f"{method.value} has no decoder prior: no {what} to fit")
    return head, parts if parts is not None else [_fit_tour(i, head, method) for i in ingested]


def _best_threshold(ious: np.ndarray, thresholds: Sequence[float]) -> float:
    """The threshold of the highest IoU (ties: the one nearer 0.5)."""
    tie = lambda i: (ious[i], -abs(thresholds[i] - 0.5))  # noqa: E731
    return float(thresholds[max(range(len(thresholds)), key=tie)])


@torch.no_grad()
def fit_class_weights(
    ingested: Sequence[_Ingested],
    models: Models,
    method: Method = Method.OURS_TEMPORAL,
    thresholds: Sequence[float] = (0.2, 0.25, 0.3, 0.35, 0.4),
    factors: Sequence[float] = CLASS_WEIGHT_FACTORS,
    rounds: int = CLASS_WEIGHT_ROUNDS,
    parts: Sequence[_FitTour] | None = None,
) -> dict[str, Any]:
    """`PipelineConfig.class_weights` for a decoder-prior head, fitted on ingested (val) tours:
    coordinate ascent from all 1, each class in turn (void first) trying its weight times each
    of ``factors``, a change kept only when it raises the best mean top-down IoU over
    ``thresholds``, ``rounds`` passes. The head's other settings (prior weight, timing weight)
    as they are now. Returns {"class_weights", "threshold" (the best with them), "iou",
    "iou_before" (all weights 1, at its best threshold), "trace" [[class, weight, iou], ...]}.
    ``parts``: the tours' `_fit_tour`, when already made."""
    head, tours = _prior_fit(ingested, models, method, parts, "class weights")
    k = head.memory_model.config.num_classes
    weights = [1.0] * k
    ious = _fit_ious(tours, head, weights, thresholds)
    before, best = float(ious.max()), float(ious.max())
    trace = []
    for _ in range(rounds):
        for c in range(k):
            start = weights[c]
            for f in factors:
                trial = [*weights[:c], start * f, *weights[c + 1 :]]
                got = float(_fit_ious(tours, head, trial, thresholds).max())
                if got > best + 1e-6:
                    best, weights = got, trial
            trace.append([c, round(weights[c], 4), round(best, 4)])
            log.info("class %d weight %.3g: IoU %.4f", c, weights[c], best)
    t_best = _best_threshold(_fit_ious(tours, head, weights, thresholds), thresholds)
    return {"class_weights": [round(w, 4) for w in weights], "threshold": t_best,
            "iou": round(best, 4), "iou_before": round(before, 4), "trace": trace}  # fmt: skip


# the multiples of the decoder prior on spatial questions `fit_spatial_prior` tries
SPATIAL_PRIORS = (1.0, 1.25, 1.5, 2.0, 2.5, 3.0)


@torch.no_grad()
def fit_spatial_prior(
    ingested: Sequence[_Ingested],
    models: Models,
    method: Method = Method.OURS_TEMPORAL,
    thresholds: Sequence[float] = (0.2, 0.25, 0.3, 0.35, 0.4),
    priors: Sequence[float] = SPATIAL_PRIORS,
    parts: Sequence[_FitTour] | None = None,
) -> dict[str, Any]:
    """`PipelineConfig.spatial_prior` for a decoder-prior head, chosen on ingested (val) tours:
    each of ``priors`` with the head's other settings as they are now (class weights
    included), the one whose best mean top-down IoU over ``thresholds`` is highest (ties: the
    one nearer 1). Returns {"spatial_prior", "threshold" (the best with it), "iou",
    "iou_before" (1, at its best threshold), "iou_by_prior" {prior: {threshold: IoU}}}."""
    head, tours = _prior_fit(ingested, models, method, parts, "spatial prior")
    w = head.cfg.class_weights or [1.0] * head.memory_model.config.num_classes
    by = {s: _fit_ious(tours, head, w, thresholds, s) for s in {*priors, 1.0}}
    s_best = max(priors, key=lambda s: (by[s].max(), -abs(s - 1.0)))
    ious = by[s_best]
    t_best = _best_threshold(ious, thresholds)
    log.info("spatial prior %g: IoU %.4f (1: %.4f)", s_best, ious.max(), by[1.0].max())
    return {"spatial_prior": float(s_best), "threshold": t_best,
            "iou": round(float(ious.max()), 4), "iou_before": round(float(by[1.0].max()), 4),
            "iou_by_prior": {f"{s:g}": {f"{t:g}": round(float(v), 4)
                                        for t, v in zip(thresholds, by[s], strict=True)}
                             for s in priors}}  # fmt: skip


def set_spatial_prior(pipe: Pipeline, spatial_prior: float) -> None:
    """Set a pipeline's ``spatial_prior`` (`PipelineConfig`)."""
    pipe.cfg = dataclasses.replace(pipe.cfg, spatial_prior=float(spatial_prior))


def set_class_weights(pipe: Pipeline, weights: Sequence[float]) -> None:
    """Set a pipeline's ``class_weights`` (`PipelineConfig`; the answer cache is keyed on them)."""
    pipe.cfg = dataclasses.replace(pipe.cfg, class_weights=tuple(float(w) for w in weights))


@torch.no_grad()
def calibrate(
    tours: Sequence[str | Path],
    weights: str | Path,
    thresholds: Sequence[float] = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
    methods: Sequence[str] = (
        "Ours+temporal",
        "Ours",
        "LangOnly",
        "EgoBuffer-Avg",
        "EgoBuffer-GRU",
        "EgoBuffer-Attn",
    ),
    progress: Progress | None = None,
    prior_weights: Sequence[float] = PRIOR_WEIGHTS,
    timing_weights: Sequence[float] = TIMING_WEIGHTS,
    class_weights: bool = True,
    spatial_prior: bool = False,
) -> dict[str, Any]:
    """Answer thresholds chosen on whole (val) tours: the mean top-down IoU of each method at
    each threshold, and the best; written to ``weights/thresholds.json`` (and ``pipeline.json``
    ``answer_threshold`` for Ours+temporal) by `write_thresholds`. A head with a decoder prior
    gets its blend's prior weight chosen with its threshold, among ``prior_weights`` (ratios
    to its own-logit weight) and the trained one ("trained" in ``iou_blend``; ``best_blend``,
    written into its checkpoint by `write_prior_weights`); one with temporal features too gets
    its instance timing's weight chosen with them, among ``timing_weights`` (``iou_timing``
    {r: {d: {threshold: IoU}}}; ``best_timing``, written to ``pipeline.json`` by
    `write_timing_weight`). Then, with ``class_weights``, Ours+temporal's map's class weights
    fitted with its threshold (`fit_class_weights`; ``class_weights`` in the result, written
    by `write_class_weights`); then, with ``spatial_prior`` (off by default: on held-out
    houses it did not pay, docs/models.md), its decoder prior's multiple on
    spatial questions (`fit_spatial_prior`; ``spatial_prior``, written by
    `write_spatial_prior`). Both are shared by Ours, whose threshold is chosen again with them
    (``iou_ours_class_weights``). What is fitted starts from neutral (no class weights, a
    spatial prior of 1), so calibrating calibrated weights fits the same again; what is not
    is kept as the weights have it. Then, with all those chosen, each method's threshold for its
    egocentric answers, on the val frames' answer pixels (``iou_egocentric``, mean over the
    questions with egocentric frames; ``best_egocentric``). Each tour is read and ingested
    once."""
    models = load_models(weights)
    _channels_last(models)
    for m in (Method.OURS, Method.OURS_TEMPORAL):
        if isinstance(models.heads.get(m), Pipeline):
            if class_weights:
                set_class_weights(models.heads[m], ())
            if spatial_prior:
                set_spatial_prior(models.heads[m], 1.0)
    run = [Method(m) for m in methods if Method(m) in models.heads]
    cfg, timer = EvalConfig(), _Timer()
    ingested = [ing for path in tours
                if (ing := _ingest_tour(path, models, run, cfg, timer, progress)) is not None
                ]  # fmt: skip
    ious: dict[Any, dict[Method, list[float]]] = {}
    for ing in ingested:
        got = _sweep_topdown(ing, models, run, cfg, timer, thresholds, prior_weights,
                             timing_weights)  # fmt: skip
        for key, per in got.items():
            for m, v in per.items():
                ious.setdefault(key, {}).setdefault(m, []).extend(v)
    mean = {k: {m: round(float(np.mean(v)), 4) for m, v in per.items()} for k, per in ious.items()}
    table = {m.value: {f"{t:g}": mean[t][m] for t in thresholds} for m in run}
    tie = lambda t: -abs(float(t) - 0.5)  # noqa: E731  equal IoUs: the threshold nearer 0.5
    best = {m: float(max(v, key=lambda k: (v[k], tie(k)))) for m, v in table.items()}
    name = lambda r: "trained" if r is None else f"{r:g}"  # noqa: E731
    blend: dict[str, dict[str, dict[str, float]]] = {}
    timing: dict[str, dict[str, dict[str, dict[str, float]]]] = {}
    for key, per in ((k, p) for k, p in mean.items() if isinstance(k, tuple)):
        for m, v in per.items():
            if len(key) == 2:
                blend.setdefault(m.value, {}).setdefault(name(key[1]), {})[f"{key[0]:g}"] = v
            else:
                by_d = timing.setdefault(m.value, {}).setdefault(name(key[1]), {})
                by_d.setdefault(f"{key[2]:g}", {})[f"{key[0]:g}"] = v
    best_blend: dict[str, float | str] = {}
    best_timing: dict[str, float] = {}
    number = lambda r: r if r == "trained" else float(r)  # noqa: E731
    for m, by_r in blend.items():
        by_r["trained"] = table[m]
        if m in timing:  # the prior weight, the timing weight and the threshold together
            by = timing[m]
            r_b, d_b, t_b = max(((r, d, t) for r, v in by.items() for d, w in v.items()
                                 for t in w),
                                key=lambda k: (by[k[0]][k[1]][k[2]], k[0] == "trained",
                                               -float(k[1]), tie(k[2])))  # fmt: skip
            best[m], best_blend[m], best_timing[m] = float(t_b), number(r_b), float(d_b)
            continue
        r_best, t_best = max(((r, t) for r, v in by_r.items() for t in v),
                             key=lambda rt: (by_r[rt[0]][rt[1]], rt[0] == "trained",
                                             tie(rt[1])))  # fmt: skip
        best[m] = float(t_best)
        best_blend[m] = number(r_best)
    n = len(ious[thresholds[0]][run[0]]) if run and ious else 0
    out = {"tours": [str(t) for t in tours], "questions": n, "iou": table, "best": best}
    if blend:
        out |= {"iou_blend": blend, "best_blend": best_blend}
    if timing:
        out |= {"iou_timing": timing, "best_timing": best_timing}
    # the egocentric thresholds, with the prior and timing weights just chosen
    for m, r in best_blend.items():
        if r != "trained":
            set_prior_weight(models.heads[Method(m)].lingunet, float(r))
    for m, d in best_timing.items():
        set_timing_weight(models.heads[Method(m)], d)
    ot = Method.OURS_TEMPORAL
    fits = (class_weights or spatial_prior) and ot in run and _has_prior(models.heads[ot])
    if fits:
        parts = [_fit_tour(ing, models.heads[ot], ot) for ing in ingested]
        ours = [m for m in (Method.OURS, ot) if isinstance(models.heads.get(m), Pipeline)]
    if fits and class_weights:
        fit = fit_class_weights(ingested, models, ot, thresholds, parts=parts)
        out["class_weights"] = fit
        best[ot.value] = fit["threshold"]
        for m in ours:
            set_class_weights(models.heads[m], fit["class_weights"])
    if fits and spatial_prior:
        fit = fit_spatial_prior(ingested, models, ot, thresholds, parts=parts)
        out["spatial_prior"] = fit
        best[ot.value] = fit["threshold"]
        for m in ours:
            set_spatial_prior(models.heads[m], fit["spatial_prior"])
    if fits and Method.OURS in run:  # Ours answers from the same map: its threshold again
        got: dict[float, list[float]] = {}
        for ing in ingested:
            for t, per in _sweep_topdown(ing, models, [Method.OURS], cfg, timer,
                                         thresholds).items():  # fmt: skip
                got.setdefault(t, []).extend(per[Method.OURS])
        v = {f"{t:g}": round(float(np.mean(x)), 4) for t, x in got.items()}
        out["iou_ours_class_weights"] = v
        best[Method.OURS.value] = float(max(v, key=lambda k: (v[k], tie(k))))
    ego: dict[Method, dict[float, list[float]]] = {}
    for ing in ingested:
        for t, per in _sweep_egocentric(ing, models, run, cfg, timer, thresholds,
                                        progress).items():  # fmt: skip
            for m, v in per.items():
                ego.setdefault(m, {}).setdefault(t, []).extend(v)
    ego_table = {m.value: {f"{t:g}": round(float(np.mean(v)), 4) if v else 0.0
                           for t, v in by_t.items()} for m, by_t in ego.items()}  # fmt: skip
    out["iou_egocentric"] = ego_table
    out["best_egocentric"] = {m: float(max(v, key=lambda k: (v[k], tie(k))))
                              for m, v in ego_table.items()}  # fmt: skip
    out["questions_egocentric"] = (len(next(iter(ego[run[0]].values())))
                                   if run and run[0] in ego else 0)  # fmt: skip
    return out


def write_prior_weights(weights: str | Path, best_blend: dict[str, float | str]) -> None:
    """Store each decoder-prior head's calibrated prior weight (`calibrate`'s ``best_blend``:
    a ratio to its own-logit weight, or "trained" to leave it) in its checkpoint."""
    d = Path(weights)
    files = {Method.OURS_TEMPORAL: d / CHECKPOINT_FILES["lingunet"]}
    files |= {m: d / sub / name for m, (sub, name) in HEAD_FILES.items()}
    for m, r in best_blend.items():
        if r == "trained":
            continue
        net = LingUNet.from_checkpoint(files[Method(m)])
        set_prior_weight(net, float(r))
        net.save_checkpoint(files[Method(m)])


def _update_pipeline_json(weights: str | Path, **fields: Any) -> None:
    """Set ``fields`` in the weights' ``pipeline.json``, when there is one."""
    path = Path(weights) / PIPELINE_FILE
    if path.is_file():
        path.write_text(json.dumps(json.loads(path.read_text()) | fields, indent=1))


def write_class_weights(weights: str | Path, fit: dict[str, Any] | None) -> None:
    """Store the fitted class weights (`calibrate`'s ``class_weights``, `fit_class_weights`)
    as ``class_weights`` in the weights' ``pipeline.json``."""
    if fit:
        _update_pipeline_json(weights, class_weights=list(fit["class_weights"]))


def write_spatial_prior(weights: str | Path, fit: dict[str, Any] | None) -> None:
    """Store the chosen spatial prior (`calibrate`'s ``spatial_prior``, `fit_spatial_prior`)
    as ``spatial_prior`` in the weights' ``pipeline.json``."""
    if fit:
        _update_pipeline_json(weights, spatial_prior=float(fit["spatial_prior"]))


def write_timing_weight(weights: str | Path, best_timing: dict[str, float]) -> None:
    """Store Ours+temporal's calibrated instance-timing weight (`calibrate`'s
    ``best_timing``) as ``instance_timing`` in the weights' ``pipeline.json``."""
    if "Ours+temporal" in best_timing:
        _update_pipeline_json(weights, instance_timing=best_timing["Ours+temporal"])


def write_thresholds(
    weights: str | Path, best: dict[str, float], egocentric: dict[str, float] | None = None
) -> None:
    """Store calibrated thresholds with the weights (`load_models` and `Pipeline` read them):
    ``best`` the top-down ones, ``egocentric`` those of the egocentric answers (`calibrate`'s
    ``best_egocentric``), Ours+temporal's also in ``pipeline.json``, where the service reads
    them."""
    d = Path(weights)
    path = d / THRESHOLDS_FILE
    old = json.loads(path.read_text()) if path.exists() else {}
    new = {**old, **best}
    if egocentric:
        new[EGOCENTRIC_KEY] = {**old.get(EGOCENTRIC_KEY, {}), **egocentric}
    path.write_text(json.dumps(new, indent=1) + "\n")
    if (d / PIPELINE_FILE).is_file():
        cfg = json.loads((d / PIPELINE_FILE).read_text())
        if "Ours+temporal" in best:
            cfg["answer_threshold"] = best["Ours+temporal"]
        if egocentric and "Ours+temporal" in egocentric:
            cfg["egocentric_threshold"] = egocentric["Ours+temporal"]
        (d / PIPELINE_FILE).write_text(json.dumps(cfg, indent=1))


def write_calibration(weights: str | Path, result: dict[str, Any]) -> None:
    """Store everything `calibrate` fitted (``result``) with the weights: the thresholds, the
    decoder-prior, timing and class weights and the spatial prior."""
    write_thresholds(weights, result["best"], result.get("best_egocentric"))
    write_prior_weights(weights, result.get("best_blend", {}))
    write_timing_weight(weights, result.get("best_timing", {}))
    write_class_weights(weights, result.get("class_weights"))
    write_spatial_prior(weights, result.get("spatial_prior"))
