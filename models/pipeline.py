"""The stages composed for the service and the evaluator: encode, project, update, answer.

A tour's state is a `SceneMemory`; `Pipeline.update_memory` takes frames in any batching (the
encoder runs in batches of ``encode_batch``, the GRU frame by frame), growing the map to cover
what the frames see, so a whole tour in one call equals frame-by-frame calls. `Pipeline.answer`
runs the question encoder and the LingUNet on the memory (+ temporal channels) and gives answer
probabilities per cell, zero on cells never observed; `egocentric_mask` carries a top-down answer
to a frame's pixels.

A pipeline runs on one device (``Pipeline(..., device=)``, `Pipeline.to`; `models.device`
resolves the ``--device`` setting): its modules, the memories it makes (`new_state`) and the
frames it reads (`prepare_frames` moves each batch there, once) live on it, and
`update_memory` takes a memory there (`memory_on`). Answers read a memory on either device
(on the CPU, what the questions share is moved once per memory version: the service publishes
CPU copies, which the masks, the time bins and the files read) and come back on the CPU.
Memories are saved from CPU copies (`SceneMemory.save`), so one made on one device loads on
another.

Frames wider than ``PipelineConfig.working_width`` are read at that width (`prepare_frames`):
colour averaged over each block of pixels, depth sampled (never mixed across holes), the
intrinsics scaled with them. The shipped models were trained on 320x240 renders, and a
320-pixel-wide frame already resolves the answers' 2 cm cells at the tours' distances: a
640x480 sensor frame costs 4x the encoder and the projection for no finer answer.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from models._checkpoint import config_from_dict
from models.encoder import EncoderConfig, RGBDEncoder
from models.instances import timing_penalty
from models.lingunet import LingUNet, LingUNetConfig, decoder_prior_logits
from models.memory import (
    GROW_BLOCK_CELLS,
    MemoryConfig,
    SceneMemory,
    SceneMemoryModel,
    quantise_probs,
)
from models.projection import (
    MAX_ABOVE_CAMERA_M,
    Projection,
    frame_points,
    lift,
    project,
)
from models.question import (
    VOCAB,
    VOCAB_12,
    QuestionConfig,
    QuestionEncoder,
    QuestionType,
    parse_question,
    question_category_ids,
)
from models.temporal import N_SEGMENTS, TemporalState
from storage.conventions import (
    CELL_M,
    PAPER_NUM_CLASSES,
    Intrinsics,
    MapGeometry,
    categories_for,
)

__all__ = [
    "CudaPrecision",
    "Frames",
    "OutputSpace",
    "Pipeline",
    "PipelineConfig",
    "blended_map",
    "egocentric_lookup",
    "native_bf16",
    "reweigh_classes",
]

# The fast answer path works on the observed cells' bounding box grown by this margin (beyond
# the LingUNet's reach into unobserved, all-zero memory), its corner on the 2**levels lattice so
# the strided convs see the same grid as on the whole map.
ANSWER_MARGIN_CELLS = 32
QUESTION_CACHE_SIZE = 4096  # question embeddings kept (64 floats each)

CHECKPOINT_FILES = {
    "encoder": "encoder.safetensors",
    "memory_model": "memory.safetensors",
    "lingunet": "lingunet.safetensors",
    "question_encoder": "question.safetensors",
}
PIPELINE_FILE = "pipeline.json"


_BF16_FLAGS = frozenset({"avx512_bf16", "amx_bf16", "bf16"})  # /proc/cpuinfo's (x86, ARM)


@functools.cache
def native_bf16() -> bool:
    """Whether this CPU computes bf16 natively (AVX512-BF16 or AMX): the fast path's and the
    training's autocast. Elsewhere bf16 is emulated and slower than fp32: an answer 11x (a
    2-core AVX2 EPYC: 30 questions on a 450x400 map, 10.0 against 0.85 s); on a 2-core AVX-512
    Xeon without BF16, the encoder 1.5x a frame, an answer 1.45x and an encoder training step
    1.35x (docs/performance.md), so fp32 is kept there. On Linux the CPU's flags decide (oneDNN's
    `_is_mkldnn_bf16_supported` also says yes for plain AVX-512, where it emulates bf16);
    elsewhere oneDNN's answer. ``EMQA_BF16=0|1`` overrides the check."""
    forced = os.environ.get("EMQA_BF16")
    if forced in ("0", "1"):
        return forced == "1"
    flags = _cpu_flags()
    if flags is not None:
        return bool(flags & _BF16_FLAGS)
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):
        return False


def _cpu_flags(path: str = "/proc/cpuinfo") -> frozenset[str] | None:
    """The first CPU's feature flags as the Linux kernel lists them (x86 kernels on a "flags"
    line, ARM ones on a "Features" line); None where there is no such file (not Linux) or no
    such line."""
    try:
        with open(path, encoding="utf-8", errors="replace") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() in ("flags", "Features"):
                    return frozenset(value.split())
    except OSError:
        return None
    return None


class OutputSpace(StrEnum):
    TOPDOWN = "topdown"
    EGOCENTRIC = "egocentric"


class CudaPrecision(StrEnum):
    """The fast path's autocast on a CUDA device (`Pipeline.cuda_precision`; the CPU's is
    chosen by `native_bf16`). ``fp32``: none, the reference's arithmetic with the fast path's
    caching and cropping."""

    BF16 = "bf16"
    FP16 = "fp16"
    FP32 = "fp32"


_CUDA_DTYPES = {CudaPrecision.BF16: torch.bfloat16, CudaPrecision.FP16: torch.float16}


@dataclass(frozen=True)
class PipelineConfig:
    """use_temporal: feed the 20 temporal channels to the LingUNet ("Ours+temporal");
    max_depth_m: depth beyond it is ignored (None: keep all); grow_block_cells: map growth step."""

    use_temporal: bool = True
    n_segments: int = N_SEGMENTS
    temporal_bins: int = 256
    max_depth_m: float | None = 10.0
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M
    grow_block_cells: int = GROW_BLOCK_CELLS
    cell_m: float = CELL_M
    encode_batch: int = 8
    memory_quant: int = 127  # GRU states on the int8 grid: 1 byte a channel on disk, exactly
    answer_threshold: float = 0.5  # calibrated on val by `emqa train` (the qa stage)
    # a cell's memory is updated only by points at most this far below the highest it has
    # seen (`SceneMemoryModel.update`); None: by every point (SMNet)
    height_gate_m: float | None = None
    # the LingUNet also reads the memory decoder's class probabilities (after the memory and
    # temporal channels; `SceneMemoryModel.class_probs`)
    semantic_input: bool = False
    # weight of `models.instances.timing_penalty` in a first / last answer's logit (0: off);
    # read only with the temporal features (Ours+temporal), picked by `emqa calibrate`
    instance_timing: float = 0.0
    # an instance is a first / last candidate only with at least this fraction of the largest
    # candidate's answer mass (`models.instances.timing_penalty`; 0: every instance big enough)
    instance_min_mass: float = 0.0
    # the threshold of egocentric answers (the top-down probabilities at it carried into the
    # frames); None: ``answer_threshold``. Picked by `emqa calibrate` on val egocentric answers
    egocentric_threshold: float | None = None
    # test-time mirroring: the encoder also reads each frame mirrored left to right, and its
    # logits and features are the mean of the two (the second mirrored back); twice the
    # encoder's cost a frame (`Pipeline.segment_and_encode`)
    encoder_flip: bool = False
    # the class evidence's share in the top-down semantic map the answers read (the decoder
    # prior's log-odds and the instance timing's instances): that map is
    # (1 - w) * the memory decoder's + w * `SceneMemory.evidence_probs`. 0: the decoder's alone
    # and memories keep no evidence; 1: the evidence alone, the decoder not run to answer.
    # Memories made without evidence answer from the decoder's map whatever it is
    evidence_weight: float = 0.0
    # per-class weights of that map (void first, then `CATEGORIES`), each cell's weighted
    # probabilities renormalised to sum to 1: a re-weighting of the classes' priors that trades
    # the classes' cells against each other (a weight under 1 for void makes the map claim more
    # cells for objects). Empty: none. Fitted by `emqa calibrate`
    # (`lab.calibrate`)
    class_weights: tuple[float, ...] = ()
    # the decoder prior's weight on spatial questions, as a multiple of its weight on first /
    # last ones (`Pipeline.answer_priors`): a spatial question's answer is every cell of its
    # category, which the decoded map says, while a first / last one is one instance of them,
    # which the head and the timing choose. Fitted by `emqa calibrate --spatial-prior`
    # (`lab.calibrate`); not shipped (1): the multiple that val chose lowered held-out IoU
    # (docs/models.md)
    spatial_prior: float = 1.0
    # frames wider than this many pixels are read at this width, the height in proportion
    # (`Pipeline.prepare_frames`; module docstring); None: at the sensor's resolution
    working_width: int | None = 320
    # an encoder with the height input reads each pixel's height as if its camera rode this
    # high above the floor (the world's z = 0): the pixel's world z less this, where it was
    # trained on z less its camera's, always 1.5 m up. None: above the frame's own camera
    # (a camera held higher or lower then shifts every height the encoder sees)
    encoder_camera_height_m: float | None = None

    @property
    def egocentric_answer_threshold(self) -> float:
        t = self.egocentric_threshold
        return self.answer_threshold if t is None else t

    def working_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) at which frames of ``width`` x ``height`` pixels are read: the
        same, or ``working_width`` wide and the height scaled with it (rounded, at least 1)."""
        w = self.working_width
        if w is None or width <= w:
            return width, height
        return w, max(1, round(height * w / width))

    def head_channels(self, mem_dim: int, num_classes: int) -> int:
        """The LingUNet's input channels: memory [+ temporal] [+ classes]."""
        return (mem_dim + (self.n_segments if self.use_temporal else 0)
                + (num_classes if self.semantic_input else 0))  # fmt: skip


@dataclass(frozen=True)
class Frames:
    """Posed RGB-D frames: rgb (T, 3, H, W) float in [0, 1]; depth_m (T, 1, H, W) metres
    (0 = invalid); c2w (T, 4, 4) camera-to-world; intr for H x W."""

    rgb: torch.Tensor
    depth_m: torch.Tensor
    c2w: torch.Tensor
    intr: Intrinsics

    def __len__(self) -> int:
        return self.rgb.shape[0]

    def slice(self, lo: int, hi: int) -> Frames:
        return Frames(self.rgb[lo:hi], self.depth_m[lo:hi], self.c2w[lo:hi], self.intr)

    def resized(self, width: int, height: int) -> Frames:
        """The frames at ``width`` x ``height`` (smaller): colour averaged over each source
        block (``area``), depth the source pixel at ``floor(i * scale)`` (``nearest``: a hole
        never mixes into valid depth) with the intrinsics that make each kept depth pixel's ray
        its own (exact for whole scales, 640x480 -> 320x240: ``fx / 2``, ``cx / 2``)."""
        h0, w0 = self.rgb.shape[-2:]
        if (width, height) == (w0, h0):
            return self
        if width > w0 or height > h0:
            raise ValueError(f"frames of {w0}x{h0} are not made larger ({width}x{height})")
        sx, sy = w0 / width, h0 / height
        i = self.intr
        intr = Intrinsics(i.fx / sx, i.fy / sy, i.cx / sx, i.cy / sy, width, height)
        rgb = F.interpolate(self.rgb, size=(height, width), mode="area")
        depth = F.interpolate(self.depth_m, size=(height, width), mode="nearest")
        return Frames(rgb, depth, self.c2w, intr)

    def to(self, device: torch.device, non_blocking: bool = False) -> Frames:
        """The frames' tensors on ``device`` (itself when they are there)."""
        if self.rgb.device == device and self.depth_m.device == device:
            return self
        return Frames(self.rgb.to(device, non_blocking=non_blocking),
                      self.depth_m.to(device, non_blocking=non_blocking),
                      self.c2w.to(device, non_blocking=non_blocking), self.intr)  # fmt: skip


def blended_map(
    decoded: Callable[[], torch.Tensor],
    state: SceneMemory,
    weight: float,
    box: tuple[int, int, int, int] | None = None,
    class_weights: Sequence[float] = (),
    device: torch.device | None = None,
) -> torch.Tensor:
    """(1, K, rows, cols) ``(1 - weight) * decoded() + weight * state.evidence_probs(box)``,
    the map the answers read (`PipelineConfig.evidence_weight`); ``decoded()``, the decoder's
    class probabilities on the same cells, is called only when its share is not 0, and alone
    for a memory without evidence. With ``class_weights`` (K,) each cell's probabilities are
    multiplied by them and renormalised (`reweigh_classes`). ``device``: where ``decoded()``
    is (the evidence moved there; None: the memory's)."""
    if weight <= 0 or state.evidence is None:
        m = decoded()
    else:
        ev = state.evidence_probs(box)
        ev = ev if device is None else ev.to(device)
        m = ev if weight >= 1 else (1 - weight) * decoded() + weight * ev
    return reweigh_classes(m, class_weights) if len(class_weights) else m


def spatial_questions(questions: Sequence[str], device: torch.device | str = "cpu") -> torch.Tensor:
    """(Q,) bool on ``device``: which questions are spatial (not first / last ones)."""
    return torch.tensor([parse_question(q).type is QuestionType.SPATIAL for q in questions],
                        dtype=torch.bool, device=device)  # fmt: skip


def reweigh_classes(probs: torch.Tensor, class_weights: Sequence[float]) -> torch.Tensor:
    """(1, K, rows, cols) class probabilities times ``class_weights`` (K,), renormalised to
    sum to 1 in each cell; cells that were all 0 (unobserved) stay 0."""
    k = probs.shape[1]
    if len(class_weights) != k:
        raise ValueError(f"class_weights has {len(class_weights)} values for a map of {k} classes")
    w = torch.tensor(class_weights, dtype=probs.dtype, device=probs.device)
    if (w <= 0).any():
        raise ValueError(f"class_weights must be positive, got {list(class_weights)}")
    x = probs * w[:, None, None]
    return x / x.sum(1, keepdim=True).clamp_min(torch.finfo(x.dtype).tiny)


def egocentric_lookup(
    topdown: torch.Tensor,
    depth_m: torch.Tensor,
    intr: Intrinsics,
    c2w: torch.Tensor | np.ndarray,
    geom: MapGeometry,
    max_above_camera_m: float = MAX_ABOVE_CAMERA_M,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A top-down map's value at each pixel's cell.

    topdown: (rows, cols); depth_m: (H, W) metres; c2w: (4, 4). Returns (values (H, W),
    valid (H, W) bool): valid where the depth is valid, the point not more than
    ``max_above_camera_m`` above the camera (those were never projected) and inside the map;
    values are 0 elsewhere.
    """
    h, w = depth_m.shape
    d = depth_m.reshape(1, 1, h, w)  # (1, 1, H, W)
    pts = frame_points(d, intr, torch.as_tensor(c2w, dtype=torch.float64))[0]  # (H*W, 3)
    cam_z = float(np.asarray(c2w, dtype=np.float64)[2, 3])
    col = torch.floor((pts[:, 0] - geom.origin_x) / geom.cell_m)
    row = torch.floor((pts[:, 1] - geom.origin_y) / geom.cell_m)
    ok = torch.isfinite(d.reshape(-1)) & (d.reshape(-1) > 0)
    ok &= pts[:, 2] <= cam_z + max_above_camera_m
    ok &= (row >= 0) & (row < geom.rows) & (col >= 0) & (col < geom.cols)
    flat = row.clamp(0, max(geom.rows - 1, 0)).long() * geom.cols
    flat += col.clamp(0, max(geom.cols - 1, 0)).long()
    vals = topdown.reshape(-1)[flat.clamp(max=max(topdown.numel() - 1, 0))]  # (H*W,)
    vals = torch.where(ok.to(vals.device), vals, torch.zeros_like(vals))
    return vals.reshape(h, w), ok.reshape(h, w)  # (H, W) each


class Pipeline:
    """Encoder + memory model + LingUNet + question encoder, in eval mode, on one device (see
    module doc)."""

    fast: bool  # the fast path is on (`set_fast`)
    categories = property(lambda s: categories_for(s.memory_model.config.num_classes))  # known
    device: torch.device  # where the modules, the memories and the frames live (`to`)
    cuda_precision: CudaPrecision  # the fast path's autocast on CUDA

    def __init__(
        self,
        encoder: RGBDEncoder,
        memory_model: SceneMemoryModel,
        lingunet: LingUNet,
        question_encoder: QuestionEncoder,
        cfg: PipelineConfig | None = None,
        device: torch.device | str = "cpu",
        cuda_precision: CudaPrecision | str = CudaPrecision.BF16,
    ) -> None:
        """``device``: where to run (the modules are moved there); ``cuda_precision``: the
        fast path's autocast when that is a CUDA device."""
        self.cfg = cfg = cfg or PipelineConfig()
        mem = memory_model.config
        if encoder.config.feat_dim != mem.feat_dim:
            raise ValueError(f"encoder gives {encoder.config.feat_dim}-d features, memory takes "
                             f"{mem.feat_dim}")  # fmt: skip
        want = cfg.head_channels(mem.mem_dim, mem.num_classes)
        if lingunet.config.in_channels != want:
            raise ValueError(f"lingunet takes {lingunet.config.in_channels} channels, memory "
                             f"gives {want}")  # fmt: skip
        if lingunet.config.q_dim != question_encoder.config.hidden_dim:
            raise ValueError("lingunet q_dim != question encoder hidden_dim")
        cw = cfg.class_weights
        if cw and (len(cw) != mem.num_classes or min(cw) <= 0):
            raise ValueError(f"class_weights must be {mem.num_classes} positive numbers (void "
                             f"first), got {list(cw)}")  # fmt: skip
        if not cfg.spatial_prior >= 0:  # NaN too
            raise ValueError(f"spatial_prior must be a number >= 0, got {cfg.spatial_prior}")
        if cfg.working_width is not None and cfg.working_width < 1:
            raise ValueError(f"working_width must be a width >= 1 or None, got "
                             f"{cfg.working_width}")  # fmt: skip
        self.encoder = encoder.eval()
        self.memory_model = memory_model.eval()
        self.lingunet = lingunet.eval()
        self.question_encoder = question_encoder.eval()
        self._q_cache: dict[str, torch.Tensor] = {}  # text -> embedding (insertion-ordered)
        self.cuda_precision = CudaPrecision(cuda_precision)
        self.to(device)
        self.set_fast(True)

    def to(self, device: torch.device | str) -> Pipeline:
        """Move the modules to ``device`` (memories made after it live there too; a memory
        made before is moved by loading its file with ``device``); returns self."""
        self.device = torch.device(device)
        for m in (self.encoder, self.memory_model, self.lingunet, self.question_encoder):
            m.to(self.device)
        self._q_cache.clear()  # embeddings on the old device
        return self

    def set_fast(self, fast: bool) -> Pipeline:
        """The fast path (default): bf16 autocast (where the CPU computes bf16 natively,
        `native_bf16`; fp32 elsewhere) and channels_last for the encoder and the LingUNet, the
        LingUNet's question-independent encoder cached per memory version, and only the
        observed part of the map decoded. ``False``: the plain reference path (fp32,
        the whole map through the LingUNet for each call), for `emqa bench` and comparisons."""
        self.fast = fast
        fmt = torch.channels_last if fast else torch.contiguous_format
        self.encoder.to(memory_format=fmt)
        self.lingunet.to(memory_format=fmt)
        return self

    @property
    def autocast_dtype(self) -> torch.dtype:
        """The fast path's arithmetic: bf16 on a CPU that computes it natively
        (`native_bf16`), ``cuda_precision`` on CUDA, float32 elsewhere and on the reference."""
        if not self.fast:
            return torch.float32
        if self.device.type == "cuda":
            return _CUDA_DTYPES.get(self.cuda_precision, torch.float32)
        return torch.bfloat16 if native_bf16() else torch.float32

    def _autocast(self) -> torch.autocast:
        dtype = self.autocast_dtype
        kind = "cuda" if self.device.type == "cuda" else "cpu"
        if dtype == torch.float32:
            return torch.autocast(kind, enabled=False)
        return torch.autocast(kind, dtype=dtype)

    def _decode_autocast(self) -> contextlib.AbstractContextManager:
        """Around the LingUNet's tap decoder, which works in its encoding's dtype with the
        CPU's autocast off (`LingUNet._decode_taps`): on CUDA autocast stays off there too."""
        return self._autocast() if self.device.type != "cuda" else contextlib.nullcontext()

    # -- building -------------------------------------------------------------------------
    @classmethod
    def random_init(
        cls,
        encoder_cfg: EncoderConfig | None = None,
        memory_cfg: MemoryConfig | None = None,
        lingunet_width: int = 32,
        cfg: PipelineConfig | None = None,
        seed: int = 0,
        device: torch.device | str = "cpu",
    ) -> Pipeline:
        """Untrained modules with consistent sizes (tests, benchmarks); initialised on the
        CPU (the same weights whatever the device), then moved to ``device``."""
        cfg = cfg or PipelineConfig()
        torch.manual_seed(seed)
        enc = RGBDEncoder(encoder_cfg or EncoderConfig())
        mcfg = memory_cfg or MemoryConfig(feat_dim=enc.config.feat_dim)
        in_ch = cfg.head_channels(mcfg.mem_dim, mcfg.num_classes)
        lcfg = LingUNetConfig(in_channels=in_ch, width=lingunet_width, head_dim=lingunet_width)
        # the words of the categories the memory knows: the paper's 12 need the shipped
        # vocabulary alone (and draw the same weights as before the vocabulary grew)
        n_words = VOCAB_12 if mcfg.num_classes == PAPER_NUM_CLASSES else len(VOCAB)
        question = QuestionEncoder(QuestionConfig(vocab_size=n_words))
        return cls(enc, SceneMemoryModel(mcfg), LingUNet(lcfg), question, cfg,
                   device=device)  # fmt: skip

    @classmethod
    def from_dir(
        cls, weights_dir: str | Path, device: torch.device | str = "cpu",
        cuda_precision: CudaPrecision | str = CudaPrecision.BF16,
    ) -> Pipeline:  # fmt: skip
        """Load ``pipeline.json`` and the four checkpoints written by `save_dir`, their
        weights read straight onto ``device``."""
        d = Path(weights_dir)
        cfg = config_from_dict(PipelineConfig, json.loads((d / PIPELINE_FILE).read_text()))
        dev = torch.device(device)
        return cls(
            RGBDEncoder.from_checkpoint(d / CHECKPOINT_FILES["encoder"], dev),
            SceneMemoryModel.from_checkpoint(d / CHECKPOINT_FILES["memory_model"], dev),
            LingUNet.from_checkpoint(d / CHECKPOINT_FILES["lingunet"], dev),
            QuestionEncoder.from_checkpoint(d / CHECKPOINT_FILES["question_encoder"], dev),
            cfg, device=dev, cuda_precision=cuda_precision,
        )  # fmt: skip

    def save_dir(self, weights_dir: str | Path) -> None:
        d = Path(weights_dir)
        d.mkdir(parents=True, exist_ok=True)
        for attr, name in CHECKPOINT_FILES.items():
            getattr(self, attr).save_checkpoint(d / name)
        (d / PIPELINE_FILE).write_text(json.dumps(dataclasses.asdict(self.cfg), indent=1))

    # -- stages ---------------------------------------------------------------------------
    def new_state(self, device: str | torch.device | None = None) -> SceneMemory:
        """An empty tour memory (0 x 0 cells on the lattice of world (0, 0)) on ``device``,
        by default the pipeline's."""
        geom = MapGeometry(0.0, 0.0, self.cfg.cell_m, 0, 0)
        classes = self.memory_model.config.num_classes if self.cfg.evidence_weight > 0 else 0
        return SceneMemory.create(self.memory_model.config.mem_dim, geom, self.cfg.temporal_bins,
                                  self.device if device is None else device,
                                  classes)  # fmt: skip

    def prepare_frames(self, frames: Frames) -> Frames:
        """``frames`` as the models read them: at the working resolution
        (`PipelineConfig.working_size`, `Frames.resized`) and on the pipeline's device, in one
        copy per batch (on a GPU resized there: a CPU's resizing would cost more than the
        copy). `update_memory` does it; callers of `encode_for_memory` and `add_encoded` do
        it first. Frames already prepared are returned as they are."""
        h, w = frames.rgb.shape[-2:]
        size = self.cfg.working_size(w, h)
        if self.device.type == "cuda":
            frames = frames.to(self.device, non_blocking=True)
        return frames.resized(*size).to(self.device)

    @property
    def feat_upsample(self) -> int:
        """What `project` is told of the features `encode_for_memory` gives: the encoder's
        ``feat_upsample`` (the features come before it; only the winning pixels are
        interpolated)."""
        return self.encoder.config.feat_upsample

    def encode_for_memory(self, frames: Frames) -> tuple[torch.Tensor, torch.Tensor]:
        """`segment_and_encode` of frames as `update_memory` projects them: (seg_logits,
        feats (B, C, h, w) standing for their ``feat_upsample`` times finer map)."""
        return self.segment_and_encode(
            frames.rgb, frames.depth_m, frames.intr, frames.c2w, upsample=False
        )

    def encode(
        self, rgb: torch.Tensor, depth_m: torch.Tensor, intr: Intrinsics | None = None,
        c2w: torch.Tensor | None = None,
    ) -> torch.Tensor:  # fmt: skip
        """rgb (B, 3, H, W) in [0, 1], depth_m (B, 1, H, W) -> feats (B, feat_dim, h, w).
        ``intr`` and ``c2w`` (B, 4, 4): needed by an encoder with the height input."""
        return self.segment_and_encode(rgb, depth_m, intr, c2w)[1]

    def segment_and_encode(
        self, rgb: torch.Tensor, depth_m: torch.Tensor, intr: Intrinsics | None = None,
        c2w: torch.Tensor | None = None, upsample: bool = True,
    ) -> tuple[torch.Tensor, torch.Tensor]:  # fmt: skip
        """The encoder's (seg_logits (B, 13, H, W), feats (B, feat_dim, h, w)), float32,
        on the fast or the reference path (`encode`'s arguments); ``upsample`` False: the
        features before the encoder's ``feat_upsample`` (`encode_for_memory`)."""
        if self.encoder.config.height_input:
            if intr is None or c2w is None:
                raise ValueError("this encoder reads each pixel's height: pass intr and c2w")
            depth_m = self.encoder.depth_input(depth_m, intr, c2w)
            if self.cfg.encoder_camera_height_m is not None:
                depth_m = self._virtual_camera_height(depth_m, c2w)
        n = rgb.shape[0]
        if self.cfg.encoder_flip:  # the mirrored frames in the same batch (height included)
            rgb, depth_m = torch.cat([rgb, rgb.flip(-1)]), torch.cat([depth_m, depth_m.flip(-1)])
        if not self.fast:
            logits, feats = self.encoder(rgb, depth_m, upsample)
        else:
            cl = torch.channels_last
            rgb, depth_m = rgb.contiguous(memory_format=cl), depth_m.contiguous(memory_format=cl)
            with self._autocast():
                logits, feats = self.encoder(rgb, depth_m, upsample)
            logits = logits.float()
            # not upsampled, channels-last features go to `project`'s HWC gather as they are
            feats = feats.float().contiguous() if upsample else feats.float()
        if self.cfg.encoder_flip:
            logits = (logits[:n] + logits[n:].flip(-1)) / 2
            feats = (feats[:n] + feats[n:].flip(-1)) / 2
        return logits.contiguous(), feats

    def _virtual_camera_height(self, depth_m: torch.Tensor, c2w: torch.Tensor) -> torch.Tensor:
        """depth_m (B, 2, H, W): depth and height above the camera -> depth and height above
        a camera ``encoder_camera_height_m`` above the floor (0 where the depth is invalid)."""
        cam_z = torch.as_tensor(c2w, device=depth_m.device)[:, 2, 3].to(depth_m.dtype)  # (B,)
        shift = (cam_z - self.cfg.encoder_camera_height_m)[:, None, None]  # (B, 1, 1)
        valid = depth_m[:, 0] > 0
        height = torch.where(valid, depth_m[:, 1] + shift, 0.0)  # (B, H, W)
        return torch.stack([depth_m[:, 0], height], 1)

    def grow_and_project(
        self, state: SceneMemory, feats: torch.Tensor, frames: Frames
    ) -> Projection:
        """Grow ``state``'s map to hold every point of ``frames`` that `project` keeps, then
        project ``feats`` (the encoder's, at its ``feat_upsample``) onto it: the frames are
        lifted to the world once for both."""
        up = self.feat_upsample  # feats (b, C, h, w) stand for (b, C, up*h, up*w)
        h, w = (up * n for n in feats.shape[-2:])
        lifted = lift(frames.depth_m, frames.intr, frames.c2w, h, w, self.cfg.max_depth_m,
                      self.cfg.max_above_camera_m)  # fmt: skip
        ext = lifted.extent()
        if ext is not None:
            m = state.geom.cell_m  # one cell of margin against rounding at the edges
            state.grow_to_include(ext[0] - m, ext[1] - m, ext[2] + m, ext[3] + m,
                                  self.cfg.grow_block_cells)  # fmt: skip
        return project(feats, frames.depth_m, frames.intr, frames.c2w, state.geom,
                       self.cfg.max_depth_m, self.cfg.max_above_camera_m, up, lifted)  # fmt: skip

    def memory_on(
        self, state: SceneMemory, device: torch.device | str | None = None, copy: bool = False
    ) -> SceneMemory:
        """``state`` on ``device`` (by default the pipeline's): itself when it is there and
        not ``copy``, else a copy there (every tensor; the derived ``cache`` starts empty)."""
        dev = self.device if device is None else torch.device(device)
        if state.features.device == dev:
            return state.copy() if copy else state
        t, ev = state.temporal, state.evidence
        return SceneMemory(state.geom, state.features.to(dev), state.observed.to(dev),
                           TemporalState(t.bits.to(dev), t.shift, t.n_frames),
                           None if state.top_mm is None else state.top_mm.to(dev),
                           None if ev is None else ev.to(dev))  # fmt: skip

    @torch.no_grad()
    def update_memory(self, state: SceneMemory, frames: Frames) -> SceneMemory:
        """Add frames to a tour's memory (in place; returned for chaining); the frames on any
        device and at any resolution (`prepare_frames`), the memory on the pipeline's."""
        if state.features.device != self.device:
            raise ValueError(f"the memory is on {state.features.device}, the pipeline on "
                             f"{self.device}: move it there (memory_on)")  # fmt: skip
        for lo in range(0, len(frames), self.cfg.encode_batch):
            part = self.prepare_frames(frames.slice(lo, lo + self.cfg.encode_batch))
            self.add_encoded(state, part, *self.encode_for_memory(part))
        return state

    def add_encoded(
        self, state: SceneMemory, frames: Frames, logits: torch.Tensor, feats: torch.Tensor
    ) -> Projection:
        """The memory's part of `update_memory` for frames already encoded
        (`encode_for_memory`'s logits and features): grow, project, update the GRU states
        and, for a memory that keeps it, the class evidence. Returns the projection."""
        proj = self.grow_and_project(state, feats, frames)
        probs = None if state.evidence is None else quantise_probs(proj.at_winners(logits))
        self.memory_model.step(state, proj, self.cfg.memory_quant, self.cfg.height_gate_m, probs)
        return proj

    def memory_input(
        self, state: SceneMemory, box: tuple[int, int, int, int] | None = None
    ) -> torch.Tensor:
        """(1, mem_dim [+ n_segments] [+ classes], rows, cols): the LingUNet's input (``box =
        (r0, r1, c0, c1)``: those rows and columns only)."""
        if state.geom.rows == 0 or state.geom.cols == 0:
            raise ValueError("the memory is empty: no frame has been added")
        x = state.feature_map()
        if box is not None:
            x = x[..., box[0] : box[1], box[2] : box[3]]
        parts = [x.to(self.device)]
        if self.cfg.use_temporal:
            parts.append(state.temporal_map(self.cfg.n_segments, box).to(self.device))
        if self.cfg.semantic_input:  # bf16 on the fast path, as the LingUNet after it
            parts.append(self.class_probs(state, box))
        return torch.cat(parts, dim=1) if len(parts) > 1 else parts[0]

    def class_probs(
        self, state: SceneMemory, box: tuple[int, int, int, int] | None = None
    ) -> torch.Tensor:
        """(1, num_classes, rows, cols) the memory decoder's class probabilities, zero off the
        observed cells (``box``: those rows and columns only, as `memory_input`)."""
        x, obs = self.memory_model.decoder_input(state, box), state.observed_map()
        if box is not None:
            obs = obs[box[0] : box[1], box[2] : box[3]]
        with self._autocast():
            return self.memory_model.class_probs(x.to(self.device), obs.to(self.device))

    def answer_map(
        self, state: SceneMemory, box: tuple[int, int, int, int] | None = None
    ) -> torch.Tensor:
        """(1, num_classes, rows, cols) float32 the top-down semantic map the answers read
        (``evidence_weight``'s blend of the decoder's `class_probs` and the memory's class
        evidence; the decoder's alone for a memory without evidence), zero off the observed
        cells; ``box`` as `memory_input`."""
        return blended_map(lambda: self.class_probs(state, box).float(), state,
                           self.cfg.evidence_weight, box, self.cfg.class_weights,
                           self.device)  # fmt: skip

    def answer_priors(self, log_odds: torch.Tensor | None, questions: list[str]):
        """(Q, rows, cols) float32 each question's prior for a LingUNet with
        ``decoder_prior``: its category's row of ``log_odds`` (K, rows, cols),
        `decoder_prior_logits` of the decoded map, times ``spatial_prior`` for the spatial
        questions; None for a LingUNet without one."""
        if not self.lingunet.config.decoder_prior:
            return None
        if log_odds is None:
            raise ValueError("a LingUNet with a decoder prior needs the decoded map")
        prior = log_odds[question_category_ids(questions)].float()
        if self.cfg.spatial_prior != 1.0:
            scale = torch.where(spatial_questions(questions, prior.device),
                                self.cfg.spatial_prior, 1.0)  # fmt: skip
            prior = prior * scale[:, None, None]
        return prior

    @property
    def uses_timing(self) -> bool:
        """Whether answers add the instance timing (`models.instances`)."""
        return self.cfg.use_temporal and self.cfg.instance_timing != 0.0

    def timing_logits(
        self,
        state: SceneMemory,
        questions: list[str],
        labels: torch.Tensor,
        box: tuple[int, int, int, int] | None = None,
        probs: torch.Tensor | None = None,
    ) -> torch.Tensor | None:
        """(Q, rows, cols) float32 ``instance_timing`` times each question's
        `timing_penalty` (0 for spatial questions) on the decoded map ``labels`` (rows, cols)
        (the memory decoder's argmax, 0 off the observed cells; ``box``: its rows and columns,
        as `memory_input`), its candidates weighed by the answer probabilities ``probs``
        (Q, rows, cols) without the timing (`PipelineConfig.instance_min_mass`); None when
        this pipeline does not use the instance timing. Computed on the CPU (the instances
        are found there), returned on ``labels``' device."""
        if not self.uses_timing:
            return None
        g, t = state.geom, state.temporal
        r0, r1, c0, c1 = box or (0, g.rows, 0, g.cols)
        out = torch.zeros(len(questions), r1 - r0, c1 - c0)
        kinds = [parse_question(text).type for text in questions]
        if all(k is QuestionType.SPATIAL for k in kinds):  # spatial questions: no penalty
            return out.to(labels.device)
        bits = t.bits.reshape(g.rows, g.cols, -1)[r0:r1, c0:c1].cpu()
        lab = labels.cpu().numpy()
        cats = question_category_ids(questions).tolist()
        for i, (kind, cat) in enumerate(zip(kinds, cats, strict=True)):
            if kind is not QuestionType.SPATIAL:
                p = None if probs is None else probs[i].float().cpu().numpy()
                pen = timing_penalty(lab == cat, bits, t.shift, t.n_frames, kind, probs=p,
                                     min_mass=self.cfg.instance_min_mass)  # fmt: skip
                out[i] = torch.from_numpy(pen)
        return (out * self.cfg.instance_timing).to(labels.device)

    @torch.no_grad()
    def prepare_answers(self, state: SceneMemory) -> None:
        """Compute and keep in ``state.cache`` what every question about this version of the
        memory shares (the fast path's `_answer_encoding`), so that the first question after
        a memory change is answered as fast as the next ones (the service does it while idle
        after an ingest). The reference path keeps nothing: nothing to do."""
        if self.fast and state.geom.rows and state.geom.cols:
            self._answer_encoding(state)

    def _answer_encoding(self, state: SceneMemory):
        """(box, LingUNet encoder levels, observed crop, the decoded map's log-odds or None,
        its labels when the answers use the instance timing or None) for this version of the
        memory, computed once and kept in ``state.cache``; None when
        nothing was observed."""
        key = (state.temporal.n_frames, state.geom, self.fast, self.uses_timing,
               self.cfg.evidence_weight, self.cfg.class_weights, self.device,
               self.autocast_dtype)  # fmt: skip
        slot = ("answer", id(self.lingunet))  # pipelines sharing a memory keep their own
        hit = state.cache.get(slot)
        if hit is not None and hit[0] == key:
            return hit[1]
        g = state.geom
        obs = state.observed_map()
        rows, cols = torch.nonzero(obs.any(1))[:, 0], torch.nonzero(obs.any(0))[:, 0]
        if rows.numel() == 0:
            return None
        a, m = 2**self.lingunet.levels, ANSWER_MARGIN_CELLS
        r0, c0 = max(0, (int(rows[0]) - m) // a * a), max(0, (int(cols[0]) - m) // a * a)
        # the box's size a multiple of the lattice too (unless it meets the map's edge): the
        # half-resolution logits are then upsampled by exactly 2, as on the whole map
        r1 = min(g.rows, r0 + -(-(int(rows[-1]) + 1 + m - r0) // a) * a)
        c1 = min(g.cols, c0 + -(-(int(cols[-1]) + 1 + m - c0) // a) * a)
        box = (r0, r1, c0, c1)
        x = self.memory_input(state, box).contiguous(memory_format=torch.channels_last)
        with self._autocast():
            enc = self.lingunet.encode(x)
        odds, labels = None, None
        if self.lingunet.config.decoder_prior or self.uses_timing:
            decoded = self.answer_map(state, box)
        if self.lingunet.config.decoder_prior:  # kept as the encoding (bf16: 26 MB at 1000^2)
            odds = decoder_prior_logits(decoded).to(enc[0].dtype)
        crop = obs[box[0] : box[1], box[2] : box[3]].to(self.device)
        if self.uses_timing:  # the decoded map, 0 off the observed cells
            labels = decoded[0].argmax(0) * crop
        value = (box, enc, crop.float(), odds, labels)
        state.cache[slot] = (key, value)
        return value

    def _question_embeddings(self, questions: list[str]) -> torch.Tensor:
        """`QuestionEncoder.encode_texts`, each text's embedding kept (the weights are fixed;
        a service hears the same questions again and again): an LSTM call costs more than a
        small map's decoding."""
        cache = self._q_cache
        got = {t: cache[t] for t in questions if t in cache}
        missing = [t for t in dict.fromkeys(questions) if t not in got]
        if missing:
            for t, e in zip(missing, self.question_encoder.encode_texts(missing), strict=True):
                got[t] = e.clone()
                while cache and len(cache) >= QUESTION_CACHE_SIZE:
                    cache.pop(next(iter(cache)))  # the oldest
                cache[t] = got[t]
        return torch.stack([got[t] for t in questions])

    @torch.no_grad()
    def answer_many(self, state: SceneMemory, questions: list[str]) -> torch.Tensor:
        """(Q, rows, cols) float32 answer probabilities on the CPU, one memory encoding for
        all the questions (zero on never-observed cells)."""
        q = self._question_embeddings(questions)  # (Q, q_dim)
        if not self.fast:  # the reference: the whole map, fp32, nothing kept
            odds = None
            if self.lingunet.config.decoder_prior or self.uses_timing:
                decoded = self.answer_map(state)
            if self.lingunet.config.decoder_prior:
                odds = decoder_prior_logits(decoded)
            prior = self.answer_priors(odds, questions)
            logits = self.lingunet.answer_batch(self.memory_input(state), q, prior)
            seen = state.observed_map().to(self.device)
            obs = seen.to(logits.dtype)
            if self.uses_timing:
                labels = decoded[0].argmax(0) * seen
                probs = torch.sigmoid(logits) * obs
                logits = logits + self.timing_logits(state, questions, labels, probs=probs)
            return (torch.sigmoid(logits) * obs).cpu()  # (Q, rows, cols)
        g = state.geom
        if g.rows == 0 or g.cols == 0:
            raise ValueError("the memory is empty: no frame has been added")
        out = torch.zeros(len(questions), g.rows, g.cols)
        prep = self._answer_encoding(state)
        if prep is None:
            return out
        box, enc, obs, odds, labels = prep
        r0, r1, c0, c1 = box
        prior = self.answer_priors(odds, questions)
        with self._decode_autocast():
            logits = self.lingunet.decode(enc, q, (r1 - r0, c1 - c0), taps=True, prior=prior)
        logits = logits.float()
        if labels is not None:
            probs = torch.sigmoid(logits) * obs
            logits = logits + self.timing_logits(state, questions, labels, box, probs)
        out[:, r0:r1, c0:c1] = (torch.sigmoid(logits) * obs).cpu()
        return out

    def answer(
        self,
        state: SceneMemory,
        question_text: str,
        output: OutputSpace | str = OutputSpace.TOPDOWN,
        frame: tuple[torch.Tensor, Intrinsics, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        """Answer probabilities: (rows, cols) top-down, or for ``output="egocentric"`` (H, W) at
        the pixels of ``frame = (depth_m (H, W), intr, c2w (4, 4))``."""
        probs = self.answer_many(state, [question_text])[0]  # (rows, cols)
        if OutputSpace(output) is OutputSpace.TOPDOWN:
            return probs
        if frame is None:
            raise ValueError("an egocentric answer needs frame=(depth_m, intr, c2w)")
        depth_m, intr, c2w = frame
        return egocentric_lookup(probs, depth_m, intr, c2w, state.geom,
                                 self.cfg.max_above_camera_m)[0]  # fmt: skip

    @staticmethod
    def egocentric_mask(
        topdown_mask: torch.Tensor, depth_m: torch.Tensor, intr: Intrinsics,
        c2w: torch.Tensor | np.ndarray, geom: MapGeometry,
    ) -> torch.Tensor:  # fmt: skip
        """(H, W) bool: pixels whose cell is in ``topdown_mask (rows, cols)``; invalid depth,
        points above the ceiling cut-off and pixels outside the map are False."""
        vals, ok = egocentric_lookup(topdown_mask.to(torch.bool), depth_m, intr, c2w, geom)
        return vals & ok
