"""The methods' top-down answers from an ingested tour (`_topdown_outputs`): answer
probabilities per question, the decoder prior and timing weights they are read with, and the
binary answers at a threshold.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lab._evalmodels import (
    Method,
    Models,
)
from lab.ingest import EvalConfig, _Ingested, _Timer
from lab.metrics import (
    to_grid,
)
from models.baselines import LangOnly
from models.lingunet import LingUNet, decoder_prior_logits
from models.memory import SceneMemory
from models.pipeline import (
    Pipeline,
    blended_map,
)
from models.question import parse_question
from models.temporal import N_SEGMENTS
from storage.conventions import category_id
from storage.tourfile import (
    GroundTruth,
)


def _has_prior(head: Any) -> bool:
    """An Ours head whose LingUNet blends in the decoder prior."""
    return isinstance(head, Pipeline) and head.lingunet.config.decoder_prior


def set_prior_weight(net: LingUNet, ratio: float) -> torch.Tensor:
    """Set a decoder-prior LingUNet's prior weight b to ``ratio`` times its own-logit weight a
    (`LingUNetConfig.decoder_prior`); returns the blend before."""
    before = net.prior_mix.detach().clone()
    with torch.no_grad():
        net.prior_mix[1] = ratio * net.prior_mix[0]
    return before


def set_timing_weight(pipe: Pipeline, weight: float) -> None:
    """Set a pipeline's ``instance_timing`` (`models.instances`); the weight applies at answer
    time, and `Pipeline._answer_encoding` keys its cache on whether the timing is used."""
    pipe.cfg = dataclasses.replace(pipe.cfg, instance_timing=float(weight))


def _map_input(pipe: Pipeline, state: SceneMemory, temporal: Callable) -> torch.Tensor:
    """`Pipeline.memory_input` with the temporal channels computed once for all methods."""
    x = state.feature_map()  # (1, mem_dim, R, Cc)
    parts = [x]
    if pipe.cfg.use_temporal:
        parts.append(temporal(pipe.cfg.n_segments))  # (1, S, R, Cc)
    if pipe.cfg.semantic_input:
        mm = pipe.memory_model
        parts.append(mm.class_probs(mm.decoder_input(state), state.observed_map()))  # (1, K, R, Cc)
    return torch.cat(parts, dim=1)


def _answer_probs(
    net: LingUNet | LangOnly,
    x: torch.Tensor,
    q: torch.Tensor,
    observed: torch.Tensor,
    batch: int,
    prior: torch.Tensor | None = None,
    timing: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> torch.Tensor:
    """`Pipeline.answer_many` on a ready input, ``batch`` questions a call: x (1, C, R, Cc),
    q (Q, q_dim) [, the LingUNet's decoder priors (Q, R, Cc)] [, the instance timing: its
    logits (Q, R, Cc) from the probabilities without it, `Pipeline.timing_logits`] -> (Q, R,
    Cc) probabilities, 0 on unobserved cells."""
    part = (lambda i: (prior[i : i + batch],)) if prior is not None else (lambda i: ())
    logits = torch.cat([net.answer_batch(x, q[i : i + batch], *part(i))
                        for i in range(0, len(q), batch)])  # fmt: skip
    obs = observed.to(logits.dtype)
    if timing is not None:
        logits = logits + timing(torch.sigmoid(logits) * obs)
    return torch.sigmoid(logits) * obs


@dataclass
class _Output:
    """A method's answers before any threshold: probabilities (Q, R, Cc) on the memory's grid
    (``on_memory``) or on the ground-truth grid, or masks (``binary``) on the latter."""

    values: Any
    binary: bool = False
    on_memory: bool = True
    threshold: float = 0.5  # the method's own (calibrated) threshold
    ego_threshold: float | None = None  # its egocentric answers' (None: ``threshold``)


def _topdown_outputs(
    ing: _Ingested, models: Models, methods: Sequence[Method], cfg: EvalConfig, timer: _Timer
) -> dict[Method, _Output]:
    """Each method's top-down answers before thresholding (`_binarise` makes them masks)."""
    assert models.ingest is not None
    state, gt, texts, q_emb = ing.state, ing.gt, ing.texts, ing.q_emb
    semseg, stitched = ing.semseg, ing.stitched
    cats = [parse_question(t).category for t in texts]
    observed = state.observed_map()  # (R, Cc) on the memory's grid
    temporal = functools.cache(state.temporal_map)  # (1, S, R, Cc), slow: once per tour
    # (1, K, R, Cc) class probabilities, 0 unobserved: SMNetDecoder's map, the heads' priors
    decoded = functools.cache(
        lambda: models.ingest.memory_model.class_probs(
            models.ingest.memory_model.decoder_input(state), observed
        )
    )
    labels = functools.cache(lambda: decoded()[0].argmax(0) * observed)  # (R, Cc), 0 unobserved

    # (1, K, R, Cc) the map a head with these (``evidence_weight``, ``class_weights``) answers
    # from, the decoder run once
    head_map = functools.cache(lambda w: blended_map(decoded, state, w[0], class_weights=w[1]))
    log_odds = functools.cache(lambda w: decoder_prior_logits(head_map(w)))  # (K, R, Cc)
    head_labels = functools.cache(lambda w: head_map(w)[0].argmax(0) * observed)  # (R, Cc)
    if Method.LANG_ONLY in methods or Method.OURS_TEMPORAL in methods:
        with timer.time("shared"):
            temporal(N_SEGMENTS)
    out: dict[Method, _Output] = {}
    for m in methods:
        thr = cfg.threshold if cfg.threshold is not None else models.thresholds.get(m, 0.5)
        ego = (cfg.egocentric_threshold if cfg.egocentric_threshold is not None
               else thr if cfg.threshold is not None
               else models.egocentric_thresholds.get(m))  # fmt: skip
        with timer.time(m):
            head = models.heads[m]
            if m in (Method.OURS, Method.OURS_TEMPORAL) and cfg.fast:
                probs = torch.cat([head.answer_many(state, texts[i : i + 8])
                                   for i in range(0, len(texts), 8)])  # fmt: skip
                out[m] = _Output(probs, threshold=thr, ego_threshold=ego)
            elif m in (Method.OURS, Method.OURS_TEMPORAL):
                w = (head.cfg.evidence_weight, head.cfg.class_weights)
                prior = head.answer_priors(log_odds(w), texts)  # None without a decoder prior
                timing = (functools.partial(head.timing_logits, state, texts, head_labels(w),
                                            None) if head.uses_timing else None)  # fmt: skip
                probs = _answer_probs(
                    head.lingunet,
                    _map_input(head, state, temporal),
                    q_emb[m],
                    observed,
                    cfg.question_batch,
                    prior,
                    timing,
                )
                out[m] = _Output(probs, threshold=thr, ego_threshold=ego)
            elif m is Method.LANG_ONLY:
                x = temporal(head[0].config.n_segments)  # (1, S, R, Cc)
                probs = _answer_probs(head[0], x, q_emb[m], observed, cfg.question_batch)
                out[m] = _Output(probs, threshold=thr, ego_threshold=ego)
            elif m is Method.SMNET_DECODER:  # `smnet_decoder_answer`, the decoder run once
                ids = np.array([category_id(c) for c in cats])[:, None, None]  # (Q, 1, 1)
                pred = to_grid(labels().numpy()[None] == ids, state.geom, gt.geom)
                out[m] = _Output(pred, binary=True, on_memory=False)
            elif m is Method.EGO_SEMSEG:
                assert semseg is not None  # made on the ground-truth grid
                pred = np.stack([semseg.answer(c).numpy() for c in cats])
                out[m] = _Output(pred, binary=True, on_memory=False)
            else:
                out[m] = _Output(stitched[m], on_memory=False, threshold=thr, ego_threshold=ego)
    return out


def _binarise(
    got: _Output, threshold: float | None, state: SceneMemory, gt: GroundTruth
) -> np.ndarray:
    """(Q, rows, cols) bool answers on the ground-truth grid, observed cells only, at
    ``threshold`` (None: the method's own)."""
    thr = got.threshold if threshold is None else threshold
    pred = got.values if got.binary else (got.values >= thr).numpy()
    if got.on_memory:
        pred = to_grid(pred, state.geom, gt.geom)
    return pred.astype(bool) & gt.observed_map
