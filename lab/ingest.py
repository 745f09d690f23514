"""One pass over a tour's frames for every method of Table 1 (`_ingest_tour`): the shared
encoder once a frame, the scene memory, the EgoBuffer chunks stitched by pose and the EgoSemSeg
map; `EvalConfig` says how the methods are run and scored.
"""

from __future__ import annotations

import dataclasses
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

from lab._evalmodels import (
    EGOBUFFER_MODES,
    Method,
    Models,
)
from lab.metrics import (
    answer_pixels,
)
from models.baselines import EgoBuffer, EgoSemSegMap, egobuffer_feats, stitch_chunks
from models.memory import SceneMemory
from models.pipeline import (
    Frames,
    Pipeline,
)
from models.pose_noise import PoseNoise
from models.question import QuestionEncoder
from storage.conventions import MapGeometry
from storage.tourfile import (
    COLOR_TOPIC,
    GroundTruth,
    TourFrame,
    read_frames,
    read_ground_truth,
    read_summary,
)

Progress = Callable[[str, int, int], None]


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
