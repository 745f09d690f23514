"""Receiving a request body into a file: streamed, bounded in size, with an idle timeout."""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from pathlib import Path

from starlette.requests import Request

from service.errors import BodyTimeout, UnsupportedMediaType
from storage.exceptions import PartTooLarge

__all__ = [
    "MCAP_TYPES",
    "body_chunks",
    "media_type",
    "receive_bytes",
    "receive_to_file",
    "require_mcap",
]

MCAP_TYPES = ("application/octet-stream", "application/x-mcap", "application/mcap")


def media_type(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


def require_mcap(request: Request) -> None:
    got = media_type(request)
    if got not in MCAP_TYPES:
        raise UnsupportedMediaType(got, MCAP_TYPES)


def _declared_length(request: Request, max_bytes: int) -> None:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > max_bytes:
        raise PartTooLarge(max_bytes, int(declared))


async def body_chunks(request: Request, idle_s: float) -> AsyncIterator[bytes]:
    """The body's chunks as they arrive; BodyTimeout (408) when none comes for ``idle_s``."""
    chunks = request.stream().__aiter__()
    received = 0
    while True:
        try:
            chunk = await asyncio.wait_for(chunks.__anext__(), idle_s)
        except StopAsyncIteration:
            return
        except TimeoutError:
            raise BodyTimeout(idle_s, received) from None
        received += len(chunk)
        yield chunk


async def receive_to_file(request: Request, path: Path, max_bytes: int, idle_s: float) -> int:
    """Write the body to ``path`` chunk by chunk; 413 past ``max_bytes``, 408 when no chunk
    arrives for ``idle_s``. The file is removed on any error. Returns the byte count."""
    _declared_length(request, max_bytes)
    n = 0
    try:
        with open(path, "wb") as f:
            async for chunk in body_chunks(request, idle_s):
                n += len(chunk)
                if n > max_bytes:
                    raise PartTooLarge(max_bytes, n)
                f.write(chunk)
    except BaseException:
        path.unlink(missing_ok=True)
        raise
    return n


async def receive_bytes(request: Request, max_bytes: int, idle_s: float) -> bytes:
    """A small body (JSON) in memory, with the same limits."""
    _declared_length(request, max_bytes)
    data = bytearray()
    async for chunk in body_chunks(request, idle_s):
        data += chunk
        if len(data) > max_bytes:
            raise PartTooLarge(max_bytes, len(data))
    return bytes(data)
