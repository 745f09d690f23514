"""An encoder's probe (docs/models.md, "Ablations"): an encoder's segmentation on whole tours.

    python3 docs/experiments/probe_encoder.py [--flip] weights val-00500-800.mcap ...

For each tour, 64 frames evenly spaced (every 5th frame read, as `lab.train_encoder._eval_encoder`
reads a val tour), prints the encoder's pixel accuracy, its mIoU over the classes present
(`lab.train_encoder._seg_iou`) and what the void pixels (walls, floors) are taken for. ``--flip``
also prints the mIoU of the test-time mirroring that `PipelineConfig.encoder_flip` applies
(the mean of the frame's and its mirror's logits, the mirror's mirrored back) and, at the end,
both means.
"""

import sys

import numpy as np
import torch

from lab.data import load_house
from lab.train_encoder import _seg_iou
from models.encoder import RGBDEncoder
from storage.conventions import CATEGORIES

NAMES = ("void", *CATEGORIES)


def main(weights: str, tours: list[str], flip: bool = False, n: int = 64) -> None:
    model = RGBDEncoder.from_checkpoint(f"{weights}/encoder.safetensors").eval()
    means: dict[str, list[float]] = {"plain": [], "flip": []}
    for tour in tours:
        house = load_house(tour, 5, None, False)
        idx = np.linspace(0, len(house) - 1, n).astype(int)
        plain, mirrored = [], []
        with torch.no_grad():
            for lo in range(0, n, 8):
                rgb, depth = house.tensors(idx[lo : lo + 8], model.config.height_input)
                logits = model(rgb, depth)[0]
                plain.append(logits.argmax(1).numpy())
                if flip:
                    back = model(rgb.flip(-1), depth.flip(-1))[0].flip(-1)
                    mirrored.append((logits + back).argmax(1).numpy())
        pred, target = np.concatenate(plain), house.labels[idx]
        q = _seg_iou(pred, target)
        void = np.bincount(pred[target == 0], minlength=len(NAMES)) / max((target == 0).sum(), 1)
        top = ", ".join(f"{NAMES[k]} {void[k]:.3f}" for k in np.argsort(-void)[:3])
        line = f"{tour}: pixel accuracy {q['pixel_acc']:.3f} mIoU {q['miou']:.3f}; void -> {top}"
        means["plain"].append(q["miou"])
        if flip:
            means["flip"].append(_seg_iou(np.concatenate(mirrored), target)["miou"])
            line += f"; mirrored mean mIoU {means['flip'][-1]:.3f}"
        print(line, flush=True)
    if flip:
        print("mean mIoU: " + ", ".join(f"{k} {np.mean(v):.4f}" for k, v in means.items()))


if __name__ == "__main__":
    args = sys.argv[1:]
    with_flip = "--flip" in args
    args = [a for a in args if a != "--flip"]
    main(args[0], args[1:], with_flip)
