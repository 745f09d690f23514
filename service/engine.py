"""The memory engine: what the service needs of the models, implemented with `models.Pipeline`.

A tour's state is a `models.SceneMemory`. The service never mutates a state it has published:
`ingest` works on a `clone`, so questions keep reading the previous state meanwhile.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import torch

from models.encoder import EncoderConfig
from models.memory import MemoryConfig, SceneMemory
from models.pipeline import CHECKPOINT_FILES, PIPELINE_FILE, Frames, Pipeline
from service.settings import ModelPreset, Settings
from storage.conventions import MapGeometry
from storage.tourfile import TourFrame

__all__ = ["MemoryEngine", "WeightsMissing", "missing_weights"]

log = logging.getLogger(__name__)

_TINY_ENCODER = EncoderConfig(widths=(8, 16, 32, 64), stem_width=8, feat_dim=16)
_TINY_MEMORY = MemoryConfig(feat_dim=16, mem_dim=16, decoder_widths=(16,))
_TINY_LINGUNET_WIDTH = 8


class WeightsMissing(FileNotFoundError):
    """No trained weights at ``path`` (``missing`` says what is not there), and untrained
    models were not allowed (`Settings.allow_untrained`)."""

    def __init__(self, path: Path, missing: str) -> None:
        self.path, self.missing = path, missing
        super().__init__(f"no trained weights in {path}: {missing}; give the folder that holds "
                         f"them (--weights-dir), or allow untrained models (--allow-untrained)")


def missing_weights(weights_dir: Path) -> str | None:
    """What a folder lacks to hold trained weights (`Pipeline.from_dir`'s files), as a phrase;
    None when it has them all."""
    if not weights_dir.exists():
        return "the folder does not exist"
    if not weights_dir.is_dir():
        return "it is not a folder"
    names = [PIPELINE_FILE, *CHECKPOINT_FILES.values()]
    absent = [n for n in names if not (weights_dir / n).is_file()]
    if len(absent) == len(names):
        return f"it holds none of {', '.join(names)}"
    if absent:
        return f"{', '.join(absent)} missing (a weights folder holds {', '.join(names)})"
    return None


def _fingerprint(pipeline: Pipeline) -> str:
    """12 hex digits of sha256 over the pipeline config, every module's config and every
    weight (an encoder whose features project at another resolution, ``feat_upsample``, has
    the same weights but makes other memories)."""
    h = hashlib.sha256(json.dumps(dataclasses.asdict(pipeline.cfg), sort_keys=True).encode())
    for module in (pipeline.encoder, pipeline.memory_model, pipeline.lingunet,
                   pipeline.question_encoder):  # fmt: skip
        cfg = getattr(module, "config", None)
        if dataclasses.is_dataclass(cfg):
            h.update(json.dumps(dataclasses.asdict(cfg), sort_keys=True).encode())
        for name, t in module.state_dict().items():
            h.update(name.encode())
            h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()[:12]


def _frames(batch: list[TourFrame]) -> Frames:
    """Stack TourFrames of one camera into `Frames` tensors."""
    rgb = torch.from_numpy(np.stack([f.rgb for f in batch]))  # (T, H, W, 3) uint8
    rgb = rgb.permute(0, 3, 1, 2).float().div_(255.0)  # (T, 3, H, W) in [0, 1]
    depth = torch.from_numpy(np.stack([f.depth_m for f in batch]))[:, None]  # (T, 1, H, W)
    c2w = torch.from_numpy(np.stack([f.c2w for f in batch]))  # (T, 4, 4) float64
    return Frames(rgb, depth, c2w, batch[0].intr)


class MemoryEngine:
    """`Pipeline` behind the few calls the service makes; ``version`` names the weights."""

    def __init__(self, pipeline: Pipeline, version: str) -> None:
        self.pipeline = pipeline
        self.version = version

    @classmethod
    def from_settings(cls, settings: Settings) -> MemoryEngine:
        """Trained weights from ``settings.weights_dir``; without them `WeightsMissing`, or
        untrained models (with a warning) where ``settings.allow_untrained``."""
        wdir = settings.weights_dir
        missing = missing_weights(wdir)
        if missing is None:
            pipeline = Pipeline.from_dir(wdir)
            version = f"{wdir.name}-{_fingerprint(pipeline)}"
            log.info("loaded weights from %s (model %s)", wdir, version)
            return cls(pipeline, version)
        if not settings.allow_untrained:
            raise WeightsMissing(wdir, missing)
        if settings.random_init_preset is ModelPreset.TINY:
            pipeline = Pipeline.random_init(_TINY_ENCODER, _TINY_MEMORY, _TINY_LINGUNET_WIDTH,
                                            seed=settings.random_init_seed)  # fmt: skip
        else:
            pipeline = Pipeline.random_init(seed=settings.random_init_seed)
        version = f"random-init-{_fingerprint(pipeline)}"
        log.warning("no trained weights at %s (%s); answers are untrained (model %s)", wdir,
                    missing, version)  # fmt: skip
        return cls(pipeline, version)

    # -- states ---------------------------------------------------------------------------
    def new_state(self) -> SceneMemory:
        return self.pipeline.new_state()

    @staticmethod
    def clone(state: SceneMemory) -> SceneMemory:
        return state.copy()  # with the height gate's tops (a part once started with none)

    @staticmethod
    def nbytes(state: SceneMemory) -> int:
        parts = (state.features, state.observed, state.temporal.bits, state.top_mm,
                 state.evidence)  # fmt: skip
        return sum(x.numel() * x.element_size() for x in parts if x is not None)

    def save(self, state: SceneMemory, path: Path) -> None:
        state.save(path, quant=self.pipeline.cfg.memory_quant)

    @staticmethod
    def load(path: Path) -> SceneMemory:
        return SceneMemory.load(path)

    # -- stages ---------------------------------------------------------------------------
    def ingest(self, state: SceneMemory, frames: Iterable[TourFrame], batch: int = 16) -> int:
        """Add frames (in order) to ``state`` in place, ``batch`` at a time; returns how many."""
        n = 0
        pending: list[TourFrame] = []
        for frame in frames:
            if pending and (frame.intr != pending[0].intr or len(pending) >= batch):
                self.pipeline.update_memory(state, _frames(pending))
                pending = []
            pending.append(frame)
            n += 1
        if pending:
            self.pipeline.update_memory(state, _frames(pending))
        return n

    def prepare_answers(self, state: SceneMemory) -> None:
        """`Pipeline.prepare_answers`: what all questions about ``state`` share, computed now."""
        self.pipeline.prepare_answers(state)

    def answer(self, state: SceneMemory, questions: list[str]) -> np.ndarray:
        """(Q, rows, cols) float32 answer probabilities, one pass over the memory for all."""
        return self.pipeline.answer_many(state, questions).float().numpy()

    @torch.no_grad()
    def semantic_map(self, state: SceneMemory) -> np.ndarray:
        """(rows, cols) uint8 predicted class ids, 0 (void) where never observed."""
        mm = self.pipeline.memory_model
        logits = mm.decode(mm.decoder_input(state).to(self.pipeline.device))[0]  # (K, rows, cols)
        classes = logits.argmax(0).to(torch.uint8).cpu()
        return (classes * state.observed_map().cpu()).numpy()

    def egocentric(self, mask: np.ndarray, frame: TourFrame, geom: MapGeometry) -> np.ndarray:
        """(H, W) bool: the pixels of ``frame`` whose cell is in ``mask (rows, cols)``."""
        return self.pipeline.egocentric_mask(
            torch.from_numpy(mask), torch.from_numpy(frame.depth_m), frame.intr,
            torch.from_numpy(frame.c2w), geom,
        ).numpy()  # fmt: skip

    @staticmethod
    def seen_frames(state: SceneMemory, cells: np.ndarray) -> tuple[int, int] | None:
        """(first, last) frame index at which any of the flat ``cells`` was observed, at the
        temporal state's bin resolution (exact while the tour has at most n_bins frames)."""
        t = state.temporal
        if t.n_frames == 0 or cells.size == 0:
            return None
        bits = t.bits[torch.from_numpy(cells)].numpy()  # (n, n_bins/8) uint8
        any_bin = np.unpackbits(np.bitwise_or.reduce(bits, axis=0), bitorder="little")
        on = np.flatnonzero(any_bin)  # bins seen, bin 8*i + j = bit j of byte i
        if on.size == 0:
            return None
        w = 1 << t.shift
        return int(on[0]) * w, min(int(on[-1]) * w + w - 1, t.n_frames - 1)
