"""Path traversal against the real server, over raw sockets (no client-side URL cleaning):
every attempt answers 4xx, never a file outside the data root, and nothing is written there."""

from __future__ import annotations

import socket
from pathlib import Path

from service._local_server import local_server

SECRET = "top-secret-4c1b"
IDS = [
    "..", "../..", "..%2f..%2fsecret.txt", "%2e%2e", "%2e%2e%2f%2e%2e%2fsecret.txt",
    "%252e%252e", "..%5c..%5csecret.txt", "0123456789abcdef%00", "0123456789abcdef%2500",
    "a" * 5000, "%C0%AE%C0%AE", "%E2%80%A5", "0123456789abcde\u00e9", "./0123456789abcdef",
]  # fmt: skip
ROUTES = ["/tours/{}", "/tours/{}/map.png", "/tours/{}/trajectory.png", "/tours/{}/frames/0.jpg",
          "/tours/{}/tour.mcap", "/tours/{}/export.mcap", "/tours/{}/uploads/1", "/static/{}",
          "/static/../{}", "/{}/secret.txt"]  # fmt: skip


def _raw_get(port: int, target: str) -> tuple[int, bytes]:
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        req = f"GET {target} HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n"
        s.sendall(req.encode("utf-8", "surrogateescape"))
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    status = int(data.split(b" ", 2)[1]) if data.startswith(b"HTTP/1.1") else 0
    return status, data


def test_traversal_attempts_are_refused(tmp_path: Path) -> None:
    (tmp_path / "secret.txt").write_text(SECRET)
    data = tmp_path / "data"
    args = ["--data-dir", str(data), "--allow-untrained", "--random-init-preset", "tiny",
            "--weights-dir", str(tmp_path / "none")]  # fmt: skip
    with local_server(args, tmp_path / "s.log") as client:
        port = int(str(client.base_url).rsplit(":", 1)[1].strip("/"))
        before = sorted(p.name for p in tmp_path.iterdir())
        seen = 0
        for route in ROUTES:
            for bad in IDS:
                status, body = _raw_get(port, route.format(bad))
                seen += 1
                assert status in (400, 404, 405, 414, 422, 431), (route, bad, status)
                assert SECRET.encode() not in body, (route, bad)
        assert seen == len(ROUTES) * len(IDS)
        assert client.get("/health").status_code == 200  # still serving
    after = sorted(p.name for p in tmp_path.iterdir())
    assert after == before  # nothing written beside the data root
