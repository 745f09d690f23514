"""The C allocator's settings measured (`service._allocator`, docs/performance.md, "The C
allocator"): page faults, CPU time and frames/s with glibc's default malloc and with the
tuning, each in a fresh process (``EMQA_MALLOC_TUNING=0`` / unset), one after the other.

    python3 docs/experiments/malloc_faults.py ingest TOUR.mcap [FRAMES]   # in process
    python3 docs/experiments/malloc_faults.py thread TOUR.mcap [FRAMES]   # on a worker thread
    python3 docs/experiments/malloc_faults.py serve TOUR.mcap PART_FRAMES # emqa serve, HTTP
    python3 docs/experiments/malloc_faults.py ask SIDE                    # 30 warm questions

``ingest`` and ``thread`` run the service's `Pipeline.update_memory` on 16-frame chunks (the
encoder in batches of ``encode_batch``) over the tour's first FRAMES frames (160), twice;
``serve`` POSTs the tour as parts to `emqa serve` and polls ``GET /tours/{id}`` every 50 ms
until the memory holds every frame (the server's faults and CPU seconds from /proc); ``ask``
times `emqa bench`'s ask (answer, mask, regions, PNG) on its synthetic SIDE x SIDE memory.
The shipped weights; run it with nothing else on the CPU.
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path


def _faults() -> int:
    return resource.getrusage(resource.RUSAGE_SELF).ru_minflt


def _ingest(tour: str, n: int, on_thread: bool) -> list[dict]:
    from models.pipeline import Pipeline
    from service.engine import _frames
    from storage.tourfile import read_frames

    pipe = Pipeline.from_dir("weights")
    frames = list(read_frames(tour))[:n]
    out: list[dict] = []

    def run() -> None:
        for _ in range(2):
            state, f0, t0 = pipe.new_state(), _faults(), time.perf_counter()
            for lo in range(0, len(frames), 16):
                pipe.update_memory(state, _frames(frames[lo : lo + 16]))
            out.append({"fps": round(len(frames) / (time.perf_counter() - t0), 1),
                        "faults_a_frame": (_faults() - f0) // len(frames)})  # fmt: skip

    if on_thread:
        worker = threading.Thread(target=run)
        worker.start()
        worker.join()
    else:
        run()
    return out


def _serve(tour: str, part_frames: int) -> list[dict]:
    import httpx

    from service._local_server import Server, repo_env
    from service.bench import write_parts
    from storage.tourfile import read_frames

    work = Path(tempfile.mkdtemp(prefix="malloc-faults-"))
    frames = list(read_frames(tour))
    parts = write_parts(frames, part_frames, work)
    srv = Server(["--data-dir", str(work / "data")], work / "server.log", env=repo_env())
    try:
        srv.wait_up()
        stat = Path(f"/proc/{srv.proc.pid}/stat")

        def counters() -> tuple[int, float]:
            f = stat.read_text().split(")")[1].split()
            return int(f[7]), (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")

        with httpx.Client(base_url=srv.url, timeout=120) as c:
            tid = c.post("/tours", json={"name": "malloc"}).json()["id"]
            (f0, c0), t0 = counters(), time.perf_counter()
            for k, p in enumerate(parts, start=1):
                c.post(f"/tours/{tid}/frames", params={"part": k}, content=p.read_bytes(),
                       headers={"content-type": "application/octet-stream"}).raise_for_status()
            while True:
                body = c.get(f"/tours/{tid}").json()
                if body["status"] != "ingesting" and not body["ingest"]["running"]:
                    break
                time.sleep(0.05)
            (f1, c1), wall = counters(), time.perf_counter() - t0
        peak = next(ln for ln in Path(f"/proc/{srv.proc.pid}/status").read_text().splitlines()
                    if ln.startswith("VmHWM"))  # fmt: skip
    finally:
        srv.stop()
    return [{"fps": round(len(frames) / wall, 1), "faults_a_frame": (f1 - f0) // len(frames),
             "server_cpu_s": round(c1 - c0, 1), "server_peak_rss": peak.split(":")[1].strip()}]


def _ask(side: int) -> list[dict]:
    import numpy as np

    from models.pipeline import Pipeline
    from service.bench import _ask_once, _questions, synthetic_memory

    pipe = Pipeline.from_dir("weights")
    state, qs = synthetic_memory(pipe, side), _questions()
    _ask_once(pipe, state, qs[0])  # the cold one
    f0 = _faults()
    ms = [_ask_once(pipe, state, qs[k % len(qs)]) for k in range(30)]
    return [{"p50_ms": round(float(np.percentile(ms, 50)), 1),
             "p99_ms": round(float(np.percentile(ms, 99)), 1),
             "faults_an_ask": (_faults() - f0) // 30}]  # fmt: skip


def _child(mode: str, args: list[str]) -> None:
    from service._allocator import tune_allocator

    tuned = tune_allocator()
    if mode in ("ingest", "thread"):
        rows = _ingest(args[0], int(args[1]) if len(args) > 1 else 160, mode == "thread")
    elif mode == "serve":
        rows = _serve(args[0], int(args[1]))
    else:
        rows = _ask(int(args[0]))
    print(json.dumps({"tuned": tuned, "runs": rows}))


def main(mode: str, args: list[str]) -> None:
    for tuning in ("0", "1"):
        env = {**os.environ, "EMQA_MALLOC_TUNING": tuning, "MALLOC_FAULTS_CHILD": "1"}
        out = subprocess.run([sys.executable, __file__, mode, *args], env=env, check=True,
                             capture_output=True, text=True).stdout  # fmt: skip
        got = json.loads(out.strip().splitlines()[-1])
        print(("tuned  " if got["tuned"] else "default"), mode, *args, got["runs"], flush=True)


if __name__ == "__main__":
    if os.environ.get("MALLOC_FAULTS_CHILD"):
        _child(sys.argv[1], sys.argv[2:])
    else:
        main(sys.argv[1], sys.argv[2:])
