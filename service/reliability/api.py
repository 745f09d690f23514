"""Part 3: schemathesis against the real server in authenticated mode (a keys file, every
request with ``Authorization: Bearer KEY``), so that generated requests reach the handlers
rather than stopping at 401. Every check but ``positive_data_acceptance`` (a well-typed question
or body can still be meaningless: refused with 4xx by design); 0 failures wanted."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import time
from pathlib import Path

import httpx

from service._local_server import Server, repo_env
from service.auth import add_key

__all__ = ["run_api"]

MCAP = {"content-type": "application/octet-stream"}


def _count(pattern: str, text: str) -> int:
    m = re.search(pattern, text)
    return int(m.group(1).replace(",", "")) if m else -1


QUESTIONS = ["where did you see the chair?", "where did you first see the table?",
             "where did you last see the plant?", "where did you see the sofa?"]  # fmt: skip


def _config(path: Path, tour_ids: list[str]) -> Path:
    """A schemathesis config drawing tour ids (90 %), frame indices and questions (50 %) from
    real values, so generated requests reach real tours and memories, not only 404 and 422."""
    q = ", ".join(json.dumps(x) for x in QUESTIONS)
    ids = ", ".join(json.dumps(t) for t in tour_ids)
    path.write_text(f"""[dictionaries.tours]
values = [{ids}]
[dictionaries.questions]
values = [{q}]
[dictionaries.frames]
values = [0, 1, 3]
[parameters]
"path.tour_id" = {{ dictionary = "tours", probability = 0.9 }}
"path.index" = {{ dictionary = "frames", probability = 0.5 }}
"body.question" = {{ dictionary = "questions", probability = 0.5 }}
""")
    return path


def _seed_tours(url: str, key: str, part: Path, n: int) -> list[str]:
    """``n`` tours holding ``part``, their memories built."""
    auth = {"authorization": f"Bearer {key}"}
    with httpx.Client(base_url=url, timeout=60, headers=auth) as c:
        ids = [c.post("/tours", content=part.read_bytes(), headers=MCAP).json()["id"]
               for _ in range(n)]  # fmt: skip
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if all(c.get(f"/tours/{t}").json()["status"] == "ready" for t in ids):
                break
            time.sleep(0.1)
    return ids


def run_api(work: Path, part: Path, max_examples: int, tours: int = 12, seed: int = 1) -> dict:
    exe = shutil.which("schemathesis")
    if exe is None:
        raise RuntimeError("schemathesis is not installed (it is in the dev extra)")
    keys = work / "keys.json"
    keys.unlink(missing_ok=True)
    # a generous tenant: the run is about the handlers, not about the rate limit (429)
    key = add_key(keys, "schemathesis", max_tours=1 << 20, requests_per_s=1e6, burst=1 << 20)
    args = ["--data-dir", str(work / "api-data"), "--allow-untrained", "--random-init-preset",
            "tiny", "--weights-dir", str(work / "no-weights"),
            "--keys-file", str(keys)]  # fmt: skip
    server = Server(args, work / "api.log", env=repo_env())
    try:
        server.wait_up()
        ids = _seed_tours(server.url, key, part, tours)
        config = _config(work / "schemathesis.toml", ids)
        t0 = time.perf_counter()
        run = subprocess.run(
            [exe, "--config-file", str(config), "run", f"{server.url}/openapi.json",
             "--checks", "all",
             "--exclude-checks", "positive_data_acceptance", "--max-examples", str(max_examples),
             "--seed", str(seed), "-H", f"Authorization: Bearer {key}",
             "--no-color"],
            capture_output=True, text=True, timeout=3000, cwd=work,  # its cache goes there
        )  # fmt: skip
        took = time.perf_counter() - t0
    finally:
        server.stop()
    out = run.stdout
    log = (work / "api.log").read_text(errors="replace")
    statuses: dict[str, int] = {}
    for _method, _path, code in re.findall(r'"(\w+) (\S+) HTTP/1\.1" (\d{3})', log):
        statuses[code] = statuses.get(code, 0) + 1
    asks_answered = len(re.findall(r'"POST /tours/[0-9a-f]{16}/ask HTTP/1\.1" 200', log))
    return {
        "exit_code": run.returncode,
        "cases": _count(r"([\d,]+) generated", out),
        "failures": max(0, _count(r"([\d,]+) failures?", out)),
        "server_errors_in_log": log.count("Exception in ASGI application"),
        "server_statuses": dict(sorted(statuses.items())),
        "asks_answered_200": asks_answered,
        "max_examples": max_examples,
        "seeded_tours": len(ids),
        "seeded_tours_left": sum((work / "api-data" / "tours" / t).is_dir() for t in ids),
        "seconds": round(took, 1),
        "tail": out[-1500:],
    }
