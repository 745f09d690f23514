"""Part 1: kill -9 of the real server during ingest, at every step of the write path and at
random times; after a restart every acknowledged part is there byte for byte, no temporary
file is left, and resuming completes the tour with the memory of an uninterrupted ingest.

A kill point is a step of ``storage.CRASH_STEPS`` and its N-th occurrence (the server is
started with ``EMQA_CRASH_AT`` in its environment and SIGKILLs itself there), or a SIGKILL
sent from outside after a random delay. Parts go up as one POST each, or (``patch``) as
resumable uploads in three chunks.
"""

from __future__ import annotations

import hashlib
import json
import random
import signal
import subprocess
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
from safetensors import safe_open

from service._local_server import Server, repo_env
from service.reliability._tour import Parts, sha256_bytes
from storage import CRASH_ENV

__all__ = ["KillPoint", "kill_points", "run_crash"]

MCAP = {"content-type": "application/octet-stream"}
PATCH = {"content-type": "application/offset+octet-stream"}
_STEP_MODES = {"upload:chunk-written": "patch"}


@dataclass(frozen=True)
class KillPoint:
    step: str | None  # None: SIGKILL from outside after ``delay_s``
    nth: int = 1
    mode: str = "post"  # or "patch"
    delay_s: float = 0.0

    @property
    def label(self) -> str:
        if self.step is None:
            return f"random {self.delay_s:.2f}s ({self.mode})"
        return f"{self.step}@{self.nth} ({self.mode})"


def kill_points(n_parts: int, quick: bool, random_kills: int, ref_s: float,
                seed: int = 0) -> list[KillPoint]:  # fmt: skip
    """Every step at occurrences 1..n_parts (quick: a few chosen ones), plus random kills
    within the reference ingest's duration ``ref_s``; uploads alternate POST and PATCH."""
    from storage import CRASH_STEPS

    rng = random.Random(seed)
    if quick:
        # (each part:* step also crashes a subprocess in tests/storage/test_recovery.py)
        chosen = [("part:indexed", 2), ("upload:chunk-written", 2), ("memory:saved", 3)]
    else:
        chosen = [(s, k) for s in CRASH_STEPS for k in range(1, n_parts + 1) if k <= 3]
    points = [KillPoint(s, k, _STEP_MODES.get(s, "patch" if i % 3 == 2 else "post"))
              for i, (s, k) in enumerate(chosen)]  # fmt: skip
    for i in range(random_kills):
        points.append(KillPoint(None, 1, "patch" if i % 2 else "post", rng.uniform(0, ref_s)))
    return points


def _server_args(data: Path) -> list[str]:
    return ["--data-dir", str(data), "--allow-untrained", "--random-init-preset", "tiny",
            "--weights-dir", str(data.parent / "no-weights")]  # fmt: skip


class _Died(Exception):
    pass


def _send_part(client: httpx.Client, tid: str, k: int, data: bytes, mode: str) -> dict:
    """Send part ``k``; its acknowledgement (the PartAck JSON), _Died when the server went."""
    try:
        if mode == "post":
            r = client.post(f"/tours/{tid}/frames", params={"part": k}, content=data,
                            headers=MCAP)  # fmt: skip
            if r.status_code not in (200, 201):
                raise RuntimeError(f"part {k}: {r.status_code} {r.text[:300]}")
            return r.json()
        st = client.get(f"/tours/{tid}/uploads/{k}").json()
        if st["complete"]:
            return st["ack"] or {"part": k}
        offset, step = st["offset"], len(data) // 3 + 1
        while True:
            hdr = {**PATCH, "upload-offset": str(offset), "upload-length": str(len(data))}
            r = client.patch(f"/tours/{tid}/uploads/{k}", content=data[offset : offset + step],
                             headers=hdr)  # fmt: skip
            if r.status_code not in (200, 201):
                raise RuntimeError(f"part {k} at {offset}: {r.status_code} {r.text[:300]}")
            body = r.json()
            offset = body["offset"]
            if body["complete"]:
                return body["ack"]
    except httpx.TransportError as e:
        raise _Died(str(e)) from e


def _wait_ready(client: httpx.Client, tid: str, frames: int, timeout_s: float) -> dict:
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            body = client.get(f"/tours/{tid}").json()
        except httpx.TransportError as e:
            raise _Died(str(e)) from e
        if body["frames_in_memory"] >= frames and not body["ingest"]["running"]:
            return body
        if body["status"] in ("failed", "damaged") or time.monotonic() > deadline:
            raise RuntimeError(f"tour {tid} did not become ready: {body}")
        time.sleep(0.05)


def _leftovers(data: Path) -> list[str]:
    return sorted(str(p.relative_to(data)) for p in data.rglob("*")
                  if p.name.endswith(".tmp") or p.name.startswith(".deleted-"))  # fmt: skip


def _memory_sha(data: Path, tid: str) -> str:
    """SHA-256 of the saved memory's tensors and metadata (not of the file: safetensors writes
    the metadata in a varying order)."""
    d = data / "tours" / tid
    path = d / json.loads((d / "memory.json").read_text())["file"]
    h = hashlib.sha256()
    with safe_open(str(path), framework="numpy") as f:
        h.update(json.dumps(f.metadata(), sort_keys=True).encode())
        for key in sorted(f.keys()):
            t = f.get_tensor(key)
            h.update(f"{key} {t.dtype} {t.shape}".encode())
            h.update(t.tobytes())
    return h.hexdigest()


def _ingest(client: httpx.Client, tid: str, parts: Parts, mode: str, acked: list[dict],
            start: int = 1) -> None:  # fmt: skip
    for k in range(start, len(parts.paths) + 1):
        acked.append(_send_part(client, tid, k, parts.paths[k - 1].read_bytes(), mode))


def reference(work: Path, parts: Parts) -> tuple[str, float]:
    """The memory (its SHA-256) of an uninterrupted ingest, and how long it took."""
    data = work / "reference"
    server = Server(_server_args(data), work / "reference.log", env=repo_env())
    try:
        server.wait_up()
        with httpx.Client(base_url=server.url, timeout=60) as c:
            t0 = time.perf_counter()
            tid = c.post("/tours", json={"name": "reference"}).json()["id"]
            _ingest(c, tid, parts, "post", [])
            _wait_ready(c, tid, sum(parts.frames), 120)
            took = time.perf_counter() - t0
    finally:
        server.stop()
    return _memory_sha(data, tid), took


def run_point(work: Path, parts: Parts, point: KillPoint, ref_sha: str, n: int = 0) -> dict:
    """One kill point: crash, restart, check, resume, compare. Returns its figures."""
    data = work / f"data-{n:03d}"
    log = work / f"{data.name}.log"
    env = repo_env(**({CRASH_ENV: f"{point.step}@{point.nth}"} if point.step else {}))
    server = Server(_server_args(data), log, env=env)
    acked: list[dict] = []
    total = sum(parts.frames)
    try:
        server.wait_up()
        with httpx.Client(base_url=server.url, timeout=60) as c:
            tid = c.post("/tours", json={"name": point.label}).json()["id"]
            if point.step is None:
                timer = threading.Timer(point.delay_s, server.proc.send_signal, [signal.SIGKILL])
                timer.start()
            try:
                _ingest(c, tid, parts, point.mode, acked)
                _wait_ready(c, tid, total, 120)
                if point.step is None:
                    timer.join()
                    server.proc.wait(30)
            except _Died:
                pass
    finally:
        try:  # dead already, or dying at its step; a step never reached: stopped, not killed
            status = server.proc.wait(60 if point.step else 1)
        except subprocess.TimeoutExpired:
            status = server.stop()
    killed = status == -signal.SIGKILL
    # restart without the crash point
    server = Server(_server_args(data), log, env=repo_env())
    try:
        server.wait_up()
        with httpx.Client(base_url=server.url, timeout=60) as c:
            tour = c.get(f"/tours/{tid}").json()
            if tour["frames"]:  # the catch-up of stored parts: its own temporaries are live
                _wait_ready(c, tid, tour["frames"], 120)
            left = _leftovers(data)  # what recovery left of the crash
            lost = 0
            for ack in acked:
                k = ack["part"]
                path = data / "tours" / tid / "parts" / f"{k:06d}.mcap"
                ok = path.is_file() and sha256_bytes(path.read_bytes()) == parts.sha256[k - 1]
                lost += 0 if ok else parts.frames[k - 1]
            stored_frames = tour["frames"]
            resumed: list[dict] = []
            _ingest(c, tid, parts, point.mode, resumed, start=len(acked) + 1)
            done = _wait_ready(c, tid, total, 120)
            same = _memory_sha(data, tid) == ref_sha
    finally:
        server.stop()
    acked_frames = sum(parts.frames[a["part"] - 1] for a in acked)
    return {
        "point": point.label, "killed": killed, "acked_parts": len(acked),
        "acked_frames": acked_frames, "frames_after_restart": stored_frames,
        "lost_frames": lost + max(0, acked_frames - stored_frames), "leftovers": left,
        "resumed_frames": done["frames_in_memory"], "memory_equal": same,
    }  # fmt: skip


def run_crash(work: Path, parts: Parts, quick: bool, random_kills: int,
              say: Callable[[str], None]) -> dict:  # fmt: skip
    """Every kill point; the figures of the part (``results`` one row per point)."""
    ref_sha, ref_s = reference(work, parts)
    say(f"crash: reference ingest {ref_s:.1f} s, memory {ref_sha[:12]}")
    rows = []
    for n, point in enumerate(kill_points(len(parts.paths), quick, random_kills, ref_s)):
        row = run_point(work, parts, point, ref_sha, n)
        say(f"crash: {row['point']}: killed={row['killed']} acked={row['acked_frames']} "
            f"lost={row['lost_frames']} leftovers={len(row['leftovers'])} "
            f"memory_equal={row['memory_equal']}")  # fmt: skip
        rows.append(row)
    return {
        "kill_points": len(rows),
        "killed": sum(r["killed"] for r in rows),
        "acknowledged_frames": sum(r["acked_frames"] for r in rows),
        "lost_frames": sum(r["lost_frames"] for r in rows),
        "leftover_temporaries": sum(len(r["leftovers"]) for r in rows),
        "memories_equal": sum(r["memory_equal"] for r in rows),
        "frames_per_tour": sum(parts.frames),
        "parts_per_tour": len(parts.paths),
        "results": rows,
    }
