"""Crash points for the reliability suite: the process SIGKILLs itself right after a named step
of the write path, to prove that what was acknowledged survives a crash there.

Off unless the server's *environment* names a step (nothing a client sends can arm it)::

    EMQA_CRASH_AT=part:fsynced        # the first time a part file is fsynced, before its rename
    EMQA_CRASH_AT=memory:renamed@3    # the third time a memory file is renamed

The steps are listed in ``STEPS`` (docs/reliability.md describes each).
"""

from __future__ import annotations

import os
import signal
import threading

__all__ = ["ENV", "STEPS", "crash_point"]

ENV = "EMQA_CRASH_AT"

STEPS = (
    "part:received",  # a POSTed part is in its temporary file, not yet validated
    "part:written",  # validated, before the part file's fsync
    "part:fsynced",  # after its fsync, before the rename
    "part:renamed",  # after the rename, before the directory's fsync
    "part:dir-fsynced",  # the file is durable, its index rows are not committed
    "part:indexed",  # the index is committed, the answer is not sent
    "upload:chunk-written",  # a PATCHed chunk is written, not fsynced
    "memory:written",  # a memory file is written, not fsynced
    "memory:fsynced",
    "memory:renamed",
    "memory-info:renamed",  # memory.json switched, the old memory file not yet removed
    "memory:saved",  # memory saved, the index's progress not yet updated
)

_hits: dict[str, int] = {}  # how often each armed step was reached (the hook's only state)
_lock = threading.Lock()


def crash_point(step: str) -> None:
    """SIGKILL this process if ``EMQA_CRASH_AT`` names ``step`` (and this is its N-th hit)."""
    armed = os.environ.get(ENV)
    if not armed:
        return
    name, _, nth = armed.partition("@")
    if name != step:
        return
    with _lock:
        _hits[step] = _hits.get(step, 0) + 1
        hit = _hits[step]
    if hit == int(nth or 1):
        os.kill(os.getpid(), signal.SIGKILL)
