"""Part 5: slow clients (slowloris) against the real server over raw sockets. Connections that
send their request line and headers a byte at a time, or nothing, must be closed (408 when
they sent something) about ``header_timeout_s`` after they opened, while a normal client is
served meanwhile; a complete request whose headers arrive in pieces, a kept-alive
connection's second request and a body trickling in after complete headers are not cut."""

from __future__ import annotations

import socket
import threading
import time
from pathlib import Path

import httpx

from service._local_server import Server, repo_env

__all__ = ["run_slow"]

REQUEST = b"GET /health HTTP/1.1\r\nHost: 127.0.0.1\r\nUser-Agent: slow\r\n\r\n"


def _read_all(sock: socket.socket, timeout_s: float) -> bytes:
    sock.settimeout(timeout_s)
    out = b""
    try:
        while chunk := sock.recv(65536):
            out += chunk
    except (TimeoutError, ConnectionResetError):
        pass
    return out


def _read_response(sock: socket.socket) -> bytes:
    """One whole response with a content-length (headers and body may come in pieces)."""
    sock.settimeout(5)
    data = b""
    while b"\r\n\r\n" not in data:
        data += sock.recv(65536)
    head, _, body = data.partition(b"\r\n\r\n")
    length = next(int(line.split(b":")[1]) for line in head.split(b"\r\n")
                  if line.lower().startswith(b"content-length:"))  # fmt: skip
    while len(body) < length:
        body += sock.recv(65536)
    return head + b"\r\n\r\n" + body


def _slow_client(port: int, interval_s: float, limit_s: float, result: dict) -> None:
    """Send REQUEST a byte every ``interval_s`` until the server closes (or ``limit_s``)."""
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port)) as s:
        sent = 0
        s.settimeout(interval_s)
        reply = b""
        while time.monotonic() - t0 < limit_s:
            try:
                s.send(REQUEST[sent % (len(REQUEST) - 4) : sent % (len(REQUEST) - 4) + 1])
                sent += 1
                got = s.recv(4096)
                if not got:
                    break
                reply += got
                if reply.endswith(b"\r\n\r\n") or b"timeout" in reply:
                    reply += _read_all(s, 0.5)
                    break
            except TimeoutError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                break
        result.update(closed_after_s=time.monotonic() - t0, bytes_sent=sent,
                      got_408=reply.startswith(b"HTTP/1.1 408"))  # fmt: skip


def _silent_client(port: int, limit_s: float, result: dict) -> None:
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port)) as s:
        reply = _read_all(s, limit_s)
        result.update(closed_after_s=time.monotonic() - t0, reply=reply.decode(errors="replace"))


def _pieces_then_keepalive(port: int, timeout_s: float) -> dict:
    """Headers in two quick pieces: served; then on the same connection a second request sent
    slowly must be cut."""
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.send(REQUEST[:20])
        time.sleep(min(0.2, timeout_s / 4))
        s.send(REQUEST[20:])
        first = _read_response(s)
        t0 = time.monotonic()
        second = b""
        s.settimeout(timeout_s / 4)
        for b in REQUEST[:12]:  # the second request, a byte every timeout/4
            try:
                s.send(bytes([b]))
                second = s.recv(65536)  # read what comes before sending more (an RST after
                if second:  # the close would discard it)
                    second += _read_all(s, 0.5)
                    break
            except TimeoutError:
                continue
            except (BrokenPipeError, ConnectionResetError):
                break
        return {"pieces_served": first.startswith(b"HTTP/1.1 200"),
                "keepalive_slow_second_request_408": second.startswith(b"HTTP/1.1 408"),
                "second_cut_after_s": round(time.monotonic() - t0, 2)}  # fmt: skip


def _slow_body(port: int, timeout_s: float) -> dict:
    """Complete headers, then a JSON body a byte at a time over 2x the header timeout: the
    app answers (the header bound does not apply to bodies)."""
    body = b'{"name": "slow body"}'
    head = (f"POST /tours HTTP/1.1\r\nHost: x\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\n\r\n").encode()  # fmt: skip
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.send(head)
        for b in body:
            s.send(bytes([b]))
            time.sleep(2 * timeout_s / len(body))
        reply = _read_all(s, 5)
    return {"slow_body_answered": reply.split(b"\r\n", 1)[0].decode(errors="replace")}


def run_slow(
    work: Path, connections: int, timeout_s: float, server_timeout_s: float | None = None
) -> dict:
    """The attack with clients expecting ``timeout_s``; ``server_timeout_s`` (a control run
    with a far longer bound, as stock uvicorn has none) starts the server with another."""
    data = work / "slow-data"
    bound = timeout_s if server_timeout_s is None else server_timeout_s
    args = ["--data-dir", str(data), "--allow-untrained", "--random-init-preset", "tiny",
            "--weights-dir", str(work / "no-weights"),
            "--header-timeout-s", str(bound)]  # fmt: skip
    server = Server(args, work / "slow.log", env=repo_env())
    try:
        server.wait_up()
        results: list[dict] = [{} for _ in range(connections + 1)]
        threads = [threading.Thread(target=_slow_client,
                                    args=(server.port, timeout_s / 10, 6 * timeout_s, r))
                   for r in results[:-1]]  # fmt: skip
        silent = (server.port, 6 * timeout_s, results[-1])
        threads.append(threading.Thread(target=_silent_client, args=silent))
        for t in threads:
            t.start()
        time.sleep(timeout_s / 2)
        with httpx.Client(base_url=server.url, timeout=10) as c:  # served while under attack
            t0 = time.perf_counter()
            ok = c.get("/health").status_code == 200
            during_ms = (time.perf_counter() - t0) * 1000
        for t in threads:
            t.join()
        extra = {}
        if server_timeout_s is None:
            extra = {**_pieces_then_keepalive(server.port, timeout_s),
                     **_slow_body(server.port, timeout_s)}  # fmt: skip
    finally:
        server.stop()
    slow = results[:-1]
    return {
        "header_timeout_s": bound, "slow_connections": connections,
        "closed": sum("closed_after_s" in r and r["closed_after_s"] < 6 * timeout_s
                      for r in slow),
        "got_408": sum(r.get("got_408", False) for r in slow),
        "closed_after_s_max": round(max(r["closed_after_s"] for r in slow), 2),
        "closed_after_s_min": round(min(r["closed_after_s"] for r in slow), 2),
        "silent_closed_after_s": round(results[-1]["closed_after_s"], 2),
        "healthy_request_during_attack_ok": ok,
        "healthy_request_during_attack_ms": round(during_ms, 1), **extra,
    }  # fmt: skip
