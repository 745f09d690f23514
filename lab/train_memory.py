"""The ``memory`` stage (SMNet GRU + decoder on short tours, encoder frozen) and its optional
sequels ``context`` and ``height``, which grow the memory decoder and train it on memories built
once, the GRU frozen.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import replace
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
    _grow_into,
    _houses,
    _Stage,
)
from lab.data import HouseData, load_house, tour_files
from lab.train_encoder import _seg_iou
from models.encoder import RGBDEncoder
from models.losses import masked_cross_entropy
from models.memory import MemoryConfig, SceneMemory, SceneMemoryModel
from models.pipeline import PipelineConfig
from models.projection import project
from sim.groundtruth import observed_cells
from sim.short_tours import ShortTour, cut_short_tours

# the memory stage's second phase: the GRU frozen, its decoder on short tours and those windows
MEMORY_DECODER_FROM_MINUTES = 20.0
MEMORY_MINUTES = 47.0  # the stage's default budget: with a steps budget, the phase starts at 20/47
# the memory decoder's context branch (`MemoryConfig.context_widths`) and the windows its stage
# trains on besides the short tours and QA_LONG_WINDOWS: (steps, crop cells)
CONTEXT_WIDTHS = (32, 64, 96)
CONTEXT_EXTRA_WINDOWS = ((800, 512),)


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
    minutes: float | Budget,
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
    mcfg = MemoryConfig(
        feat_dim=encoder.config.feat_dim,
        first_kernel=5,
        batch_norm=False,
        num_classes=encoder.config.num_classes,
    )  # the encoder's categories
    model = SceneMemoryModel(mcfg).train()
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    mods = {"model": model, "opt": opt}
    st.resume(mods)
    pcfg = PipelineConfig(height_gate_m=HEIGHT_GATE_M)
    houses = _houses(data / "train", rng, every=1, observed=False, pose_noise=pose_noise)
    losses: list[float] = []

    def decoder_phase() -> bool:
        return decoder_from_minutes is not None and st.past(decoder_from_minutes, MEMORY_MINUTES)

    while not st.done() and not decoder_phase():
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
            if st.tick(mods, {"loss": losses}, 20) or decoder_phase():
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
        "budget": str(st.budget),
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
    data: Path, out: Path, minutes: float | Budget, say: Callable[[str], None], **kw
) -> dict:  # fmt: skip
    """The memory decoder with its context branch (`CONTEXT_WIDTHS`, the branch at a 1e-3
    learning rate), trained as `_grow_decoder` says."""
    return _grow_decoder("context", {"context_widths": CONTEXT_WIDTHS}, data, out, minutes, say,
                         **{"context_lr": 1e-3, "seed": 3, **kw})  # fmt: skip


def train_height(
    data: Path, out: Path, minutes: float | Budget, say: Callable[[str], None], **kw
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
    minutes: float | Budget,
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
        "budget": str(st.budget),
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
