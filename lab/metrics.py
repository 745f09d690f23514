"""The paper's answer metrics (Sec. 6): IoU, precision and recall of binary answer masks.

`mask_scores` compares one predicted mask with its ground truth on the cells (or pixels) that
count; `summarise` averages per-question values and gives the standard error of the mean (Table
1's "mean ± s.e."). Empty masks: IoU is 1 when both are empty, precision 0 when nothing is
predicted, recall 0 when the ground truth is empty (generated questions never have one).

On a tour: `to_grid` moves a prediction made on another grid of the same lattice (the memory
grows on the lattice of world (0, 0); the ground truth has its own origin) onto the ground-truth
grid; `score_tour` scores every method's top-down answers against the answer instances' observed
cells, and carries them to the pixels of up to K frames per question (`EgoSampling`) for the
egocentric scores, averaged over those frames.
"""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from models.pipeline import egocentric_lookup
from models.projection import MAX_ABOVE_CAMERA_M
from storage.conventions import MapGeometry
from storage.tourfile import GroundTruth, TourFrame

__all__ = [
    "EgoSampling",
    "MaskScores",
    "QuestionScores",
    "answer_pixels",
    "mask_scores",
    "mean_sem",
    "pick_frames",
    "score_tour",
    "summarise",
    "to_grid",
]


@dataclass(frozen=True)
class MaskScores:
    """Fractions in [0, 1] for one predicted mask against its ground truth."""

    iou: float
    precision: float
    recall: float


def mask_scores(pred: np.ndarray, gt: np.ndarray, valid: np.ndarray | None = None) -> MaskScores:
    """IoU, precision and recall of boolean masks of one shape, counting only ``valid`` cells.

    IoU = |P ∩ G| / |P ∪ G| (1 if both are empty), precision = |P ∩ G| / |P| (0 if P is empty),
    recall = |P ∩ G| / |G| (0 if G is empty).
    """
    p, g = np.asarray(pred, bool), np.asarray(gt, bool)
    if p.shape != g.shape:
        raise ValueError(f"prediction {p.shape} and ground truth {g.shape} differ in shape")
    if valid is not None:
        v = np.asarray(valid, bool)
        if v.shape != p.shape:
            raise ValueError(f"valid mask {v.shape} differs from the masks' shape {p.shape}")
        p, g = p & v, g & v
    inter = int(np.count_nonzero(p & g))
    n_p, n_g = int(np.count_nonzero(p)), int(np.count_nonzero(g))
    union = n_p + n_g - inter
    return MaskScores(
        iou=inter / union if union else 1.0,
        precision=inter / n_p if n_p else 0.0,
        recall=inter / n_g if n_g else 0.0,
    )


def mean_sem(values: Sequence[float]) -> tuple[float, float]:
    """(mean, standard error of the mean = sample std (ddof 1) / sqrt(n)); (nan, nan) for no
    values, s.e. 0 for one."""
    x = np.asarray(values, np.float64)
    if x.size == 0:
        return math.nan, math.nan
    if x.size == 1:
        return float(x[0]), 0.0
    return float(x.mean()), float(x.std(ddof=1) / math.sqrt(x.size))


def summarise(scores: Sequence[MaskScores]) -> dict[str, float | int | None]:
    """``{"iou", "iou_sem", "recall", "recall_sem", "precision", "precision_sem", "n"}`` over
    per-question scores: means and standard errors, None (JSON null) where ``n`` is 0."""
    out: dict[str, float | int | None] = {}
    for name in ("iou", "recall", "precision"):
        mean, sem = mean_sem([getattr(s, name) for s in scores])
        out[name] = None if math.isnan(mean) else mean
        out[f"{name}_sem"] = None if math.isnan(sem) else sem
    out["n"] = len(scores)
    return out


# -- on a tour's ground-truth grid ------------------------------------------------------------
def to_grid(values: np.ndarray, src: MapGeometry, dst: MapGeometry) -> np.ndarray:
    """Move (..., src.rows, src.cols) per-cell values onto ``dst``'s cells (same lattice):
    cells of ``dst`` outside ``src`` get 0. Raises ValueError when the grids' cell sizes differ
    or their origins are not a whole number of cells apart."""
    if abs(src.cell_m - dst.cell_m) > 1e-9:
        raise ValueError(f"cell sizes differ: {src.cell_m} m and {dst.cell_m} m")
    dc = (src.origin_x - dst.origin_x) / dst.cell_m  # src column 0 lands on dst column dc
    dr = (src.origin_y - dst.origin_y) / dst.cell_m
    c0, r0 = round(dc), round(dr)
    if abs(dc - c0) > 1e-6 or abs(dr - r0) > 1e-6:
        raise ValueError(
            f"grids are not on one lattice: origins {src.origin_x, src.origin_y} "
            f"and {dst.origin_x, dst.origin_y} are ({dc}, {dr}) cells apart"
        )
    values = np.asarray(values)
    out = np.zeros((*values.shape[:-2], dst.rows, dst.cols), values.dtype)
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + src.rows, dst.rows), min(c0 + src.cols, dst.cols)
    if rs < re and cs < ce:
        out[..., rs:re, cs:ce] = values[..., rs - r0 : re - r0, cs - c0 : ce - c0]
    return out


@dataclass(frozen=True)
class QuestionScores:
    """One method on one question: its type, the top-down scores, when the question has
    egocentric frames the mean scores over them, and the category asked about."""

    type: str
    topdown: MaskScores
    egocentric: MaskScores | None
    category: str = ""


@dataclass(frozen=True)
class EgoSampling:
    """Egocentric frames of a question: up to ``frames`` (K), evenly spaced among the frames
    with at least ``min_pixels`` answer pixels."""

    frames: int = 10
    min_pixels: int = 50


def answer_pixels(instances: np.ndarray | None, answers: Sequence[np.ndarray]) -> np.ndarray:
    """(Q,) answer pixels of each question in a frame's (H, W) instance image (0 without one)."""
    if instances is None:
        return np.zeros(len(answers), np.int64)
    counts = np.bincount(instances.reshape(-1).astype(np.int64))
    return np.array([counts[a[a < len(counts)]].sum() for a in answers], np.int64)


def pick_frames(pixels: np.ndarray, sampling: EgoSampling) -> np.ndarray:
    """Frame indices for one question from its (T,) answer pixels per frame (`EgoSampling`)."""
    cand = np.flatnonzero(pixels >= sampling.min_pixels)
    if len(cand) <= sampling.frames:
        return cand
    return cand[np.unique(np.round(np.linspace(0, len(cand) - 1, sampling.frames)).astype(int))]


def score_tour(
    frames: Callable[[], Iterable[TourFrame]],
    gt: GroundTruth,
    preds: dict[str, np.ndarray],
    pixels: np.ndarray | None = None,
    sampling: EgoSampling | None = None,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
) -> dict[str, list[QuestionScores]]:
    """Score each method's (Q, gt.geom.rows, gt.geom.cols) bool answers to ``gt.questions``.

    Top-down: against the answer instances' cells, both restricted to ``gt.observed_map``.
    Egocentric: the top-down answer carried to each sampled frame's pixels (`egocentric_lookup`,
    invalid depth and points above the ceiling cut-off False) against the frame's answer
    instance pixels. ``frames()`` iterates the tour's frames (called once, or not at all when no
    question has egocentric frames); ``pixels`` (T, Q): answer pixels per frame, if the caller
    has counted them already (else counted in an extra pass).
    """
    sampling = sampling or EgoSampling()
    if gt.observed_map is None:
        raise ValueError("the ground truth has no observed_map: cannot score top-down answers")
    answers = [np.asarray(q["answer_instances"], np.int64) for q in gt.questions]
    n, shape = len(answers), (len(answers), gt.geom.rows, gt.geom.cols)
    for name, p in preds.items():
        if p.shape != shape:
            raise ValueError(f"{name}: predictions are {p.shape}, the ground truth is {shape}")
    observed = gt.observed_map.astype(bool)
    topdown = {name: [] for name in preds}
    for i, a in enumerate(answers):
        g = np.isin(gt.instance_map, a) & observed
        for name, p in preds.items():
            topdown[name].append(mask_scores(p[i], g, observed))
    if pixels is None:
        pixels = np.stack(
            [answer_pixels(f.instances, answers) for f in frames()] or [np.zeros(n, np.int64)]
        )
    by_frame: dict[int, list[int]] = defaultdict(list)
    for i in range(n):
        for f in pick_frames(pixels[:, i], sampling).tolist():
            by_frame[f].append(i)
    ego: dict[str, list[list[MaskScores]]] = {name: [[] for _ in range(n)] for name in preds}
    flat = {name: (p & observed).reshape(n, -1) for name, p in preds.items()}  # (Q, rows*cols)
    cells = torch.arange(gt.geom.rows * gt.geom.cols).reshape(gt.geom.rows, gt.geom.cols)
    left = len(by_frame)
    for k, frame in enumerate(frames()) if left else ():
        if k not in by_frame:
            continue
        cell, ok = egocentric_lookup(
            cells,
            torch.from_numpy(frame.depth_m),
            frame.intr,
            frame.c2w,
            gt.geom,
            max_above_camera_m,
        )
        cell, ok = cell.numpy(), ok.numpy()  # (H, W) flat GT cell of each pixel, valid
        for i in by_frame[k]:
            g = np.isin(frame.instances, answers[i])
            for name in preds:
                ego[name][i].append(mask_scores(flat[name][i][cell] & ok, g))
        left -= 1
        if left == 0:
            break
    return {
        name: [
            QuestionScores(q["type"], topdown[name][i], _mean(ego[name][i]), q.get("category", ""))
            for i, q in enumerate(gt.questions)
        ]
        for name in preds
    }


def _mean(scores: list[MaskScores]) -> MaskScores | None:
    if not scores:
        return None
    return MaskScores(
        *(float(np.mean([getattr(s, k) for s in scores])) for k in ("iou", "precision", "recall"))
    )
