"""Session 11's check of the part-wise ingest (notes of issue 7): a tour ingested in parts, each
part starting from a copy of the memory as `service.ingest.MemoryManager` does, against one pass.

    python3 docs/experiments/part_copy_check.py TOUR.mcap [PART_FRAMES]

``TOUR.mcap`` is written first if missing (test house 3, 400 frames, as `emqa bench` renders).
Prints, for the engine's copy and for the copy as it was before session 11 (without the
height gate's tops), the fraction of observed cells whose GRU state and decoded class differ
from one pass, with the shipped weights.
"""

import sys
from pathlib import Path

import torch

from models.memory import SceneMemory
from models.pipeline import Pipeline
from models.temporal import TemporalState
from service.engine import MemoryEngine
from sim.world import WorldConfig, write_tour
from storage.tourfile import read_frames


def _old_copy(s: SceneMemory) -> SceneMemory:
    t = s.temporal
    return SceneMemory(s.geom, s.features.clone(), s.observed.clone(),
                       TemporalState(t.bits.clone(), t.shift, t.n_frames))  # fmt: skip


def main(tour: Path, part_frames: int = 40) -> None:
    if not tour.exists():
        write_tour(3, tour, "test", WorldConfig(), max_frames=400)
    engine = MemoryEngine(Pipeline.from_dir("weights"), "check")
    frames = list(read_frames(tour))
    runs = {}
    for name, copy in (("one pass", None), ("engine", MemoryEngine.clone), ("before", _old_copy)):
        state = engine.new_state()
        if copy is None:
            engine.ingest(state, frames)
        for lo in range(0, len(frames), part_frames) if copy else ():
            state = copy(state)
            engine.ingest(state, frames[lo : lo + part_frames])
        with torch.no_grad():
            labels = engine.pipeline.memory_model.decode(state.feature_map()).argmax(1)[0]
        runs[name] = (state, labels)
    one, one_labels = runs.pop("one pass")
    seen = one.observed
    for name, (state, labels) in runs.items():
        states = ((state.features - one.features).abs().amax(1) > 1e-3)[seen].float().mean()
        classes = (labels != one_labels).reshape(-1)[seen].float().mean()
        print(f"{name}: {len(frames)} frames in {part_frames}-frame parts; observed cells "
              f"whose state differs from one pass {states:.4f}, whose decoded class differs "
              f"{classes:.4f}")  # fmt: skip


if __name__ == "__main__":
    main(Path(sys.argv[1]), *(int(a) for a in sys.argv[2:3]))
