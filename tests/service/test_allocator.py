"""`service._allocator`: with it, the blocks of a batch's tensors are reused from one batch to
the next without page faults; without it, glibc maps fresh pages for each block that is a
little larger than the last one freed (a growing map's tensors). Counted in a fresh process
each (the setting is process-wide), by page faults, not time."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from service._local_server import repo_env

PROBE = """
import json, resource, threading
import torch
from service._allocator import tune_allocator
tuned = tune_allocator()
faults = []
def batches():  # on a worker thread, as the service's ingest
    for k in range(10):  # a batch: four 16 MB tensors of a growing map, larger each time
        f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        live = [torch.ones((4 << 20) + k * (16 << 10)) for _ in range(4)]
        del live
        faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
worker = threading.Thread(target=batches)
worker.start()
worker.join()
print(json.dumps({"tuned": tuned, "faults": faults}))
"""

linux_glibc = pytest.mark.skipif(
    not sys.platform.startswith("linux") or os.confstr("CS_GNU_LIBC_VERSION") is None,
    reason="glibc's malloc only",
)


def _probe(**env: str) -> dict:
    base = {k: v for k, v in repo_env(**env).items() if k != "GLIBC_TUNABLES" or k in env}
    out = subprocess.run([sys.executable, "-c", PROBE], env=base, capture_output=True,
                         text=True, check=True, timeout=120)  # fmt: skip
    return json.loads(out.stdout)


@linux_glibc
def test_tuned_malloc_reuses_a_batchs_blocks_without_page_faults() -> None:
    plain = _probe(EMQA_MALLOC_TUNING="0")
    tuned = _probe()
    assert plain["tuned"] is False and tuned["tuned"] is True
    pages = (16 << 20) // os.sysconf("SC_PAGE_SIZE")
    # glibc's default: each block is a fresh mapping, its pages faulted in, every batch
    assert min(plain["faults"]) >= 4 * pages, plain
    # tuned: once the heap holds a batch (a few batches in), the next batches reuse it
    assert max(tuned["faults"][-3:]) < pages // 8, tuned


@linux_glibc
def test_the_users_own_malloc_tunables_are_left_alone() -> None:
    got = _probe(GLIBC_TUNABLES="glibc.malloc.trim_threshold=262144")
    assert got["tuned"] is False
