"""The first question after an ingest (docs/performance.md, "Memories prepared while idle"): `emqa
serve` on a free port, the tour POSTed as parts, then after WAIT_S seconds of idle two
questions, each timed from the client.

    python3 docs/experiments/first_ask.py TOUR.mcap [PART_FRAMES [WAIT_S]]   # 40, 3

The server is ``python -m service.cli serve`` started in the current directory, which comes
first on its path: so the commit before a change is measured from a worktree of it, ``cd
WORKTREE && python3 /path/to/first_ask.py ...`` (its code, its weights).
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import httpx

from service._local_server import Server, repo_env
from service.bench import write_parts
from storage.tourfile import read_frames


def main(tour: Path, part_frames: int, wait_s: float) -> None:
    work = Path(tempfile.mkdtemp(prefix="first-ask-"))
    parts = write_parts(list(read_frames(tour)), part_frames, work)
    srv = Server(["--data-dir", str(work / "data")], work / "server.log", env=repo_env())
    try:
        srv.wait_up()
        with httpx.Client(base_url=srv.url, timeout=120) as c:
            tid = c.post("/tours", json={"name": "first-ask"}).json()["id"]
            for k, p in enumerate(parts, start=1):
                c.post(f"/tours/{tid}/frames", params={"part": k}, content=p.read_bytes(),
                       headers={"content-type": "application/octet-stream"}).raise_for_status()
            while c.get(f"/tours/{tid}").json()["ingest"]["running"]:
                time.sleep(0.2)
            time.sleep(wait_s)
            ms = []
            for q in ("where did you see the bed?", "where did you first see the bed?"):
                t0 = time.perf_counter()
                c.post(f"/tours/{tid}/ask", json={"question": q}).raise_for_status()
                ms.append(round(1000 * (time.perf_counter() - t0), 1))
    finally:
        srv.stop()
    print(f"first ask {ms[0]} ms, second {ms[1]} ms ({wait_s} s after the ingest)")


if __name__ == "__main__":
    a = sys.argv[1:]
    main(Path(a[0]), int(a[1]) if len(a) > 1 else 40, float(a[2]) if len(a) > 2 else 3.0)
