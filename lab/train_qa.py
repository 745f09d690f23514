"""The ``qa`` stage: Ours+temporal, Ours and LangOnly heads trained side by side on the same
memories (focal loss, Adam, gradient accumulation), short tours first and longer windows later;
the answer thresholds calibrated on val, the answering settings written into pipeline.json.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

from lab._stage import (
    CROP,
    HEIGHT_GATE_M,
    QA_LONG_WINDOWS,
    SHORT_LEN,
    Budget,
    _autocast,
    _Stage,
)
from lab.data import HouseData, load_house, tour_files
from lab.metrics import mask_scores
from lab.train_memory import _build_memory, _short_tours, _window_inputs
from models.baselines import (
    LangOnly,
    LangOnlyConfig,
)
from models.encoder import RGBDEncoder
from models.lingunet import LingUNet, LingUNetConfig, decoder_prior_logits
from models.losses import sigmoid_focal_loss
from models.memory import SceneMemoryModel
from models.pipeline import PipelineConfig
from models.question import QuestionEncoder, question_category_ids

# answer thresholds tried on the val short tours; the best one ships with each head
CALIBRATION_THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
QA_LONG_FROM_MINUTES = 25.0
QA_MINUTES = 80.0  # the stage's default budget: with a steps budget, the phase starts at 25/80
# the decoder-prior heads' blend weights (`LingUNetConfig.decoder_prior`) learn this much faster
MIX_LR_FACTOR = 50.0
# the instance timing passes over instances the head doubts (`PipelineConfig.instance_min_mass`,
# chosen on six whole val tours), written into pipeline.json by the qa stage
INSTANCE_MIN_MASS = 0.1
# the encoder also reads each frame mirrored at ingest (`PipelineConfig.encoder_flip`, chosen on
# ten whole val tours; training reads the frames as they are), written into
# pipeline.json by the qa stage
ENCODER_FLIP = True
# the answers read the memory decoder's map blended with the memory's class evidence, this
# share to the evidence (`PipelineConfig.evidence_weight`, chosen on ten whole val tours; the
# heads are trained on the decoder's map alone), written into pipeline.json by the qa stage
EVIDENCE_WEIGHT = 0.35


def _qa_samples(
    house: HouseData, encoder, model, rng, count: int, pcfg: PipelineConfig,
    length: int = SHORT_LEN, size: int = CROP,
) -> list:  # fmt: skip
    """(memory fp16 (1, C, R, Cc), temporal uint8 (1, S, R, Cc), class probabilities fp16
    (1, K, R, Cc), questions, targets (Q, R, Cc)) for windows of a house (``length`` steps,
    ``size``-cell crops) that ask something."""
    out = []
    with torch.no_grad():
        for t in _short_tours(house, rng, count, length, size):
            if not t.questions:
                continue
            feats, depth, c2w, _ = _window_inputs(house, t, encoder)
            state, _ = _build_memory(
                model, feats, depth, c2w, house, t, pcfg, encoder.config.feat_upsample
            )
            obs = np.zeros(size * size, bool)
            for o in t.observed:
                obs[o] = True
            obs = obs.reshape(size, size)
            targets = np.stack([np.isin(t.instance_map, q["answer_instances"]) & obs
                                for q in t.questions])  # fmt: skip
            out.append(
                (
                    state.feature_map().half(),
                    state.temporal_map(pcfg.n_segments).to(torch.uint8),
                    model.class_probs(model.decoder_input(state), state.observed_map()).half(),
                    [q["question"] for q in t.questions],
                    torch.from_numpy(targets),
                )
            )
    return out


def _qa_heads(
    mem_dim: int, n_seg: int, prior: float, n_classes: int = 0, decoder_prior: bool = False
) -> dict[str, tuple[torch.nn.Module, QuestionEncoder]]:
    """n_classes: the decoded map's class channels the Ours heads also read (0: none);
    decoder_prior: the Ours heads add the asked category's log-odds in the decoded map."""

    def lingunet(in_channels: int) -> LingUNet:
        # logits at half resolution, upsampled: a quarter of the decoder's cost (docs/models.md)
        # and the deepest skip's global context (first/last questions compare the whole map)
        return LingUNet(LingUNetConfig(in_channels=in_channels, width=32, head_dim=32,
                                       prior=prior, out_stride=2, global_context=True,
                                       decoder_prior=decoder_prior))  # fmt: skip

    return {
        "ours+temporal": (lingunet(mem_dim + n_seg + n_classes), QuestionEncoder()),
        "ours": (lingunet(mem_dim + n_classes), QuestionEncoder()),
        "langonly": (LangOnly(LangOnlyConfig(n_segments=n_seg, prior=prior)), QuestionEncoder()),
    }


def _optimise_heads(
    heads: dict[str, tuple[torch.nn.Module, QuestionEncoder]], lr: float, weight_decay: float
) -> tuple[dict[str, torch.optim.Optimizer], dict]:
    """One Adam per (head, question encoder) pair, and everything a stage's state must hold."""

    def groups(h: torch.nn.Module, q: QuestionEncoder) -> list[dict]:
        mix = [p for n, p in h.named_parameters() if n == "prior_mix"]
        rest = [p for n, p in h.named_parameters() if n != "prior_mix"] + [*q.parameters()]
        fast = [{"params": mix, "lr": lr * MIX_LR_FACTOR, "weight_decay": 0.0}] if mix else []
        return [{"params": rest}, *fast]

    opts = {
        n: torch.optim.Adam(groups(h, q), lr=lr, weight_decay=weight_decay)
        for n, (h, q) in heads.items()
    }
    mods: dict = {f"{n}.head": h for n, (h, _) in heads.items()}
    mods |= {f"{n}.question": q for n, (_, q) in heads.items()}
    mods |= {f"{n}.opt": o for n, o in opts.items()}
    return opts, mods


def _head_input(
    name: str, mem: torch.Tensor, temporal: torch.Tensor, sem: torch.Tensor, semantic: bool
) -> torch.Tensor:
    """A head's input in `Pipeline.memory_input`'s channel order."""
    if name == "langonly":
        return temporal.float()
    parts = [mem.float()] + ([temporal.float()] if name == "ours+temporal" else [])
    return torch.cat(parts + ([sem.float()] if semantic else []), dim=1)


def _head_logits(
    head: torch.nn.Module, x: torch.Tensor, q: torch.Tensor, sem: torch.Tensor, texts: list[str]
) -> torch.Tensor:
    """A head's answer logits, with each question's decoder prior when the head takes one
    (`Pipeline.answer_priors`)."""
    if not getattr(head.config, "decoder_prior", False):
        return head.answer_batch(x, q)
    prior = decoder_prior_logits(sem[:, question_category_ids(texts)])  # (Q, R, Cc)
    return head.answer_batch(x, q, prior)


def train_qa(
    data: Path,
    out: Path,
    minutes: float | Budget,
    say: Callable[[str], None],
    lr: float = 2e-4,
    weight_decay: float = 4e-4,
    accumulate: int = 4,
    houses_for_cache: int | None = 12,
    tours_per_house: int = 24,
    seed: int = 2,
    pose_noise: str = "none",
    long_from_minutes: float | None = QA_LONG_FROM_MINUTES,
    long_windows: tuple[tuple[int, int], ...] = QA_LONG_WINDOWS,
    long_per_house: int = 2,
    long_share: float = 0.75,
    semantic_input: bool = False,
    decoder_prior: bool = True,
) -> dict:
    """LingUNet heads on the short tours' questions (``semantic_input``: the Ours heads also
    read the memory decoder's class probabilities, `PipelineConfig.semantic_input`;
    ``decoder_prior``: they add the asked category's log-odds in the decoded map,
    `LingUNetConfig.decoder_prior`); from
    ``long_from_minutes`` of the budget on (None: never), ``long_share`` of the steps on longer
    windows (``long_windows``: (steps, crop cells) pairs, ``long_per_house`` of each per house),
    whose maps, distractors and time segments look more like a whole tour's; the rest stay on
    short tours."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    encoder = RGBDEncoder.from_checkpoint(out / "encoder.safetensors").eval()
    model = SceneMemoryModel.from_checkpoint(out / "memory.safetensors").eval()
    pcfg = PipelineConfig(
        height_gate_m=HEIGHT_GATE_M,
        semantic_input=semantic_input,
        instance_min_mass=INSTANCE_MIN_MASS,
        encoder_flip=ENCODER_FLIP,
        evidence_weight=EVIDENCE_WEIGHT,
    )
    files = tour_files(data / "train")[:houses_for_cache]
    cache: list = []
    long_cache: list = []
    for i, f in enumerate(files):
        house = load_house(f, observed=False)
        if pose_noise != "none":
            house.with_pose_noise(pose_noise, seed + i)
        cache += _qa_samples(house, encoder, model, rng, tours_per_house, pcfg)
        if long_from_minutes is not None:
            for length, size in long_windows:
                long_cache += _qa_samples(house, encoder, model, rng, long_per_house, pcfg,
                                          length, size)  # fmt: skip
        say(f"qa: memories of house {i + 1}/{len(files)}: {len(cache)} short tours, "
            f"{len(long_cache)} long windows")  # fmt: skip
    val = _qa_samples(load_house(tour_files(data / "val")[0], observed=False), encoder, model,
                      np.random.default_rng(9), 16, pcfg)  # fmt: skip
    # the budget counts training only, not the memories computed above
    st = _Stage("qa", out, minutes, say)
    pos = sum(float(s[4].float().mean()) for s in cache) / max(len(cache), 1)
    n_classes = model.config.num_classes if semantic_input else 0
    heads = _qa_heads(model.config.mem_dim, pcfg.n_segments, max(pos, 1e-4), n_classes,
                      decoder_prior)  # fmt: skip
    opts, mods = _optimise_heads(heads, lr, weight_decay)
    st.resume(mods)
    losses: dict[str, list[float]] = {n: [] for n in heads}
    long_steps = 0
    long_from = None if not long_cache else long_from_minutes
    while not st.done():
        for k in rng.permutation(len(cache)):
            mem, temporal, sem, texts, targets = cache[k]
            if (long_from is not None and st.past(long_from, QA_MINUTES)
                    and rng.random() < long_share):  # fmt: skip
                mem, temporal, sem, texts, targets = long_cache[int(rng.integers(len(long_cache)))]
                long_steps += 1
            if rng.random() < 0.5:  # mirror the map (questions do not depend on handedness)
                mem, temporal, sem = mem.flip(-1), temporal.flip(-1), sem.flip(-1)
                targets = targets.flip(-1)
            for name, (head, qenc) in heads.items():
                q = qenc.encode_texts(texts)  # (Q, q_dim)
                x = _head_input(name, mem, temporal, sem, semantic_input)
                with _autocast():
                    logits = _head_logits(head, x, q, sem, texts)
                loss = sigmoid_focal_loss(logits.float(), targets.float(), gamma=2.0)
                (loss / accumulate).backward()
                losses[name].append(loss.item())
                if (st.step + 1) % accumulate == 0:
                    opts[name].step()
                    opts[name].zero_grad(set_to_none=True)
            if st.tick(mods, losses, 40):
                break
    st.maybe_save(mods, force=True)
    quality = {}
    for name, (head, qenc) in heads.items():
        head.eval()
        qenc.eval()
        ious: dict[float, list[float]] = {t: [] for t in CALIBRATION_THRESHOLDS}
        with torch.no_grad():
            for mem, temporal, sem, texts, targets in val:
                x = _head_input(name, mem, temporal, sem, semantic_input)
                probs = torch.sigmoid(_head_logits(head, x, qenc.encode_texts(texts), sem, texts))
                for thr, scores in ious.items():
                    for p, t in zip(probs >= thr, targets, strict=True):
                        scores.append(mask_scores(p.numpy(), t.numpy()).iou)
        by_thr = {t: float(np.mean(v)) for t, v in ious.items() if v}
        best = max(by_thr, key=lambda t: (by_thr[t], -abs(t - 0.5))) if by_thr else 0.5
        quality[name] = {
            "short_tour_iou": by_thr.get(0.5),
            "threshold": best,
            "short_tour_iou_at_threshold": by_thr.get(best),
            "iou_by_threshold": {f"{t:g}": round(v, 4) for t, v in by_thr.items()},
            "questions": len(ious[0.5]),
        }
    say(f"qa done: {quality}")
    pcfg = replace(pcfg, answer_threshold=quality["ours+temporal"]["threshold"])
    (out / "thresholds.json").write_text(json.dumps(
        {"Ours+temporal": quality["ours+temporal"]["threshold"],
         "Ours": quality["ours"]["threshold"], "LangOnly": quality["langonly"]["threshold"]},
        indent=1) + "\n")  # fmt: skip
    # the pipeline folder (Ours+temporal) and the other heads beside it
    head, qenc = heads["ours+temporal"]
    head.save_checkpoint(out / "lingunet.safetensors")
    qenc.save_checkpoint(out / "question.safetensors")
    (out / "pipeline.json").write_text(json.dumps(asdict(pcfg), indent=1))
    for name, sub, fname in (("ours", "ours", "lingunet"), ("langonly", "langonly", "langonly")):
        d = out / sub
        d.mkdir(exist_ok=True)
        heads[name][0].save_checkpoint(d / f"{fname}.safetensors")
        heads[name][1].save_checkpoint(d / "question.safetensors")
    return {
        "steps": st.step,
        "budget": str(st.budget),
        "minutes": round(st.elapsed_s / 60, 1),
        "short_tours": len(cache),
        "long_windows": len(long_cache),
        "long_from_minutes": long_from_minutes if long_cache else None,
        "long_steps": long_steps,
        "positive_fraction": pos,
        "val": quality,
    }
