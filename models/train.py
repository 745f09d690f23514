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

Data: ``DATA/train/*.mcap`` (and ``DATA/val/*.mcap`` for the figures), made by
``emqa sim dataset``. Output: a weights folder that ``Pipeline.from_dir`` loads, plus ``ours/``
and ``langonly/`` for the evaluator, and ``train_log.json`` with what each stage measured.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from models.baselines import (
    EgoBuffer,
    EgoBufferConfig,
    EgoBufferMode,
    LangOnly,
    LangOnlyConfig,
    egobuffer_feats,
)
from models.data import HouseData, load_house, tour_files
from models.encoder import EncoderConfig, RGBDEncoder
from models.lingunet import LingUNet, LingUNetConfig, decoder_prior_logits
from models.losses import masked_cross_entropy, sigmoid_focal_loss
from models.memory import MemoryConfig, SceneMemory, SceneMemoryModel
from models.metrics import mask_scores
from models.pipeline import PipelineConfig, native_bf16
from models.projection import project
from models.question import QuestionEncoder, question_category_ids
from sim.groundtruth import observed_cells
from sim.short_tours import ShortTour, cut_short_tours
from storage.conventions import NUM_CLASSES

__all__ = ["STAGES", "train"]

log = logging.getLogger(__name__)
# what ``--stage all`` runs, in order; ``context`` runs by name only
STAGES = ("encoder", "memory", "qa", "egobuffer")
SAVE_EVERY_S = 180.0
SHORT_LEN = 20
# answer thresholds tried on the val short tours; the best one ships with each head
CALIBRATION_THRESHOLDS = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
CROP = 250
# the qa stage's second phase: (steps, crop cells) windows closer to whole tours
QA_LONG_WINDOWS = ((100, 320), (200, 400), (400, 512))
# the memory stage's second phase: the GRU frozen, its decoder on short tours and those windows
MEMORY_DECODER_FROM_MINUTES = 20.0
QA_LONG_FROM_MINUTES = 25.0
# the decoder-prior heads' blend weights (`LingUNetConfig.decoder_prior`) learn this much faster
MIX_LR_FACTOR = 50.0
# the memory decoder's context branch (`MemoryConfig.context_widths`) and the windows its stage
# trains on besides the short tours and QA_LONG_WINDOWS: (steps, crop cells)
CONTEXT_WIDTHS = (32, 64, 96)
CONTEXT_EXTRA_WINDOWS = ((800, 512),)
# the memories' height gate (`PipelineConfig.height_gate_m`), written into pipeline.json
HEIGHT_GATE_M = 0.05
# the instance timing passes over instances the head doubts (`PipelineConfig.instance_min_mass`,
# chosen on six whole val tours in session 15), written into pipeline.json by the qa stage
INSTANCE_MIN_MASS = 0.1
# the encoder also reads each frame mirrored at ingest (`PipelineConfig.encoder_flip`, chosen on
# ten whole val tours in session 23; training reads the frames as they are), written into
# pipeline.json by the qa stage
ENCODER_FLIP = True
# the answers read the memory decoder's map blended with the memory's class evidence, this
# share to the evidence (`PipelineConfig.evidence_weight`, chosen on ten whole val tours in
# session 24; the heads are trained on the decoder's map alone), written into pipeline.json by
# the qa stage
EVIDENCE_WEIGHT = 0.35


class _Stage:
    """Time budget, resumable state and a log for one stage."""

    def __init__(self, name: str, out: Path, minutes: float, say: Callable[[str], None]) -> None:
        self.name, self.out, self.say = name, out, say
        self.state_path = out / ".train" / f"{name}.pt"
        self.state_path.parent.mkdir(parents=True, exist_ok=True)
        self.budget_s = minutes * 60.0
        self.prev_s = 0.0
        self.step = 0
        self.t0 = time.perf_counter()
        self.last_save = self.t0

    @property
    def elapsed_s(self) -> float:
        return self.prev_s + time.perf_counter() - self.t0

    def done(self) -> bool:
        return self.elapsed_s >= self.budget_s

    def uncount(self, seconds: float) -> None:
        """Leave ``seconds`` (spent building memories, not training) out of the budget."""
        self.prev_s -= seconds

    def resume(self, modules: dict[str, torch.nn.Module | torch.optim.Optimizer]) -> None:
        if not self.state_path.exists():
            return
        st = torch.load(self.state_path, weights_only=True)
        for k, m in modules.items():
            if isinstance(m, torch.optim.Optimizer):
                fresh = m.state_dict()
                try:
                    m.load_state_dict(st[k])
                    ok = all(v.shape == p.shape for g in m.param_groups for p in g["params"]
                             for v in m.state.get(p, {}).values() if v.dim())  # fmt: skip
                except ValueError:
                    ok = False
                if not ok:  # its model gained parameters or grew: the moments start afresh
                    m.load_state_dict(fresh)
                    self.say(f"{self.name}: {k} starts afresh (its parameters changed)")
                continue
            res = m.load_state_dict(_grow_into(m, st[k], k, self.say), strict=False)
            if res.unexpected_keys:
                raise RuntimeError(f"{self.state_path}: {k} has no parameters "
                                   f"{res.unexpected_keys}")  # fmt: skip
            if res.missing_keys:  # added since the state was saved (e.g. a zero-init branch)
                self.say(f"{self.name}: {k} keeps its initial {res.missing_keys}")
        self.step, self.prev_s = int(st["step"]), float(st["elapsed_s"])
        self.say(f"{self.name}: resumed at step {self.step} ({self.prev_s / 60:.1f} min done)")

    def tick(self, modules: dict, losses: dict[str, list[float]], every: int) -> bool:
        """Count a step, log the recent mean losses every ``every`` steps, save the state when
        due; True when the budget is spent."""
        self.step += 1
        if self.step % every == 0:
            recent = " ".join(f"{n} {np.mean(v[-every:]):.3f}" for n, v in losses.items() if v)
            self.say(f"{self.name} step {self.step} {recent} "
                     f"{self.elapsed_s / 60:.1f}/{self.budget_s / 60:.1f} min")  # fmt: skip
        self.maybe_save(modules)
        return self.done()

    def maybe_save(self, modules: dict, force: bool = False) -> None:
        now = time.perf_counter()
        if not force and now - self.last_save < SAVE_EVERY_S:
            return
        self.last_save = now
        st = {k: m.state_dict() for k, m in modules.items()}
        st["step"], st["elapsed_s"] = self.step, self.elapsed_s
        tmp = self.state_path.with_suffix(".tmp")
        torch.save(st, tmp)
        tmp.replace(self.state_path)


def _grow_into(
    module: torch.nn.Module, saved: dict[str, torch.Tensor], name: str, say: Callable[[str], None]
) -> dict[str, torch.Tensor]:
    """``saved`` with each tensor that is smaller than the module's along one dimension (a layer
    that gained input channels, appended last) padded to the module's size with zeros: the
    grown module starts as the saved one computed, and its new inputs start unused."""
    own = module.state_dict()
    out = dict(saved)
    for key, t in saved.items():
        cur = own.get(key)
        if cur is None or cur.shape == t.shape:
            continue
        diff = [d for d in range(t.dim()) if t.shape[d] != cur.shape[d]]
        if t.dim() != cur.dim() or len(diff) != 1 or t.shape[diff[0]] > cur.shape[diff[0]]:
            raise RuntimeError(f"{name}.{key}: saved {tuple(t.shape)}, now {tuple(cur.shape)}")
        grown = torch.zeros_like(cur)
        grown.narrow(diff[0], 0, t.shape[diff[0]]).copy_(t)
        out[key] = grown
        say(f"{name}.{key} grew from {tuple(t.shape)} to {tuple(cur.shape)} (new part zero)")
    return out


HOUSE_CACHE_BYTES = 6 << 30  # loaded houses kept for the next pass (`_houses`)


def _houses(
    folder: Path,
    rng: np.random.Generator,
    every: int,
    observed: bool,
    pose_noise: str = "none",
    cache_bytes: int = HOUSE_CACHE_BYTES,
):
    """Endless shuffled stream of loaded houses, the next one loading in a thread; the folder is
    listed again after each pass, so tours written meanwhile join in. Houses are kept in memory
    while they fit in ``cache_bytes`` (the arrays' sizes), so that later passes do not decode
    the tours again beside the training, on its cores (the encoder stage's 500-frame houses:
    219 MiB and 6-7 s to load each on a 2-core Xeon, against ~35 s for its 30 steps there; all
    12 fit). ``pose_noise``: the models see noisy poses (a new draw each time a house comes
    round)."""
    pool = ThreadPoolExecutor(1)
    order: list[Path] = []
    kept: dict[Path, HouseData] = {}
    kept_bytes = 0

    def nxt() -> Path:
        if not order:
            files = tour_files(folder)
            order.extend(files[i] for i in rng.permutation(len(files)))
        return order.pop()

    def fetch(path: Path):
        if path in kept:
            done: Future = Future()
            done.set_result(kept[path])
            return done
        return pool.submit(load_house, path, every, None, observed)

    fut = fetch(nxt())
    while True:
        house = fut.result()
        size = _house_bytes(house)
        if house.path not in kept and kept_bytes + size <= cache_bytes:
            kept[house.path] = house
            kept_bytes += size
        fut = fetch(nxt())
        if pose_noise != "none":
            house.with_pose_noise(pose_noise, int(rng.integers(1 << 31)))
        yield house


def _house_bytes(house: HouseData) -> int:
    return sum(a.nbytes for a in (house.rgb, house.depth_mm, house.labels, house.c2w)) + sum(
        o.nbytes for o in house.observed
    )


def _autocast() -> torch.autocast:
    """bf16 where the CPU computes it natively (the shipped runs: AMX); fp32 elsewhere, where
    emulated bf16 is several times slower (`models.pipeline.native_bf16`)."""
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=native_bf16())


# --- stage 1: encoder -----------------------------------------------------------------------


def _seg_iou(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Pixel accuracy and mean IoU over the classes present (void included)."""
    ious = []
    for c in range(NUM_CLASSES):
        p, t = pred == c, target == c
        union = (p | t).sum()
        if t.any():
            ious.append((p & t).sum() / union)
    return {"pixel_acc": float((pred == target).mean()), "miou": float(np.mean(ious))}


def _eval_encoder(model: RGBDEncoder, house: HouseData, n: int = 48) -> dict[str, float]:
    model.eval()
    idx = np.linspace(0, len(house) - 1, n).astype(int)
    preds = []
    with torch.no_grad(), _autocast():
        for lo in range(0, n, 8):
            rgb, depth = house.tensors(idx[lo : lo + 8], model.config.height_input)
            preds.append(model(rgb, depth)[0].float().argmax(1).numpy())
    model.train()
    return _seg_iou(np.concatenate(preds), house.labels[idx])


def _class_weights(labels: np.ndarray, max_weight: float = 4.0) -> torch.Tensor:
    """(NUM_CLASSES,) CE weights: void 1, a class (void frequency / its frequency) ** 0.25, at
    most ``max_weight`` (classes absent from ``labels`` get the most)."""
    freq = np.bincount(labels.reshape(-1), minlength=NUM_CLASSES).astype(np.float64)
    w = (freq[0] / np.maximum(freq, 1.0)) ** 0.25
    return torch.tensor(np.clip(w, 1.0, max_weight), dtype=torch.float32)


def recolour_categories(
    rgb: torch.Tensor, labels: torch.Tensor, rng: np.random.Generator, p: float
) -> torch.Tensor:
    """Each class seen in a frame (void too: its walls and floors), with probability ``p``,
    gets a colour of its own: its pixels' channels mixed by a random matrix (a permutation of
    the channels blended with the identity, then per-channel gains in [0.6, 1.4]) and pulled up
    to halfway to their grey. So a category's few training models stand for models of any
    colour (the held-out pools' beds, drawers and shelving differ from the training ones in
    colour as well as shape); void is recoloured as often, or an odd colour would itself say
    "furniture" (with the categories alone, 8-13% of the val and test walls became cabinets).
    rgb (B, 3, H, W) in [0, 1], labels (B, H, W); returns a new tensor."""
    if p <= 0:
        return rgb
    n, k = rgb.shape[0], int(labels.max()) + 1
    flat = labels + k * torch.arange(n)[:, None, None]  # (B, H, W): each pixel's (frame, class)
    present = torch.bincount(flat.reshape(-1), minlength=n * k).view(n, k) > 0
    mix = torch.eye(3).repeat(n, k, 1, 1)  # (B, K, 3, 3): the identity where not recoloured
    pull = torch.zeros(n, k)
    for b, c in present.nonzero().tolist():
        if rng.random() >= p:
            continue
        perm = torch.eye(3)[torch.from_numpy(rng.permutation(3))]
        m = torch.eye(3) + float(rng.uniform(0, 1)) * (perm - torch.eye(3))
        mix[b, c] = m * torch.from_numpy(rng.uniform(0.6, 1.4, (3, 1))).float()
        pull[b, c] = float(rng.uniform(0, 0.5))
    px = rgb.permute(0, 2, 3, 1)  # (B, H, W, 3)
    y = torch.einsum("bhwij,bhwj->bhwi", mix.view(n * k, 3, 3)[flat], px)  # exact for I
    y = y + pull.view(-1)[flat][..., None] * (y.mean(-1, keepdim=True) - y)
    return y.clamp(0, 1).permute(0, 3, 1, 2).contiguous()


def train_encoder(
    data: Path,
    out: Path,
    minutes: float,
    say: Callable[[str], None],
    batch: int = 16,
    lr: float = 2e-3,
    seed: int = 0,
    crop: tuple[int, int] | None = None,
    input_scale: float = 0.5,
    recolour: float = 0.0,
    height_input: bool = False,
    init: Path | None = None,
) -> dict:
    """Segmentation on whole frames run at ``input_scale`` (or random ``crop`` windows);
    ``recolour``: `recolour_categories`' probability (the shipped encoder: 0.5);
    ``height_input``: `EncoderConfig.height_input` (on in the shipped encoder); ``init``: an
    encoder checkpoint to start from (a fine-tune: its configuration, ``height_input``
    included, and its weights), else a new network."""
    st = _Stage("encoder", out, minutes, say)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    if init is not None:
        model = RGBDEncoder.from_checkpoint(init).train()
        if model.config.height_input != height_input:
            raise ValueError(f"{init} was trained with height_input {model.config.height_input}"
                             f", the stage was asked for {height_input}")  # fmt: skip
        say(f"encoder: starting from {init}")
    else:
        # 240x320 frames run at 120x160 with the whole view as context; features at stride 2
        # of that, enlarged bilinearly to 120x160 for the projection
        cfg = EncoderConfig(
            input_scale=input_scale, out_stride=2, feat_upsample=2, height_input=height_input
        )
        model = RGBDEncoder(cfg).train()
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    mods = {"model": model, "opt": opt}
    st.resume(mods)
    houses = _houses(data / "train", rng, every=3, observed=False)
    weight = None
    losses: list[float] = []
    while not st.done():
        house = next(houses)
        if weight is None:
            weight = _class_weights(house.labels)
        for _ in range(30):
            idx = rng.choice(len(house), min(batch, len(house)), replace=False)  # short tours
            rgb, depth = house.tensors(idx, height_input)
            labels = torch.from_numpy(house.labels[idx].astype(np.int64))
            if crop is not None:  # a random window at full scale: 4x cheaper, same pixel size
                ch, cw = crop
                y0 = int(rng.integers(0, rgb.shape[-2] - ch + 1))
                x0 = int(rng.integers(0, rgb.shape[-1] - cw + 1))
                rgb = rgb[..., y0 : y0 + ch, x0 : x0 + cw]
                depth = depth[..., y0 : y0 + ch, x0 : x0 + cw]
                labels = labels[..., y0 : y0 + ch, x0 : x0 + cw]
            if rng.random() < 0.5:  # mirror the view
                rgb, depth, labels = rgb.flip(-1), depth.flip(-1), labels.flip(-1)
            rgb = recolour_categories(rgb, labels, rng, recolour)
            rgb = (rgb * float(rng.uniform(0.7, 1.3)) + float(rng.uniform(-0.08, 0.08))).clamp(0, 1)
            frac = min(st.elapsed_s / st.budget_s, 1.0)  # cosine decay over the budget
            for g in opt.param_groups:
                g["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
            if input_scale != 1.0:  # the loss at the network's size: 4x fewer pixels
                rgb, depth = model.scale_input(rgb, depth)
                labels = F.interpolate(labels[:, None].float(), size=rgb.shape[-2:],
                                       mode="nearest")[:, 0].long()  # fmt: skip
            with _autocast():
                logits = model.forward_scaled(rgb, depth)[0]
            loss = F.cross_entropy(logits.float(), labels, weight=weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if st.tick(mods, {"loss": losses}, 50):
                break
    st.maybe_save(mods, force=True)
    model.eval()
    model.save_checkpoint(out / "encoder.safetensors")
    quality = _eval_encoder(model, load_house(tour_files(data / "val")[0], 5, None, False))
    say(f"encoder done: {quality}")
    return {
        "steps": st.step,
        "minutes": round(st.elapsed_s / 60, 1),
        "val": quality,
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "recolour": recolour,
        "height_input": height_input,
        "lr": lr,
        "init": None if init is None else str(init),
    }


# --- stage 2: memory ------------------------------------------------------------------------


def _window_inputs(house: HouseData, t: ShortTour, encoder: RGBDEncoder, chunk: int = 40):
    """Encoder features of a short tour's frames (``chunk`` frames a pass; the network's, before
    the encoder's ``feat_upsample``, which `_build_memory` applies to the winning pixels), and
    its ground-truth semantic crop."""
    idx = np.arange(t.start, t.start + t.length)
    rgb, depth = house.tensors(idx, encoder.config.height_input)
    with torch.no_grad(), _autocast():
        parts = [encoder(rgb[i : i + chunk], depth[i : i + chunk], upsample=False)[1].float()
                 for i in range(0, len(idx), chunk)]  # fmt: skip
    feats = torch.cat(parts)  # (T, feat_dim, h, w)
    size = t.geom.rows
    sem = np.zeros((size, size), np.int64)
    g = house.gt.semantic_map[t.row0 : t.row0 + size, t.col0 : t.col0 + size]
    sem[: g.shape[0], : g.shape[1]] = g
    return feats, depth[:, :1], torch.from_numpy(house.model_poses()[idx]), torch.from_numpy(sem)


def _short_tours(
    house: HouseData, rng: np.random.Generator, count: int, length: int = SHORT_LEN,
    size: int = CROP,
) -> list[ShortTour]:  # fmt: skip
    """``count`` random windows of ``length`` steps on ``size``-cell crops (default: the
    paper's short tours); observed cells are computed for their frames only."""
    n = len(house) - length + 1
    if n <= 0:
        return []
    starts = rng.choice(n, size=min(count, n), replace=False)
    empty = np.zeros(0, np.int64)
    observed = [empty] * len(house)
    for s in starts:
        for i in range(s, s + length):
            if observed[i] is empty:
                depth = house.depth_mm[i].astype(np.float32) / 1000.0
                observed[i] = observed_cells(depth, house.intr, house.c2w[i], house.gt.geom)
    return cut_short_tours(observed, house.gt.instance_map, house.gt.geom, house.categories,
                           rng, count, length, size, starts)  # fmt: skip


def _build_memory(
    model: SceneMemoryModel, feats, depth, c2w, house: HouseData, t: ShortTour,
    pcfg: PipelineConfig, up: int,
) -> tuple[SceneMemory, torch.Tensor]:  # fmt: skip
    """A short tour's memory on its crop from `_window_inputs`' features (``up``: the
    encoder's ``feat_upsample``); returns (state, features after the update)."""
    state = SceneMemory.create(model.config.mem_dim, t.geom, pcfg.temporal_bins)
    proj = project(feats, depth, house.intr, c2w, t.geom, pcfg.max_depth_m,
                   pcfg.max_above_camera_m, up)  # fmt: skip
    new = model.step(state, proj, gate_m=pcfg.height_gate_m)
    return state, new


def _decoder_samples(
    house: HouseData, encoder, model, rng, count: int, pcfg: PipelineConfig,
    length: int = SHORT_LEN, size: int = CROP,
) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:  # fmt: skip
    """(memory fp16 (1, C, R, Cc), semantic crop (1, R, Cc), observed (1, R, Cc)) of windows
    of a house, built with the (frozen) GRU: the decoder phase's inputs."""
    out = []
    with torch.no_grad():
        for t in _short_tours(house, rng, count, length, size):
            feats, depth, c2w, sem = _window_inputs(house, t, encoder)
            state, _ = _build_memory(
                model, feats, depth, c2w, house, t, pcfg, encoder.config.feat_upsample
            )
            x = model.decoder_input(state).half()
            out.append((x, sem[None], state.observed_map()[None]))
    return out


def train_memory(
    data: Path,
    out: Path,
    minutes: float,
    say: Callable[[str], None],
    lr: float = 1e-3,
    seed: int = 1,
    pose_noise: str = "none",
    decoder_from_minutes: float | None = MEMORY_DECODER_FROM_MINUTES,
    decoder_lr: float = 3e-4,
    houses_for_cache: int = 12,
) -> dict:
    """GRU + decoder on short tours; from ``decoder_from_minutes`` on (None: never) the GRU
    is frozen and the decoder alone trains on memories built once, of short tours and of the
    qa stage's longer windows (a whole tour's memory has had many more updates a cell)."""
    st = _Stage("memory", out, minutes, say)
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    encoder = RGBDEncoder.from_checkpoint(out / "encoder.safetensors").eval()
    # a 5x5 first decoder layer (SMNet: 7x7) halves the decoder's cost on this CPU
    mcfg = MemoryConfig(feat_dim=encoder.config.feat_dim, first_kernel=5, batch_norm=False)
    model = SceneMemoryModel(mcfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    mods = {"model": model, "opt": opt}
    st.resume(mods)
    pcfg = PipelineConfig(height_gate_m=HEIGHT_GATE_M)
    houses = _houses(data / "train", rng, every=1, observed=False, pose_noise=pose_noise)
    losses: list[float] = []
    decoder_from_s = None if decoder_from_minutes is None else decoder_from_minutes * 60
    while not st.done() and (decoder_from_s is None or st.elapsed_s < decoder_from_s):
        house = next(houses)
        for t in _short_tours(house, rng, 10):
            feats, depth, c2w, sem = _window_inputs(house, t, encoder)
            state, _ = _build_memory(
                model, feats, depth, c2w, house, t, pcfg, encoder.config.feat_upsample
            )
            logits = model.decode(model.decoder_input(state))  # its features: the new states
            loss = masked_cross_entropy(logits, sem[None], state.observed_map()[None])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            if st.tick(mods, {"loss": losses}, 20) or (
                decoder_from_s is not None and st.elapsed_s >= decoder_from_s
            ):
                break
    decoder_steps = 0
    if not st.done():  # the decoder phase
        st.maybe_save(mods, force=True)
        model.gru.requires_grad_(False)
        for group in opt.param_groups:
            group["lr"] = decoder_lr
        decoder_steps = _train_decoder(
            st, mods, data, encoder, pcfg, seed, pose_noise, houses_for_cache, losses
        )
    val = load_house(tour_files(data / "val")[0], observed=False)
    quality = _finish_memory(st, mods, val, encoder, pcfg)
    return {
        "steps": st.step,
        "minutes": round(st.elapsed_s / 60, 1),
        "decoder_steps": decoder_steps,
        "decoder_from_minutes": decoder_from_minutes,
        "val": quality,
        "final_loss": float(np.mean(losses[-20:])) if losses else None,
    }


def _train_decoder(
    st: _Stage, mods: dict, data: Path, encoder, pcfg: PipelineConfig, seed: int,
    pose_noise: str, houses: int, losses: list[float], extra_windows: tuple = (),
    dihedral: bool = False,
) -> int:  # fmt: skip
    """Train ``mods["model"]``'s decoder (the GRU frozen) on memories built once: 10 short
    tours and one window each of QA_LONG_WINDOWS and ``extra_windows`` from each of the first
    ``houses`` train houses, mirrored at random (``dihedral``: any of the 8 flips and quarter
    turns of the map), until the stage's budget is spent. Returns the steps taken."""
    model, opt = mods["model"], mods["opt"]
    cache = []
    drng = np.random.default_rng(seed + 100)
    t_build = time.perf_counter()
    for i, f in enumerate(tour_files(data / "train")[:houses]):
        house = load_house(f, observed=False)
        if pose_noise != "none":
            house.with_pose_noise(pose_noise, seed + i)
        cache += _decoder_samples(house, encoder, model, drng, 10, pcfg)
        for length, size in (*QA_LONG_WINDOWS, *extra_windows):
            cache += _decoder_samples(house, encoder, model, drng, 1, pcfg, length, size)
        st.say(f"{st.name}: decoder memories of house {i + 1}: {len(cache)} windows")
    st.uncount(time.perf_counter() - t_build)  # the budget counts training only
    if not cache:
        raise ValueError(f"{data / 'train'}: no tour of at least {SHORT_LEN} frames to train on")
    steps = 0
    while not st.done():
        for k in drng.permutation(len(cache)):
            fmap, sem, obs = cache[k]
            if drng.random() < 0.5:
                fmap, sem, obs = fmap.flip(-1), sem.flip(-1), obs.flip(-1)
            if dihedral and drng.random() < 0.5:
                fmap, sem, obs = fmap.flip(-2), sem.flip(-2), obs.flip(-2)
            if dihedral and drng.random() < 0.5:
                fmap, sem, obs = (x.transpose(-1, -2) for x in (fmap, sem, obs))
            logits = model.decode(fmap.float())
            loss = masked_cross_entropy(logits, sem, obs)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(loss.item())
            steps += 1
            if st.tick(mods, {"loss": losses}, 20):
                break
    return steps


def _finish_memory(
    st: _Stage, mods: dict, val: HouseData, encoder, pcfg: PipelineConfig
) -> dict:  # fmt: skip
    """Save the stage's state and ``memory.safetensors``; the decoded map's quality on the val
    house's short tours and 400-step windows."""
    model = mods["model"]
    st.maybe_save(mods, force=True)
    model.eval()
    model.save_checkpoint(st.out / "memory.safetensors")
    quality = _eval_memory(encoder, model, val, pcfg)
    quality["long_windows"] = _eval_memory(encoder, model, val, pcfg, 2, 400, 512)
    st.say(f"{st.name} done: {quality}")
    return quality


def train_context(
    data: Path, out: Path, minutes: float, say: Callable[[str], None], **kw
) -> dict:  # fmt: skip
    """The memory decoder with its context branch (`CONTEXT_WIDTHS`, the branch at a 1e-3
    learning rate), trained as `_grow_decoder` says."""
    return _grow_decoder("context", {"context_widths": CONTEXT_WIDTHS}, data, out, minutes, say,
                         **{"context_lr": 1e-3, "seed": 3, **kw})  # fmt: skip


def train_height(
    data: Path, out: Path, minutes: float, say: Callable[[str], None], **kw
) -> dict:  # fmt: skip
    """The memory decoder with the height input (`MemoryConfig.height_input`: each cell's
    highest point above the floor as one more input channel, its weights zero at first),
    trained as `_grow_decoder` says."""
    return _grow_decoder("height", {"height_input": True}, data, out, minutes, say,
                         **{"seed": 4, **kw})  # fmt: skip


def _grow_decoder(
    name: str,
    changes: dict,
    data: Path,
    out: Path,
    minutes: float,
    say: Callable[[str], None],
    lr: float = 3e-4,
    context_lr: float = 3e-4,
    seed: int = 3,
    pose_noise: str = "none",
    houses_for_cache: int = 12,
) -> dict:
    """The memory stage's decoder grown by ``changes`` to its `MemoryConfig` (new parts start
    at zero, so it starts as the memory stage's decoder), the GRU frozen (the qa heads, which
    read the GRU states, keep their inputs; they read the decoded map through their decoder
    prior): the memory stage's decoder phase on more windows (`CONTEXT_EXTRA_WINDOWS`), with all
    8 flips and quarter turns of the map, a context branch at ``context_lr``. Starts from
    ``memory.safetensors`` and replaces it."""
    st = _Stage(name, out, minutes, say)
    torch.manual_seed(seed)
    encoder = RGBDEncoder.from_checkpoint(out / "encoder.safetensors").eval()
    base = SceneMemoryModel.from_checkpoint(out / "memory.safetensors")
    model = SceneMemoryModel(replace(base.config, **changes)).train()
    saved = _grow_into(model, base.state_dict(), "memory", say)
    res = model.load_state_dict(saved, strict=False)
    if res.unexpected_keys or any(not k.startswith("context.") for k in res.missing_keys):
        raise RuntimeError(f"{out / 'memory.safetensors'}: not a memory model of this kind "
                           f"({res.unexpected_keys or res.missing_keys})")  # fmt: skip
    model.gru.requires_grad_(False)
    groups = [{"params": list(model.decoder.parameters()), "lr": lr}]
    if model.context is not None:
        groups.append({"params": list(model.context.parameters()), "lr": context_lr})
    opt = torch.optim.Adam(groups)
    mods = {"model": model, "opt": opt}
    st.resume(mods)
    pcfg = PipelineConfig(height_gate_m=HEIGHT_GATE_M)
    t_eval = time.perf_counter()
    val = load_house(tour_files(data / "val")[0], observed=False)
    before = _eval_memory(encoder, base.eval(), val, pcfg)
    st.uncount(time.perf_counter() - t_eval)
    losses: list[float] = []
    steps = _train_decoder(st, mods, data, encoder, pcfg, seed, pose_noise, houses_for_cache,
                           losses, CONTEXT_EXTRA_WINDOWS, dihedral=True)  # fmt: skip
    quality = _finish_memory(st, mods, val, encoder, pcfg)
    return {
        "steps": st.step,
        "steps_this_run": steps,
        "minutes": round(st.elapsed_s / 60, 1),
        "config": {k: list(v) if isinstance(v, tuple) else v for k, v in changes.items()},
        "val_before": before,
        "val": quality,
        "final_loss": float(np.mean(losses[-20:])) if losses else None,
    }


@torch.no_grad()
def _eval_memory(
    encoder, model, house: HouseData, pcfg: PipelineConfig, n: int = 12,
    length: int = SHORT_LEN, size: int = CROP,
) -> dict:  # fmt: skip
    """Top-down semantic accuracy / mIoU on the observed cells of val windows (by default
    short tours)."""
    preds, targets = [], []
    for t in _short_tours(house, np.random.default_rng(7), n, length, size):
        feats, depth, c2w, sem = _window_inputs(house, t, encoder)
        state, _new = _build_memory(
            model, feats, depth, c2w, house, t, pcfg, encoder.config.feat_upsample
        )
        logits = model.decode(model.decoder_input(state))
        obs = state.observed_map().numpy()
        preds.append(logits.argmax(1)[0].numpy()[obs])
        targets.append(sem.numpy()[obs])
    if not preds:  # the val tour is shorter than the windows
        return {}
    return _seg_iou(np.concatenate(preds), np.concatenate(targets))


# --- stage 3: question answering ------------------------------------------------------------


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
    minutes: float,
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
    long_from_s = None if long_from_minutes is None or not long_cache else long_from_minutes * 60
    while not st.done():
        for k in rng.permutation(len(cache)):
            mem, temporal, sem, texts, targets = cache[k]
            if (long_from_s is not None and st.elapsed_s >= long_from_s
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
        "minutes": round(st.elapsed_s / 60, 1),
        "short_tours": len(cache),
        "long_windows": len(long_cache),
        "long_from_minutes": long_from_minutes if long_cache else None,
        "long_steps": long_steps,
        "positive_fraction": pos,
        "val": quality,
    }


# --- stage 4: the EgoBuffer baselines ---------------------------------------------------------


def _camera_window(house: HouseData, t: ShortTour) -> tuple[int, int]:
    """(row0, col0) of the CROP x CROP window centred on the short tour's mean camera position
    (how the evaluator stitches EgoBuffer chunks back onto a tour's map)."""
    g = house.gt.geom
    xy = house.model_poses()[t.start : t.start + t.length, :2, 3].mean(axis=0)
    c0 = round((xy[0] - g.origin_x) / g.cell_m - CROP / 2)
    r0 = round((xy[1] - g.origin_y) / g.cell_m - CROP / 2)
    return r0, c0


def _egobuffer_targets(house: HouseData, t: ShortTour) -> torch.Tensor:
    """(Q, CROP, CROP) answer masks of a short tour's questions on its camera-centred window."""
    g = house.gt.geom
    r0, c0 = _camera_window(house, t)
    observed = np.zeros(g.rows * g.cols, bool)
    for o in t.observed:  # crop cells back to full-map cells
        r, c = np.divmod(o, CROP)
        r, c = r + t.row0, c + t.col0
        keep = (r < g.rows) & (c < g.cols)
        observed[r[keep] * g.cols + c[keep]] = True
    seen = observed.reshape(g.rows, g.cols)
    out = np.zeros((len(t.questions), CROP, CROP), bool)
    rs, cs = max(r0, 0), max(c0, 0)
    re, ce = min(r0 + CROP, g.rows), min(c0 + CROP, g.cols)
    if rs < re and cs < ce:
        inst = house.gt.instance_map[rs:re, cs:ce]
        for k, q in enumerate(t.questions):
            out[k, rs - r0 : re - r0, cs - c0 : ce - c0] = (
                np.isin(inst, q["answer_instances"]) & seen[rs:re, cs:ce]
            )
    return torch.from_numpy(out)


def train_egobuffer(
    data: Path,
    out: Path,
    minutes: float,
    say: Callable[[str], None],
    lr: float = 2e-4,
    weight_decay: float = 4e-4,
    accumulate: int = 4,
    seed: int = 3,
    pose_noise: str = "none",
) -> dict:
    """EgoBuffer-Avg/GRU/Attn side by side on the short tours' frames (encoder frozen)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    encoder = RGBDEncoder.from_checkpoint(out / "encoder.safetensors").eval()
    st = _Stage("egobuffer", out, minutes, say)
    feat_dim = encoder.config.feat_dim
    heads = {
        m.value: (EgoBuffer(EgoBufferConfig(mode=m.value, feat_dim=feat_dim)), QuestionEncoder())
        for m in EgoBufferMode
    }
    opts, mods = _optimise_heads(heads, lr, weight_decay)
    st.resume(mods)
    houses = _houses(data / "train", rng, every=1, observed=False, pose_noise=pose_noise)
    losses: dict[str, list[float]] = {n: [] for n in heads}
    while not st.done():
        house = next(houses)
        for t in _short_tours(house, rng, 12):
            if not t.questions:
                continue
            feats = egobuffer_feats(_window_inputs(house, t, encoder)[0])  # (T, C, h, w)
            targets = _egobuffer_targets(house, t).float()
            texts = [q["question"] for q in t.questions]
            for name, (head, qenc) in heads.items():
                logits = head.answer_batch(feats, qenc.encode_texts(texts))  # (Q, S, S)
                loss = sigmoid_focal_loss(logits, targets, gamma=2.0)
                (loss / accumulate).backward()
                losses[name].append(loss.item())
                if (st.step + 1) % accumulate == 0:
                    opts[name].step()
                    opts[name].zero_grad(set_to_none=True)
            if st.tick(mods, losses, 20):
                break
    st.maybe_save(mods, force=True)
    for name, (head, qenc) in heads.items():
        d = out / f"egobuffer-{name}"
        d.mkdir(exist_ok=True)
        head.eval().save_checkpoint(d / "egobuffer.safetensors")
        qenc.eval().save_checkpoint(d / "question.safetensors")
    return {
        "steps": st.step,
        "minutes": round(st.elapsed_s / 60, 1),
        "final_loss": {n: float(np.mean(v[-20:])) if v else None for n, v in losses.items()},
    }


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
    minutes: dict[str, float],
    say: Callable[[str], None] = log.info,
    restart: bool = False,
    pose_noise: str = "none",
    encoder_recolour: float = 0.0,
    encoder_height: bool = False,
    feat_upsample: int | None = None,
    encoder_init: str | Path | None = None,
    encoder_lr: float = 2e-3,
) -> dict:
    """Run ``stages`` in order; a stage whose output exists is skipped unless ``restart``.
    ``pose_noise`` (`models.pose_noise`): the memory, qa and egobuffer stages build memories
    from noisy poses (the paper's retraining study); the labels stay exact.
    ``encoder_init`` (an encoder checkpoint): the encoder stage fine-tunes it, at the peak
    learning rate ``encoder_lr``, instead of training a new one.
    ``feat_upsample`` (None: the encoder's own, 2 for a new one): the encoder's features are
    projected at this many times the network's resolution (4: the frame's full 320x240),
    written into ``encoder.safetensors``'s config before the later stages (the encoder's
    weights do not depend on it; the memory and the heads do, so retrain them)."""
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
                     "lr": encoder_lr, "init": init}  # fmt: skip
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
