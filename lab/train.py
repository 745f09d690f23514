"""``emqa train``: the whole recipe, stage by stage, from tours the repo generates.

Stages (each resumable: its state is saved every few minutes under ``OUT/.train/``):

1. ``encoder``: RedNet-style RGB-D encoder, 13-class egocentric segmentation, pixel-wise CE.
2. ``memory``: SMNet GRU + decoder on 20-step short tours with 250x250 crops, encoder frozen,
   CE masked by the observed cells against the ground-truth top-down map; after
   ``MEMORY_DECODER_FROM_MINUTES`` the GRU is frozen and the decoder alone trains on memories
   built once, of short tours and of the qa stage's longer windows.
   ``context`` (optional, not in ``all``: measured worse on whole val tours, docs/models.md):
   the memory decoder gains its top-down context branch (`models.memory.ContextBranch`, zero
   at first, so it starts as the memory stage's decoder) and trains with it on the same kind of
   memories, the GRU frozen (so the qa heads, which read the GRU states, keep their inputs;
   they read the decoded map through their decoder prior). ``height`` (optional, likewise):
   the memory decoder gains the height input (`MemoryConfig.height_input`, each cell's highest
   point above the floor) and trains with it the same way.
3. ``qa``: LingUNet + question LSTM on the short tours' questions, focal loss (gamma 2), Adam
   lr 2e-4, weight decay 4e-4, gradient accumulation 4 (the appendix); three heads trained side by
   side on the same memories: Ours+temporal, Ours (no temporal channels) and LangOnly. After
   ``QA_LONG_FROM_MINUTES``, three steps in four go to longer windows (100-400 steps on
   320-512-cell crops), closer to the whole tours the heads answer about in service. The two
   memory-based heads are LingUNets with global context (`models.lingunet`).

Each stage is a module of its own (`lab.train_encoder`, `lab.train_memory` with ``context`` and
``height``, `lab.train_qa`, `lab.train_egobuffer`); `lab._stage` holds what they share (the
resumable budget, the house stream).

Data: ``DATA/train/*.mcap`` (and ``DATA/val/*.mcap`` for the figures), made by
``emqa sim dataset``. Output: a weights folder that ``Pipeline.from_dir`` loads, plus ``ours/``
and ``langonly/`` for the evaluator, and ``train_log.json`` with what each stage measured.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import time
from collections.abc import Callable
from pathlib import Path

from lab._stage import Budget
from lab.train_egobuffer import train_egobuffer
from lab.train_encoder import train_encoder
from lab.train_memory import train_context, train_height, train_memory
from lab.train_qa import train_qa
from models.device import resolve_device
from models.encoder import RGBDEncoder
from storage.conventions import PAPER_NUM_CLASSES

__all__ = ["STAGES", "train"]

log = logging.getLogger(__name__)


# what ``--stage all`` runs, in order; ``context`` runs by name only
STAGES = ("encoder", "memory", "qa", "egobuffer")


def _set_feat_upsample(path: Path, factor: int, record: dict, say: Callable[[str], None]) -> None:
    """The encoder checkpoint at ``path`` with ``feat_upsample`` = ``factor`` (its tensors
    unchanged); noted in the training record's encoder entry."""
    if factor not in (1, 2, 4):
        raise ValueError(f"feat_upsample must be 1, 2 or 4, not {factor}")
    encoder = RGBDEncoder.from_checkpoint(path)
    if encoder.config.feat_upsample != factor:
        say(f"encoder: features projected at {factor}x the network's resolution "
            f"(was {encoder.config.feat_upsample}x)")  # fmt: skip
        encoder.config = dataclasses.replace(encoder.config, feat_upsample=factor)
        encoder.save_checkpoint(path)
    record.setdefault("encoder", {})["feat_upsample"] = factor


def train(
    data: str | Path,
    out: str | Path,
    stages: list[str],
    minutes: dict[str, float | Budget],
    say: Callable[[str], None] = log.info,
    restart: bool = False,
    pose_noise: str = "none",
    encoder_recolour: float = 0.0,
    encoder_height: bool = False,
    feat_upsample: int | None = None,
    encoder_init: str | Path | None = None,
    encoder_lr: float = 2e-3,
    device: str = "cpu",
    num_classes: int = PAPER_NUM_CLASSES,
) -> dict:
    """Run ``stages`` in order; a stage whose output exists is skipped unless ``restart``.
    ``pose_noise`` (`models.pose_noise`): the memory, qa and egobuffer stages build memories
    from noisy poses (the paper's retraining study); the labels stay exact.
    ``encoder_init`` (an encoder checkpoint): the encoder stage fine-tunes it, at the peak
    learning rate ``encoder_lr``, instead of training a new one.
    ``feat_upsample`` (None: the encoder's own, 2 for a new one): the encoder's features are
    projected at this many times the network's resolution (4: the frame's full 320x240),
    written into ``encoder.safetensors``'s config before the later stages (the encoder's
    weights do not depend on it; the memory and the heads do, so retrain them).
    ``num_classes``: a new encoder's classes, void included (13: the paper's categories; 31:
    every category of `storage.conventions`, for tours made with ``--categories all``); the
    later stages take the encoder's.
    ``device`` (`models.device.resolve_device`'s forms): where the encoder stage trains; the
    other stages train on the CPU (said when it is another device), their checkpoints the same
    wherever they were made."""
    dev = resolve_device(device)
    data, out = Path(data), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log_path = out / "train_log.json"
    record = json.loads(log_path.read_text()) if log_path.exists() else {}
    outputs = {
        "encoder": "encoder.safetensors",
        "memory": "memory.safetensors",
        "context": "memory.safetensors",
        "height": "memory.safetensors",
        "qa": "lingunet.safetensors",
        "egobuffer": "egobuffer-attn/egobuffer.safetensors",
    }
    fns = {
        "encoder": train_encoder,
        "memory": train_memory,
        "context": train_context,
        "height": train_height,
        "qa": train_qa,
        "egobuffer": train_egobuffer,
    }
    if feat_upsample is not None and (out / outputs["encoder"]).exists():
        _set_feat_upsample(out / outputs["encoder"], feat_upsample, record, say)
    for stage in stages:
        if (out / outputs[stage]).exists() and not restart and stage in record:
            say(f"{stage}: already trained ({out / outputs[stage]}), skipped")
            continue
        if restart:
            (out / ".train" / f"{stage}.pt").unlink(missing_ok=True)
        t0 = time.time()
        extra = {"pose_noise": pose_noise}
        if stage == "encoder":
            init = None if encoder_init is None else Path(encoder_init)
            extra = {"recolour": encoder_recolour, "height_input": encoder_height,
                     "lr": encoder_lr, "init": init, "device": dev,
                     "num_classes": num_classes}  # fmt: skip
        elif dev.type != "cpu":
            say(f"{stage}: on the CPU (only the encoder stage trains on {dev})")
        result = fns[stage](data, out, minutes[stage], say, **extra)
        if stage != "encoder":
            result["pose_noise"] = pose_noise
        result["data"] = str(data)
        result["wall_s"] = round(time.time() - t0, 1)
        record[stage] = result
        if stage == "encoder" and feat_upsample is not None:
            _set_feat_upsample(out / outputs["encoder"], feat_upsample, record, say)
        elif stage != "encoder":
            result["feat_upsample"] = record.get("encoder", {}).get("feat_upsample", 2)
        if stage == "memory":  # its memory.safetensors replaced the grown decoders'
            record.pop("context", None)
            record.pop("height", None)
        log_path.write_text(json.dumps(record, indent=1) + "\n")
    return record
