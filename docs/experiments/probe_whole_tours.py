"""Session 9's probe (docs/models.md, "Session 9"): two memory decoders on whole tours.

    python3 docs/experiments/probe_whole_tours.py weights W val-00500-800.mcap ...

Builds each tour's memory as the evaluation does (the first folder's pipeline: encoder, GRU,
1/127 snapping, height gate; on the ground truth's grid) and, after 100, 200 and 400 frames
and the whole tour, prints each decoder's accuracy, mIoU and per-class IoU over the observed
cells. The two folders must share the encoder and the GRU, as the decoder-only stages
(``emqa train --stage context|height``) keep them.
"""

import sys

import numpy as np
import torch

from models.data import load_house
from models.memory import SceneMemory, SceneMemoryModel
from models.pipeline import Frames, Pipeline
from storage.conventions import CATEGORIES

NAMES = ("void", *CATEGORIES)


def scores(pred: np.ndarray, target: np.ndarray) -> str:
    ious = {NAMES[c]: round(float(((pred == c) & (target == c)).sum()
                                  / ((pred == c) | (target == c)).sum()), 3)
            for c in range(len(NAMES)) if (target == c).any()}  # fmt: skip
    return f"acc {np.mean(pred == target):.3f} miou {np.mean(list(ious.values())):.3f} {ious}"


def main(old_dir: str, new_dir: str, tours: list[str]) -> None:
    pipe = Pipeline.from_dir(old_dir)
    decoders = {d: SceneMemoryModel.from_checkpoint(f"{d}/memory.safetensors").eval()
                for d in (old_dir, new_dir)}  # fmt: skip
    for tour in tours:
        house = load_house(tour, observed=False)
        geom = house.gt.geom
        state = SceneMemory.create(pipe.memory_model.config.mem_dim, geom, pipe.cfg.temporal_bins)
        poses = torch.from_numpy(house.model_poses())
        done = 0
        with torch.no_grad():
            for upto in (100, 200, 400, len(house)):
                for lo in range(done, upto, 16):
                    idx = np.arange(lo, min(lo + 16, upto))
                    rgb, depth = house.tensors(idx)
                    pipe.update_memory(state, Frames(rgb, depth, poses[idx], house.intr))
                done = upto
                assert state.geom == geom, "the tour left its ground truth's grid"
                obs = state.observed_map().numpy()
                print(f"{tour} frames {upto} floor {state.floor_mm()} mm")
                for d, model in decoders.items():
                    pred = model.decode(model.decoder_input(state)).argmax(1)[0].numpy()
                    print(f"  {d}: {scores(pred[obs], house.gt.semantic_map[obs])}", flush=True)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3:])
