"""``emqa reliability``: the reliability suite, each part against the real server or the real
readers, printing figures (docs/reliability.md). CI runs the same parts, shorter, as tests
(tests/service/test_reliability.py).

Parts: ``crash`` (kill -9 during ingest), ``files`` (truncation, bit flips, decompression
bombs), ``api`` (schemathesis, authenticated), ``load`` (concurrent asks and uploads with the
shipped weights), ``slow`` (slow clients and the header timeout).
"""

from __future__ import annotations

import platform
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

__all__ = ["PARTS", "run_suite"]

PARTS = ("crash", "files", "api", "load", "slow")


def _machine() -> dict:
    import os

    return {"cpus": os.cpu_count(), "python": platform.python_version(),
            "platform": platform.platform()}  # fmt: skip


def run_suite(
    quick: bool, parts: tuple[str, ...] = PARTS, say: Callable[[str], None] = lambda m: None,
    work: Path | None = None,
) -> dict:  # fmt: skip
    """Run the chosen parts (quick: CI sizes) and return their figures."""
    from service.reliability._tour import make_parts

    result: dict = {"quick": quick, "machine": _machine(), "started": time.strftime(
        "%Y-%m-%dT%H:%M:%SZ", time.gmtime())}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="emqa-reliability-") as tmp:
        w = Path(work) if work else Path(tmp)
        w.mkdir(parents=True, exist_ok=True)
        small = make_parts(w / "tour", 24 if quick else 32, 3 if quick else 4)
        for part in parts:
            t0 = time.perf_counter()
            say(f"{part}: running")
            result[part] = _run_part(part, quick, w / part, small, say)
            result[part]["part_seconds"] = round(time.perf_counter() - t0, 1)
            say(f"{part}: done in {result[part]['part_seconds']} s")
    return result


def _run_part(part: str, quick: bool, w: Path, small, say: Callable[[str], None]) -> dict:
    w.mkdir(parents=True, exist_ok=True)
    if part == "crash":
        from service.reliability.crash import run_crash

        return run_crash(w, small, quick, 1 if quick else 20, say)
    if part == "files":
        from service.reliability.files import run_files

        return run_files(small.paths[0], w, quick)
    if part == "api":
        from service.reliability.api import run_api

        return run_api(w, small.paths[0], 8 if quick else 60)
    if part == "load":
        from service.reliability._tour import make_parts
        from service.reliability.load import run_load
        from sim.world import WorldConfig, write_tour

        ask_tour = w / "ask.mcap"  # the shipped weights' frame size, a held-out house
        write_tour(1001, ask_tour, "test", WorldConfig(), max_frames=40 if quick else 200)
        uploads = make_parts(w / "uploads", 24, 6, seed=7, config=WorldConfig())
        out = {"mixed": run_load(w, ask_tour, uploads, 32, 5 if quick else 30)}
        if not quick:
            out["asks_only"] = run_load(w, ask_tour, uploads, 32, 30, ask_share=1.0)
            # a bound sized for the p99 target: about 1 s of the measured ask throughput
            out["mixed_bound_8"] = run_load(w, ask_tour, uploads, 32, 30, max_pending_asks=8)
        return out
    if part == "slow":
        from service.reliability.slow import run_slow

        out = run_slow(w, 20 if quick else 50, 1.0 if quick else 2.0)
        if not quick:  # the control: the same attack with a bound far past the clients' wait
            out["control_without_bound"] = run_slow(w, 50, 2.0, server_timeout_s=3600)
        return out
    raise ValueError(f"unknown part {part!r}; the parts are {', '.join(PARTS)}")
