"""Part 4: load. ``clients`` concurrent clients (threads, one httpx connection each) against
the real server with the shipped weights on localhost, for ``duration_s``: each request is an
ask on a ready tour (``ask_share``) or an upload of the next part of the client's own tour
(whose ingest then competes for the CPU). A 503 from the bounded ask queue is honoured: the
client waits its Retry-After and sends again; 503s are counted apart from errors (any other
status not expected, or a transport error). Figures: p50 / p99 latency per kind, of the
successful attempt and end to end with retries."""

from __future__ import annotations

import random
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import httpx
import numpy as np

from service._local_server import Server, repo_env
from service.reliability._tour import Parts
from service.settings import DEFAULT_WEIGHTS_DIR
from storage.conventions import PAPER_CATEGORIES

__all__ = ["run_load"]

MCAP = {"content-type": "application/octet-stream"}
FORMS = ("where did you see the {}?", "where did you first see the {}?",
         "where did you last see the {}?")  # fmt: skip


@dataclass
class _Tally:
    latency: dict[str, list[float]] = field(default_factory=lambda: {"ask": [], "upload": []})
    end_to_end: dict[str, list[float]] = field(default_factory=lambda: {"ask": [], "upload": []})
    busy_503: int = 0
    retry_after_missing: int = 0
    errors: list[str] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)


def _pct(xs: list[float]) -> dict[str, float | int]:
    if not xs:
        return {"n": 0}
    a = np.asarray(xs) * 1000.0
    return {"n": len(xs), "p50_ms": round(float(np.percentile(a, 50)), 1),
            "p99_ms": round(float(np.percentile(a, 99)), 1),
            "max_ms": round(float(a.max()), 1)}  # fmt: skip


def _client(url: str, ask_tour: str, parts: Parts, share: float, stop: float, seed: int,
            tally: _Tally) -> None:  # fmt: skip
    rng = random.Random(seed)
    questions = [f.format(c) for c in PAPER_CATEGORIES for f in FORMS]  # the shipped weights'
    blobs = [p.read_bytes() for p in parts.paths]
    own, next_part = None, 1
    with httpx.Client(base_url=url, timeout=60) as c:
        while time.monotonic() < stop:
            kind = "ask" if rng.random() < share else "upload"
            if kind == "upload" and (own is None or next_part > len(blobs)):
                own, next_part = c.post("/tours", json={"name": "load"}).json()["id"], 1
            t_first = time.perf_counter()
            while True:
                t0 = time.perf_counter()
                try:
                    if kind == "ask":
                        r = c.post(f"/tours/{ask_tour}/ask",
                                   json={"question": rng.choice(questions)})  # fmt: skip
                        ok = r.status_code == 200
                    else:
                        r = c.post(f"/tours/{own}/frames", params={"part": next_part},
                                   content=blobs[next_part - 1], headers=MCAP)  # fmt: skip
                        ok = r.status_code in (200, 201)
                except httpx.TransportError as e:
                    with tally.lock:
                        tally.errors.append(f"{kind}: {type(e).__name__}: {e}")
                    break
                took = time.perf_counter() - t0
                if r.status_code == 503:
                    retry = r.headers.get("retry-after")
                    with tally.lock:
                        tally.busy_503 += 1
                        tally.retry_after_missing += retry is None
                    time.sleep(float(retry) if retry and retry.isdigit() else 1.0)
                    if time.monotonic() < stop + 30:
                        continue
                with tally.lock:
                    if ok:
                        tally.latency[kind].append(took)
                        tally.end_to_end[kind].append(time.perf_counter() - t_first)
                    else:
                        tally.errors.append(f"{kind}: {r.status_code} {r.text[:200]}")
                break
            if kind == "upload":
                next_part += 1


def _wait_ready(c: httpx.Client, tid: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while c.get(f"/tours/{tid}").json()["status"] != "ready":
        if time.monotonic() > deadline:
            raise RuntimeError(f"tour {tid} did not become ready")
        time.sleep(0.2)


def run_load(work: Path, ask_tour: Path, parts: Parts, clients: int, duration_s: float,
             ask_share: float = 0.8, max_pending_asks: int = 64) -> dict:  # fmt: skip
    """The load (see the module docstring); ``max_pending_asks``: the server's ask bound."""
    if not (DEFAULT_WEIGHTS_DIR / "pipeline.json").is_file():
        raise RuntimeError(f"no shipped weights in {DEFAULT_WEIGHTS_DIR}")
    data = work / f"load-data-{ask_share}-{max_pending_asks}"
    args = ["--data-dir", str(data), "--max-pending-asks", str(max_pending_asks)]
    server = Server(args, work / "load.log", env=repo_env())
    try:
        server.wait_up()
        with httpx.Client(base_url=server.url, timeout=300) as c:
            t0 = time.perf_counter()
            tid = c.post("/tours", content=ask_tour.read_bytes(), headers=MCAP).json()["id"]
            _wait_ready(c, tid, 600)
            ingest_s = time.perf_counter() - t0
            c.post(f"/tours/{tid}/ask", json={"question": "where did you see the chair?"})
            tour = c.get(f"/tours/{tid}").json()
        tally = _Tally()
        stop = time.monotonic() + duration_s
        threads = [threading.Thread(target=_client, args=(server.url, tid, parts, ask_share,
                                                          stop, k, tally))
                   for k in range(clients)]  # fmt: skip
        t0 = time.perf_counter()
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        wall = time.perf_counter() - t0
    finally:
        server.stop()
    return {
        "clients": clients, "duration_s": duration_s, "wall_s": round(wall, 1),
        "ask_share": ask_share, "max_pending_asks": max_pending_asks,
        "ask_tour_frames": tour["frames"],
        "ask_map_cells": [tour["map"]["rows"], tour["map"]["cols"]] if tour["map"] else None,
        "ask_tour_ingest_s": round(ingest_s, 1), "upload_part_frames": parts.frames[0],
        "ask": _pct(tally.latency["ask"]), "upload": _pct(tally.latency["upload"]),
        "ask_end_to_end": _pct(tally.end_to_end["ask"]),
        "upload_end_to_end": _pct(tally.end_to_end["upload"]),
        "busy_503": tally.busy_503, "retry_after_missing": tally.retry_after_missing,
        "errors": len(tally.errors), "error_samples": tally.errors[:5],
    }  # fmt: skip
