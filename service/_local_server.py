"""`emqa serve` in a subprocess on a free localhost port (the benchmark, the end-to-end tests)."""

from __future__ import annotations

import contextlib
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

__all__ = ["free_port", "local_server"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def local_server(
    args: list[str], log: Path, start_timeout_s: float = 120.0, cwd: Path | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[httpx.Client]:  # fmt: skip
    """Start ``emqa serve ARGS`` (output to ``log``); yield a client once /health answers;
    stop the server on exit. RuntimeError with the log's end when it does not start."""
    port = free_port()
    cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(port), *args]
    with open(log, "wb") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=cwd, env=env)
        try:
            with httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120.0) as client:
                deadline = time.monotonic() + start_timeout_s
                while True:
                    with contextlib.suppress(httpx.TransportError):
                        if client.get("/health").status_code == 200:
                            break
                    if proc.poll() is not None or time.monotonic() > deadline:
                        tail = log.read_text(errors="replace")[-2000:]
                        raise RuntimeError(f"the server did not start:\n{tail}")
                    time.sleep(0.1)
                yield client
        finally:
            proc.terminate()
            try:
                proc.wait(30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
