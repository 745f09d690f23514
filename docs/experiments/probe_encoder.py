"""Session 9's probe (docs/models.md, "Session 9"): an encoder's segmentation on whole tours.

    python3 docs/experiments/probe_encoder.py weights val-00500-800.mcap test-01000-800.mcap ...

For each tour, 64 frames evenly spaced (every 5th frame read, as `models.train._eval_encoder`
reads a val tour), prints the encoder's pixel accuracy, its mIoU over the classes present
(`models.train._seg_iou`) and what the void pixels (walls, floors) are taken for.
"""

import sys

import numpy as np
import torch

from models.data import load_house
from models.encoder import RGBDEncoder
from models.train import _seg_iou
from storage.conventions import CATEGORIES

NAMES = ("void", *CATEGORIES)


def main(weights: str, tours: list[str], n: int = 64) -> None:
    model = RGBDEncoder.from_checkpoint(f"{weights}/encoder.safetensors").eval()
    for tour in tours:
        house = load_house(tour, 5, None, False)
        idx = np.linspace(0, len(house) - 1, n).astype(int)
        with torch.no_grad():
            h = model.config.height_input
            pred = np.concatenate([model(*house.tensors(idx[lo : lo + 8], h))[0].argmax(1).numpy()
                                   for lo in range(0, n, 8)])  # fmt: skip
        target = house.labels[idx]
        q = _seg_iou(pred, target)
        void = np.bincount(pred[target == 0], minlength=len(NAMES)) / max((target == 0).sum(), 1)
        top = ", ".join(f"{NAMES[k]} {void[k]:.3f}" for k in np.argsort(-void)[:3])
        print(f"{tour}: pixel accuracy {q['pixel_acc']:.3f} mIoU {q['miou']:.3f}; void -> {top}")


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2:])
