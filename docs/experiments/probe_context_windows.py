"""Session 8's probe (docs/models.md, "Session 8"): two memory decoders on windows of a val tour.

    python3 docs/experiments/probe_context_windows.py weights W data/val/val-00500.mcap

Builds, with the shipped encoder and GRU (the same in both folders: the context stage freezes
it) and the pipeline's 1/127 snapping, the memory of two random 800-step windows (640-cell
crops, rng 7) and of the window of frames 0-800, and prints each decoder's accuracy and mIoU
over the present classes on the window's observed cells.
"""

import json
import sys

import numpy as np
import torch

from models.data import load_house
from models.encoder import RGBDEncoder
from models.memory import SceneMemory, SceneMemoryModel
from models.pipeline import PipelineConfig
from models.projection import project
from models.train import HEIGHT_GATE_M, _short_tours, _window_inputs


class _FirstAtZero:
    """A generator whose first ``choice`` is the window starting at frame 0."""

    def __init__(self, seed: int) -> None:
        self.rng, self.first = np.random.default_rng(seed), True

    def choice(self, *args, **kwargs):
        if self.first:
            self.first = False
            return np.array([0])
        return self.rng.choice(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self.rng, name)


def scores(pred: np.ndarray, target: np.ndarray) -> dict:
    ious = [((pred == c) & (target == c)).sum() / ((pred == c) | (target == c)).sum()
            for c in range(13) if (target == c).any()]  # fmt: skip
    return {"acc": round(float((pred == target).mean()), 4), "miou": round(float(np.mean(ious)), 4)}


def main(old_dir: str, new_dir: str, tour: str) -> None:
    pcfg = PipelineConfig(height_gate_m=HEIGHT_GATE_M)
    encoder = RGBDEncoder.from_checkpoint(f"{old_dir}/encoder.safetensors").eval()
    old = SceneMemoryModel.from_checkpoint(f"{old_dir}/memory.safetensors").eval()
    new = SceneMemoryModel.from_checkpoint(f"{new_dir}/memory.safetensors").eval()
    house = load_house(tour, observed=False)
    windows = {"random": _short_tours(house, np.random.default_rng(7), 2, 800, 640),
               "frames 0-800": _short_tours(house, _FirstAtZero(7), 1, 800, 640)}  # fmt: skip
    out: dict = {}
    with torch.no_grad():
        for kind, tours in windows.items():
            for t in tours:
                feats, depth, c2w, sem = _window_inputs(house, t, encoder)
                state = SceneMemory.create(old.config.mem_dim, t.geom, pcfg.temporal_bins)
                proj = project(feats, depth, house.intr, c2w, t.geom, pcfg.max_depth_m,
                               pcfg.max_above_camera_m, encoder.config.feat_upsample)  # fmt: skip
                old.step(state, proj, pcfg.memory_quant, pcfg.height_gate_m)
                obs = state.observed_map().numpy()
                row = {"start": int(t.start)}
                for name, model in (("old", old), ("new", new)):
                    pred = model.decode(model.decoder_input(state)).argmax(1)[0].numpy()
                    row[name] = scores(pred[obs], sem.numpy()[obs])
                out.setdefault(kind, []).append(row)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:4])
