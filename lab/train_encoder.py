"""The ``encoder`` stage: the RGB-D encoder on 13-class egocentric segmentation, pixel-wise CE
with class weights, categories recoloured at random (`recolour_categories`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from lab._stage import Budget, _autocast, _houses, _Stage
from lab.data import HouseData, load_house, tour_files
from models.encoder import EncoderConfig, RGBDEncoder
from storage.conventions import PAPER_NUM_CLASSES


def _seg_iou(pred: np.ndarray, target: np.ndarray) -> dict[str, float]:
    """Pixel accuracy and mean IoU over the classes present (void included)."""
    ious = []
    for c in range(int(max(pred.max(), target.max())) + 1):
        p, t = pred == c, target == c
        union = (p | t).sum()
        if t.any():
            ious.append((p & t).sum() / union)
    return {"pixel_acc": float((pred == target).mean()), "miou": float(np.mean(ious))}


def _eval_encoder(model: RGBDEncoder, house: HouseData, n: int = 48) -> dict[str, float]:
    model.eval()
    dev = next(model.parameters()).device
    idx = np.linspace(0, len(house) - 1, n).astype(int)
    preds = []
    with torch.no_grad(), _autocast(dev):
        for lo in range(0, n, 8):
            rgb, depth = house.tensors(idx[lo : lo + 8], model.config.height_input)
            logits = model(rgb.to(dev), depth.to(dev))[0]
            preds.append(logits.float().argmax(1).cpu().numpy())
    model.train()
    return _seg_iou(np.concatenate(preds), house.labels[idx])


def _class_weights(labels: np.ndarray, num_classes: int, max_weight: float = 4.0) -> torch.Tensor:
    """(num_classes,) CE weights: void 1, a class (void frequency / its frequency) ** 0.25, at
    most ``max_weight`` (classes absent from ``labels`` get the most)."""
    freq = np.bincount(labels.reshape(-1), minlength=num_classes).astype(np.float64)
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
    minutes: float | Budget,
    say: Callable[[str], None],
    batch: int = 16,
    lr: float = 2e-3,
    seed: int = 0,
    crop: tuple[int, int] | None = None,
    input_scale: float = 0.5,
    recolour: float = 0.0,
    height_input: bool = False,
    init: Path | None = None,
    device: torch.device | str = "cpu",
    num_classes: int = PAPER_NUM_CLASSES,
) -> dict:
    """Segmentation on whole frames run at ``input_scale`` (or random ``crop`` windows);
    ``recolour``: `recolour_categories`' probability (the shipped encoder: 0.5);
    ``height_input``: `EncoderConfig.height_input` (on in the shipped encoder); ``init``: an
    encoder checkpoint to start from (a fine-tune: its configuration, ``height_input``
    included, and its weights), else a new network of ``num_classes`` classes (void
    included: 13 for the paper's categories, 31 for all of `storage.conventions`).
    ``device``: where the network trains (the frames are read, cropped and recoloured on the
    CPU, then moved there in one copy a batch); the checkpoint is written from CPU copies as
    on the CPU."""
    device = torch.device(device)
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
            input_scale=input_scale,
            out_stride=2,
            feat_upsample=2,
            height_input=height_input,
            num_classes=num_classes,
        )
        model = RGBDEncoder(cfg).train()
    model.to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    mods = {"model": model, "opt": opt}
    st.resume(mods)
    houses = _houses(data / "train", rng, every=3, observed=False)
    weight = None
    losses: list[float] = []
    while not st.done():
        house = next(houses)
        if weight is None:
            weight = _class_weights(house.labels, model.config.num_classes)
        if int(house.labels.max()) >= model.config.num_classes:
            raise ValueError(
                f"the training tours label class {int(house.labels.max())}, the encoder has "
                f"{model.config.num_classes} classes: train with the world's categories "
                f"(emqa train --categories all for tours made with --categories all)"
            )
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
            frac = st.fraction  # cosine decay over the budget
            for g in opt.param_groups:
                g["lr"] = lr * (0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * frac)))
            rgb, depth, labels = rgb.to(device), depth.to(device), labels.to(device)
            if input_scale != 1.0:  # the loss at the network's size: 4x fewer pixels
                rgb, depth = model.scale_input(rgb, depth)
                labels = F.interpolate(labels[:, None].float(), size=rgb.shape[-2:],
                                       mode="nearest")[:, 0].long()  # fmt: skip
            with _autocast(device):
                logits = model.forward_scaled(rgb, depth)[0]
            loss = F.cross_entropy(logits.float(), labels, weight=weight.to(device))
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
        "budget": str(st.budget),
        "minutes": round(st.elapsed_s / 60, 1),
        "val": quality,
        "final_loss": float(np.mean(losses[-50:])) if losses else None,
        "recolour": recolour,
        "height_input": height_input,
        "lr": lr,
        "init": None if init is None else str(init),
        "device": str(device),
    }
