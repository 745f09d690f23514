"""The methods of Table 1 as `lab.evaluate` runs them: loaded from a weights folder, or
untrained at consistent sizes (tests, timing).

Weights layout (what the trainer writes): ``DIR/`` in `Pipeline.from_dir`'s layout is
"Ours+temporal" (and its encoder + memory model are shared by every method); ``DIR/ours/``
(``lingunet``, ``question``), ``DIR/langonly/`` (``langonly``, ``question``) and
``DIR/egobuffer-{avg,gru,attn}/`` (``egobuffer``, ``question``) hold the other heads, each with
its own question encoder. EgoSemSeg and SMNetDecoder need the encoder and memory only. A method
whose files are missing is skipped, the missing path its reason.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from enum import StrEnum
from pathlib import Path
from typing import Any

from models._checkpoint import config_from_dict
from models.baselines import EgoBuffer, EgoBufferConfig, EgoBufferMode, LangOnly, LangOnlyConfig
from models.encoder import EncoderConfig, RGBDEncoder
from models.lingunet import LingUNet, LingUNetConfig
from models.memory import MemoryConfig, SceneMemoryModel
from models.pipeline import CHECKPOINT_FILES, PIPELINE_FILE, Pipeline, PipelineConfig
from models.question import QuestionEncoder

__all__ = ["EGOBUFFER_MODES", "Method", "Models", "RandomSizes", "load_models"]


class Method(StrEnum):
    LANG_ONLY = "LangOnly"
    EGO_SEMSEG = "EgoSemSeg"
    SMNET_DECODER = "SMNetDecoder"
    EGOBUFFER_AVG = "EgoBuffer-Avg"
    EGOBUFFER_GRU = "EgoBuffer-GRU"
    EGOBUFFER_ATTN = "EgoBuffer-Attn"
    OURS = "Ours"
    OURS_TEMPORAL = "Ours+temporal"


EGOBUFFER_MODES = {
    Method.EGOBUFFER_AVG: EgoBufferMode.AVG,
    Method.EGOBUFFER_GRU: EgoBufferMode.GRU,
    Method.EGOBUFFER_ATTN: EgoBufferMode.ATTN,
}
HEAD_FILES = {  # method -> (folder under the weights dir, head checkpoint)
    Method.OURS: ("ours", "lingunet.safetensors"),
    Method.LANG_ONLY: ("langonly", "langonly.safetensors"),
    **{
        m: (f"egobuffer-{mode.value}", "egobuffer.safetensors")
        for m, mode in EGOBUFFER_MODES.items()
    },
}
QUESTION_FILE = CHECKPOINT_FILES["question_encoder"]
# method -> answer threshold calibrated on val, and under "egocentric" method -> the threshold
# of its egocentric answers (`lab.calibrate.calibrate`)
THRESHOLDS_FILE = "thresholds.json"
EGOCENTRIC_KEY = "egocentric"


@dataclass(frozen=True)
class RandomSizes:
    """Module sizes for ``random_init`` (tests, timing); memory None: the default for the
    encoder's feature size; width: LingUNet / LangOnly width; egobuffer's mode and feat_dim are
    set per method."""

    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    memory: MemoryConfig | None = None
    width: int = 32
    egobuffer: EgoBufferConfig = field(default_factory=EgoBufferConfig)
    seed: int = 0


@dataclass
class Models:
    """The methods' modules. ``ingest`` runs the shared encoder + memory (None: no encoder or
    memory weights, so nothing can run); ``heads`` maps a method to what answers for it (a
    `Pipeline` for Ours / Ours+temporal, ``(module, QuestionEncoder)`` for LangOnly and the
    EgoBuffers, None for EgoSemSeg / SMNetDecoder); ``skipped`` gives the others' reasons."""

    ingest: Pipeline | None
    heads: dict[Method, Any]
    skipped: dict[Method, str]
    thresholds: dict[Method, float] = field(default_factory=dict)  # calibrated (thresholds.json)
    egocentric_thresholds: dict[Method, float] = field(default_factory=dict)  # the same, egocentric


def _first_missing(paths: Iterable[Path]) -> str | None:
    missing = [p for p in paths if not p.is_file()]
    return f"no weights at {missing[0]}" if missing else None


def load_models(
    weights: str | Path | None, random_init: bool = False, sizes: RandomSizes | None = None
) -> Models:
    """The methods from a weights folder (module doc), or untrained ones of consistent sizes."""
    if random_init:
        return _random_models(sizes or RandomSizes())
    if weights is None:
        raise ValueError("give a weights folder or random_init=True")
    d = Path(weights)
    miss = _first_missing([d / CHECKPOINT_FILES["encoder"], d / CHECKPOINT_FILES["memory_model"]])
    if miss:
        return Models(None, {}, {m: miss for m in Method})
    enc = RGBDEncoder.from_checkpoint(d / CHECKPOINT_FILES["encoder"])
    mem = SceneMemoryModel.from_checkpoint(d / CHECKPOINT_FILES["memory_model"])
    cfg = PipelineConfig()
    if (d / PIPELINE_FILE).is_file():
        cfg = config_from_dict(PipelineConfig, json.loads((d / PIPELINE_FILE).read_text()))
    heads: dict[Method, Any] = {Method.EGO_SEMSEG: None, Method.SMNET_DECODER: None}
    skipped: dict[Method, str] = {}
    own = {
        Method.OURS_TEMPORAL: (d, CHECKPOINT_FILES["lingunet"]),
        **{m: (d / sub, name) for m, (sub, name) in HEAD_FILES.items()},
    }
    for method, (folder, name) in own.items():
        miss = _first_missing([folder / name, folder / QUESTION_FILE])
        if miss:
            skipped[method] = miss
            continue
        q = QuestionEncoder.from_checkpoint(folder / QUESTION_FILE)
        if method in (Method.OURS, Method.OURS_TEMPORAL):
            pcfg = replace(cfg, use_temporal=method is Method.OURS_TEMPORAL)
            heads[method] = Pipeline(enc, mem, LingUNet.from_checkpoint(folder / name), q, pcfg)
        elif method is Method.LANG_ONLY:
            heads[method] = (LangOnly.from_checkpoint(folder / name).eval(), q.eval())
        else:
            net = EgoBuffer.from_checkpoint(folder / name).eval()
            if (
                net.mode is not EGOBUFFER_MODES[method]
                or net.config.feat_dim != enc.config.feat_dim
            ):
                raise ValueError(
                    f"{folder / name} is a {net.mode.value} EgoBuffer on "
                    f"{net.config.feat_dim}-d features; {method} on "
                    f"{enc.config.feat_dim}-d features expected"
                )
            heads[method] = (net, q.eval())
    thresholds, ego = {}, {}
    if (d / THRESHOLDS_FILE).is_file():
        raw = json.loads((d / THRESHOLDS_FILE).read_text())
        ego = {Method(k): float(v) for k, v in raw.pop(EGOCENTRIC_KEY, {}).items()}
        thresholds = {Method(k): float(v) for k, v in raw.items()}
    return Models(_ingest_pipeline(heads, enc, mem, cfg), heads, skipped, thresholds, ego)


def _ingest_pipeline(
    heads: dict[Method, Any], enc: RGBDEncoder, mem: SceneMemoryModel, cfg: PipelineConfig
) -> Pipeline:
    """A pipeline around the shared encoder + memory; its LingUNet is only a placeholder when
    neither Ours model was loaded (ingesting never runs it)."""
    for m in (Method.OURS_TEMPORAL, Method.OURS):
        if m in heads:
            return heads[m]
    placeholder = LingUNet(LingUNetConfig(in_channels=mem.config.mem_dim, width=4, head_dim=4))
    return Pipeline(enc, mem, placeholder, QuestionEncoder(), replace(cfg, use_temporal=False))


def _random_models(sizes: RandomSizes) -> Models:
    w = sizes.width
    ours_t = Pipeline.random_init(
        sizes.encoder, sizes.memory, w, PipelineConfig(use_temporal=True), sizes.seed
    )
    enc, mem = ours_t.encoder, ours_t.memory_model
    lcfg = LingUNetConfig(in_channels=mem.config.mem_dim, width=w, head_dim=w)
    heads: dict[Method, Any] = {
        Method.OURS_TEMPORAL: ours_t,
        Method.OURS: Pipeline(
            enc, mem, LingUNet(lcfg), QuestionEncoder(), PipelineConfig(use_temporal=False)
        ),
        Method.LANG_ONLY: (
            LangOnly(LangOnlyConfig(width=w, head_dim=w)).eval(),
            QuestionEncoder().eval(),
        ),
        Method.EGO_SEMSEG: None,
        Method.SMNET_DECODER: None,
    }
    for m, mode in EGOBUFFER_MODES.items():
        ecfg = replace(sizes.egobuffer, mode=mode.value, feat_dim=enc.config.feat_dim)
        heads[m] = (EgoBuffer(ecfg).eval(), QuestionEncoder().eval())
    return Models(ours_t, heads, {})
