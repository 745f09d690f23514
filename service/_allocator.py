"""The C allocator set for a process that runs the models (glibc's malloc, Linux).

glibc serves a block of 128 kB or more (a threshold that rises, up to 32 MB, only after such a
block is freed) with a fresh mmap, gives freed memory at the heap's top back to the kernel
above twice that, and gives each thread that allocates an arena of its own, made of 64 MB heaps
that are unmapped whenever one is wholly free. A pipeline's tensors are mostly megabytes, new
every batch, and a little larger as the map grows, and the service runs the models on worker
threads: so every batch touched fresh pages, each page faulted in and zeroed by the kernel.

`tune_allocator` fixes the mmap threshold at glibc's largest (32 MB), keeps up to 1 GB of freed
memory in the process, and puts every thread on the one main arena (whose heap is never
unmapped), so the same blocks serve the next batch. Measured on the 2-core AVX2 EPYC
(docs/performance.md, the allocator): `emqa serve` ingesting a 160-frame tour over HTTP took
7,000-8,300 page faults a frame before and about 1,000 after, 13.7 against 10.5 CPU seconds,
and 18.5-20.0 against 23.8-25.4 frames/s; the same peak resident size (865 against 802 MB).
A question on a 1000x1000 map took 15,000-25,000 faults before and 2,600-3,300 after (the
rest are blocks over 32 MB, which glibc always maps afresh).

Nothing is changed where the user already set glibc's malloc tunables (``GLIBC_TUNABLES``), on
another C library, or with ``EMQA_MALLOC_TUNING=0``.
"""

from __future__ import annotations

import ctypes
import functools
import logging
import os
import sys

__all__ = ["MMAP_THRESHOLD", "TRIM_THRESHOLD", "tune_allocator"]

log = logging.getLogger(__name__)

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD, M_ARENA_MAX = -1, -3, -8  # glibc's malloc.h
MMAP_THRESHOLD = 32 << 20  # the largest glibc accepts on 64-bit (HEAP_MAX_SIZE / 2)
TRIM_THRESHOLD = 1 << 30

@functools.cache
def tune_allocator() -> bool:
    """Set glibc's arenas and its mmap and trim thresholds for this process (module doc),
    once; returns whether they are set."""
    if os.environ.get("EMQA_MALLOC_TUNING", "1") == "0":
        return False
    if "glibc.malloc." in os.environ.get("GLIBC_TUNABLES", ""):
        log.info("GLIBC_TUNABLES sets malloc: the allocator is left as it is")
        return False
    if not sys.platform.startswith("linux"):
        return False
    try:
        mallopt = ctypes.CDLL("libc.so.6").mallopt
    except (OSError, AttributeError):  # not glibc (musl has no mallopt of these)
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return all(mallopt(k, v) == 1 for k, v in ((M_ARENA_MAX, 1),
               (M_MMAP_THRESHOLD, MMAP_THRESHOLD), (M_TRIM_THRESHOLD, TRIM_THRESHOLD)))  # fmt: skip
