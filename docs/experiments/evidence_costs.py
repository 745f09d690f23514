"""The class evidence's parts timed alone (docs/performance.md, "The class evidence").

    python3 docs/experiments/evidence_costs.py

A batch of 8 frames of 13 x 240 x 320 logits with 20,000 winning cells a frame: the gather of
the winners' logits (`Projection.at_winners`' indexing), the softmax and rounding
(`quantise_probs`), and one frame's sums into a 400,000-cell int16 evidence
(`models.memory._add_evidence`, 80% of the cells seen before). Prints ms a frame for each.
"""

from __future__ import annotations

import time

import torch

from models.memory import _add_evidence, quantise_probs


def per_frame_ms(fn, frames: int, reps: int = 10) -> float:
    fn()
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return (time.perf_counter() - t0) / reps * 1000 / frames


def main() -> None:
    torch.manual_seed(0)
    b, k, h, w, per = 8, 13, 240, 320, 20_000
    logits = torch.randn(b, k, h, w)
    frame = torch.sort(torch.randint(0, b, (b * per,)))[0]
    pixel = torch.randint(0, h * w, (b * per,))
    won = logits.reshape(b, k, -1)[frame, :, pixel]
    print("gather", round(per_frame_ms(lambda: logits.reshape(b, k, -1)[frame, :, pixel], b), 2))
    print("softmax and rounding", round(per_frame_ms(lambda: quantise_probs(won), b), 2))
    ev = torch.randint(0, 3000, (400_000, k), dtype=torch.int16)
    cells = torch.randperm(400_000)[:per]
    probs = quantise_probs(won[:per])
    hm = torch.randint(0, 1000, (per,), dtype=torch.int32)
    top = torch.randint(0, 1000, (per,), dtype=torch.int32)
    seen = torch.rand(per) < 0.8
    print("sums", round(per_frame_ms(lambda: _add_evidence(ev, cells, probs, hm, top, seen, 50),
                                     1, 50), 2))  # fmt: skip


if __name__ == "__main__":
    main()
