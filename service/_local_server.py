"""`emqa serve` in a subprocess on a free localhost port (the benchmark, the end-to-end tests,
the reliability suite)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx

__all__ = ["Server", "free_port", "local_server", "repo_env"]

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def repo_env(**extra: str) -> dict[str, str]:
    """This environment with this checkout first on PYTHONPATH (so the server runs this code),
    plus ``extra``."""
    path = os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p)
    return {**os.environ, "PYTHONPATH": path, **extra}


class Server:
    """One `emqa serve ARGS` process (output appended to ``log``)."""

    def __init__(
        self, args: list[str], log: Path, cwd: Path | None = None,
        env: dict[str, str] | None = None,
    ) -> None:  # fmt: skip
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.log = log
        cmd = [sys.executable, "-m", "service.cli", "serve", "--port", str(self.port), *args]
        with open(log, "ab") as out:
            self.proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=cwd,
                                         env=env)  # fmt: skip

    def wait_up(self, timeout_s: float = 120.0) -> None:
        """Return once /health answers; RuntimeError with the log's end when it does not."""
        deadline = time.monotonic() + timeout_s
        with httpx.Client(base_url=self.url, timeout=5.0) as client:
            while True:
                with contextlib.suppress(httpx.TransportError):
                    if client.get("/health").status_code == 200:
                        return
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    tail = self.log.read_text(errors="replace")[-2000:]
                    raise RuntimeError(f"the server did not start:\n{tail}")
                time.sleep(0.05)

    def stop(self) -> int:
        """Terminate (then kill) the process; its exit status."""
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        return self.proc.wait()


@contextlib.contextmanager
def local_server(
    args: list[str], log: Path, start_timeout_s: float = 120.0, cwd: Path | None = None,
    env: dict[str, str] | None = None,
) -> Iterator[httpx.Client]:  # fmt: skip
    """Start ``emqa serve ARGS`` (output to ``log``); yield a client once /health answers;
    stop the server on exit. RuntimeError with the log's end when it does not start."""
    log.unlink(missing_ok=True)
    server = Server(args, log, cwd, env)
    try:
        server.wait_up(start_timeout_s)
        with httpx.Client(base_url=server.url, timeout=120.0) as client:
            yield client
    finally:
        server.stop()
