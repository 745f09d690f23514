"""The ``egobuffer`` stage: the EgoBuffer baselines' heads on the short tours' camera windows,
the encoder frozen.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from lab._stage import CROP, Budget, _houses, _Stage
from lab.data import HouseData
from lab.train_memory import _short_tours, _window_inputs
from lab.train_qa import _optimise_heads
from models.baselines import (
    EgoBuffer,
    EgoBufferConfig,
    EgoBufferMode,
    egobuffer_feats,
)
from models.encoder import RGBDEncoder
from models.losses import sigmoid_focal_loss
from models.question import QuestionEncoder
from sim.short_tours import ShortTour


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
    minutes: float | Budget,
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
        "budget": str(st.budget),
        "minutes": round(st.elapsed_s / 60, 1),
        "final_loss": {n: float(np.mean(v[-20:])) if v else None for n, v in losses.items()},
    }
