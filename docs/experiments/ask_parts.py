"""Where a question's time goes (docs/performance.md, "Batching 8 questions"): 8 different
questions on `emqa bench`'s synthetic SIDE x SIDE memory, answered one by one and together,
three times, with the LingUNet decoder's and the instance timing's share timed; then
`torch.profiler`'s top operators over 8 questions one by one.

    python3 docs/experiments/ask_parts.py [SIDE]   # 500

The shipped weights, the fast path, the service's allocator settings; the memory's shared
part is computed before (cached).
"""

from __future__ import annotations

import sys
import time

from torch.profiler import ProfilerActivity, profile

from models.pipeline import Pipeline
from service._allocator import tune_allocator
from service.bench import _questions, synthetic_memory


def main(side: int) -> None:
    tune_allocator()
    pipe = Pipeline.from_dir("weights")
    state, qs = synthetic_memory(pipe, side), _questions()[:8]
    pipe.answer_many(state, qs)  # the shared part, cached
    spent: dict[str, float] = {}

    def timed(name: str, fn):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                spent[name] = spent.get(name, 0.0) + time.perf_counter() - t0

        return wrapper

    pipe.timing_logits = timed("timing", pipe.timing_logits)
    pipe.lingunet.decode = timed("decoder", pipe.lingunet.decode)
    for _ in range(3):
        for label, batches in (("one by one", [[q] for q in qs]), ("together", [qs])):
            spent.clear()
            t0 = time.perf_counter()
            for b in batches:
                pipe.answer_many(state, b)
            total = 1000 * (time.perf_counter() - t0)
            parts = ", ".join(f"{k} {1000 * v:.0f}" for k, v in spent.items())
            print(f"{label}: {total:.0f} ms ({parts} ms)")
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for q in qs:
            pipe.answer_many(state, [q])
    print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=12))


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 500)
