"""Table 1 of the paper: every method on full held-out tours, scored in both output spaces.

One pass over a tour's frames feeds every method. The shared encoder runs once a frame: its
features update the scene memory (read by Ours, Ours+temporal, SMNetDecoder and, through the
temporal channels, LangOnly) and fill 20-frame EgoBuffer chunks (each chunk's 250 x 250 answer
map is stitched by pose as soon as the chunk is full); its segmentation logits update the
EgoSemSeg map. After the pass every method gives one binary top-down answer per question
(probability >= ``threshold`` for the learnt ones), moved onto the ground-truth grid: the memory
grows on the lattice of world (0, 0), the ground truth has its own origin, both on the same
2 cm lattice (`to_grid` checks it). Scores (`models.metrics`) count the tour's observed cells
only. Egocentric: per question up to ``ego_frames`` frames, evenly spaced among those showing at
least ``ego_min_pixels`` answer pixels, are read again and the top-down answer is carried to
their pixels (`egocentric_lookup`); per-frame scores are averaged per question.

The weights folder's layout and the untrained stand-ins are in `models._evalmodels`
(`load_models`); a method whose files are missing is reported as skipped.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import time
import zlib
from collections import defaultdict
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from models._evalmodels import (
    EGOBUFFER_MODES,
    EGOCENTRIC_KEY,
    HEAD_FILES,
    THRESHOLDS_FILE,
    Method,
    Models,
    RandomSizes,
    load_models,
)
from models.baselines import EgoBuffer, EgoSemSegMap, LangOnly, egobuffer_feats, stitch_chunks
from models.lingunet import LingUNet, decoder_prior_logits
from models.memory import SceneMemory
from models.metrics import (
    EgoSampling,
    QuestionScores,
    answer_pixels,
    mask_scores,
    mean_sem,
    score_tour,
    summarise,
    to_grid,
)
from models.pipeline import (
    CHECKPOINT_FILES,
    PIPELINE_FILE,
    Frames,
    Pipeline,
    blended_map,
    reweigh_classes,
    spatial_questions,
)
from models.pose_noise import PoseNoise
from models.question import QuestionEncoder, parse_question, question_category_ids
from models.temporal import N_SEGMENTS
from storage.conventions import MapGeometry, category_id
from storage.tourfile import (
    COLOR_TOPIC,
    GroundTruth,
    TourFrame,
    read_frames,
    read_ground_truth,
    read_summary,
)

__all__ = [
    "QUESTION_TYPES",
    "EvalConfig",
    "Method",
    "Models",
    "RandomSizes",
    "evaluate",
    "evaluate_tour",
    "format_table",
    "load_models",
    "tour_files",
]

log = logging.getLogger(__name__)
Progress = Callable[[str, int, int], None]
QUESTION_TYPES = ("spatial", "first", "last")


@dataclass(frozen=True)
class EvalConfig:
    """threshold: answer probability for a positive cell; ego_frames / ego_min_pixels: the
    egocentric frames per question (K) and the answer pixels a frame needs; chunk_steps:
    EgoBuffer chunk length; question_batch: questions per LingUNet call (bounds memory);
    pose_noise: `models.pose_noise.PoseNoise` text, applied to the poses the memory is built
    from (scoring and ground truth keep the exact poses)."""

    threshold: float | None = None  # None: each method's calibrated one (thresholds.json), or 0.5
    # egocentric answers: the top-down probabilities at this threshold carried into the frames
    # (None: ``threshold`` if given, else each method's calibrated egocentric one, else its own)
    egocentric_threshold: float | None = None
    fast: bool = False  # Ours / Ours+temporal through the service's fast path (bf16, cached)
    ego_frames: int = 10
    ego_min_pixels: int = 50
    chunk_steps: int = 20
    question_batch: int = 4
    pose_noise: str = "none"


# -- one tour -------------------------------------------------------------------------------
class _Timer:
    """Seconds spent per key (a method's name, or "shared")."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)

    @contextmanager
    def time(self, key: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[key] += time.perf_counter() - t0


def _question_encoder(head: Any) -> QuestionEncoder:
    return head.question_encoder if isinstance(head, Pipeline) else head[1]


CHANNELS_LAST = torch.channels_last


def _frames(batch: list[TourFrame]) -> Frames:
    """Tour frames as a channels-last `Frames` batch (what the channels-last encoder runs on)."""
    rgb = np.stack([f.rgb for f in batch])  # (B, H, W, 3) uint8
    depth = torch.from_numpy(np.stack([f.depth_m for f in batch]))[:, None].float()
    return Frames(
        rgb=(torch.from_numpy(rgb).permute(0, 3, 1, 2).float() / 255.0).contiguous(
            memory_format=CHANNELS_LAST
        ),  # (B, 3, H, W)
        depth_m=depth.contiguous(memory_format=CHANNELS_LAST),  # (B, 1, H, W)
        c2w=torch.from_numpy(np.stack([f.c2w for f in batch])),  # (B, 4, 4) float64
        intr=batch[0].intr,
    )


def _channels_last(models: Models) -> None:
    """The convolutional modules in channels-last layout: about 1.4x (encoder) and 2x
    (EgoBuffer decoders) faster on CPU, same results up to float rounding."""
    if models.ingest is not None:
        models.ingest.encoder.to(memory_format=CHANNELS_LAST)
    for m in EGOBUFFER_MODES:
        if m in models.heads:
            models.heads[m][0].to(memory_format=CHANNELS_LAST)


def _egobuffer_answers(net: EgoBuffer, feats: torch.Tensor, q: torch.Tensor) -> torch.Tensor:
    """Probabilities (Q, S, S) of one chunk feats (T, C, h, w) for questions q (Q, q_dim)."""
    return torch.sigmoid(net.answer_batch(feats, q))


def _ingest(pipe: Pipeline, state: SceneMemory, frames: Frames) -> tuple[torch.Tensor, ...]:
    """`Pipeline.update_memory` for one encoder batch, keeping the encoder's outputs:
    (seg_logits (B, K, H, W), feats (B, feat_dim, h, w) as `Pipeline.encode_for_memory`)."""
    logits, feats = pipe.encode_for_memory(frames)
    pipe.add_encoded(state, frames, logits, feats)
    return logits, feats


class _ChunkStitcher:
    """EgoBuffer answers for consecutive ``steps``-frame chunks, each stitched onto ``geom``
    (`stitch_chunks`: centred on the chunk's mean camera position, max on overlaps) as soon as
    the chunk is full; `finish` runs the last, shorter chunk."""

    def __init__(
        self,
        heads: dict[Method, tuple[EgoBuffer, torch.Tensor]],
        geom: MapGeometry,
        steps: int,
        timer: _Timer,
    ) -> None:
        self.heads, self.geom, self.steps, self.timer = heads, geom, steps, timer
        n_q = next(iter(heads.values()))[1].shape[0] if heads else 0
        self.maps = {m: torch.zeros(n_q, geom.rows, geom.cols) for m in heads}  # (Q, R, Cc)
        self.feats: list[torch.Tensor] = []  # (b, C, h, w) batches of the open chunk (2x)
        self.c2w: list[torch.Tensor] = []  # (b, 4, 4)

    def add(self, feats: torch.Tensor, c2w: torch.Tensor) -> None:
        """feats (b, C, h, w): the encoder's network features (`egobuffer_feats`)."""
        if not self.heads:
            return
        self.feats.append(egobuffer_feats(feats))
        self.c2w.append(c2w)
        while sum(len(f) for f in self.feats) >= self.steps:
            self._run(self.steps)

    def finish(self) -> dict[Method, torch.Tensor]:
        """(Q, rows, cols) answer probabilities per method."""
        if self.feats:
            self._run(sum(len(f) for f in self.feats))
        return self.maps

    def _run(self, n: int) -> None:
        feats, c2w = torch.cat(self.feats), torch.cat(self.c2w)  # (T', C, h, w), (T', 4, 4)
        self.feats = [feats[n:]] if len(feats) > n else []
        self.c2w = [c2w[n:]] if len(c2w) > n else []
        centre = c2w[:n, :2, 3].mean(0).numpy()[None]  # (1, 2) mean camera x, y
        for m, (net, q) in self.heads.items():
            with self.timer.time(m):
                probs = _egobuffer_answers(net, feats[:n], q)  # (Q, S, S)
                for i in range(len(probs)):
                    placed = stitch_chunks(probs[i : i + 1], centre, self.geom)  # (R, Cc)
                    torch.maximum(self.maps[m][i], placed, out=self.maps[m][i])


def _reporting(
    frames: Iterable[TourFrame], progress: Progress | None, label: str, total: int
) -> Iterator[TourFrame]:
    for k, frame in enumerate(frames):
        if progress is not None:
            progress(label, k + 1, max(total, k + 1))
        yield frame


@dataclass
class _Ingested:
    """One tour read once: its ground truth and questions, the shared memory built from its
    frames, and what the baselines gathered on the way (`_ingest_tour`)."""

    path: Path
    label: str
    gt: GroundTruth
    texts: list[str]
    answers: list[np.ndarray]
    q_emb: dict[Method, torch.Tensor]
    state: SceneMemory
    semseg: EgoSemSegMap | None
    stitched: dict[Method, torch.Tensor]
    pixels: np.ndarray  # (T, Q) answer pixels per frame, for the egocentric frames
    n_frames: int


@torch.no_grad()
def _ingest_tour(
    path: str | Path,
    models: Models,
    methods: Sequence[Method],
    cfg: EvalConfig,
    timer: _Timer,
    progress: Progress | None = None,
) -> _Ingested | None:
    """Read one tour file and build every method's memory of it; None when it asks nothing."""
    pipe = models.ingest
    if pipe is None:
        raise ValueError("no encoder / memory weights: nothing can be evaluated")
    gt = read_ground_truth(path)
    if gt is None or gt.observed_map is None:
        raise ValueError(f"{path} holds no ground truth (emqa.map and gt/observed_map)")
    if not gt.questions:
        return None
    texts = [q["question"] for q in gt.questions]
    answers = [np.asarray(q["answer_instances"], np.int64) for q in gt.questions]
    q_emb = {
        m: _question_encoder(models.heads[m]).encode_texts(texts)
        for m in methods
        if models.heads[m] is not None
    }
    n_frames = read_summary(path)["topics"].get(COLOR_TOPIC, {}).get("messages", 0)
    label = Path(path).stem

    state = pipe.new_state()
    semseg = EgoSemSegMap(gt.geom) if Method.EGO_SEMSEG in methods else None
    stitcher = _ChunkStitcher(
        {m: (models.heads[m][0], q_emb[m]) for m in methods if m in EGOBUFFER_MODES},
        gt.geom,
        cfg.chunk_steps,
        timer,
    )
    pixels: list[np.ndarray] = []  # per frame (Q,) answer pixels, for the egocentric frames

    def run_batch(batch: list[TourFrame]) -> None:
        frames = _frames(batch)
        with timer.time("shared"):
            logits, feats = _ingest(pipe, state, frames)
        if semseg is not None:
            with timer.time(Method.EGO_SEMSEG):
                s = logits.shape[-2] // (feats.shape[-2] * pipe.feat_upsample)  # the memory's
                semseg.update(
                    F.avg_pool2d(logits, s) if s > 1 else logits,
                    frames.depth_m,
                    frames.intr,
                    frames.c2w,
                )
        stitcher.add(feats, frames.c2w)

    noisy = PoseNoise.parse(cfg.pose_noise).stream(seed=zlib.crc32(label.encode()))
    batch: list[TourFrame] = []
    for frame in _reporting(read_frames(path), progress, f"{label} ingest", n_frames):
        pixels.append(answer_pixels(frame.instances, answers))
        batch.append(dataclasses.replace(frame, c2w=noisy(frame.c2w)))
        if len(batch) == pipe.cfg.encode_batch:
            run_batch(batch)
            batch = []
    if batch:
        run_batch(batch)
    return _Ingested(Path(path), label, gt, texts, answers, q_emb, state, semseg,
                     stitcher.finish(), np.stack(pixels), n_frames)  # fmt: skip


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
) -> list[Path]:
    """Tours of ``houses`` generated houses (seeds ``seed_base``, +1, ...) from ``split``'s
    furniture pool, written by `sim.world.write_tour` as ``cache_dir/SPLIT-SEED-FRAMES.mcap``;
    files already there are reused. ``world``: a `sim.world.WorldConfig` (default one)."""
    from sim.world import WorldConfig, write_tour  # the renderer only when tours are written

    cache = Path(cache_dir)
    cache.mkdir(parents=True, exist_ok=True)
    paths = []
    for k in range(houses):
        seed = seed_base + k
        path = cache / f"{split}-{seed:05d}-{max_frames if max_frames else 'all'}.mcap"
        if not path.is_file():
            log.info("writing %s", path)
            tmp = path.with_suffix(".mcap.tmp")
            report = _TourProgress(progress, f"{split} {seed} tour")
            try:
                write_tour(seed, tmp, split, world or WorldConfig(), max_frames, report)
            except BaseException:
                tmp.unlink(missing_ok=True)
                raise
            tmp.rename(path)
        paths.append(path)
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
    "wall_s"} or {"skipped": reason}}}``, metrics as `models.metrics.summarise` gives them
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


@torch.no_grad()
def calibrate(
    tours: Sequence[str | Path],
    weights: str | Path,
    thresholds: Sequence[float] = (0.05, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9),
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
    houses it did not pay, docs/models.md "Session 26"), its decoder prior's multiple on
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
    lines = [f"{result['houses']} houses, {result['questions']} questions", head, sub]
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
