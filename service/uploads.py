"""Resumable uploads of one part, in byte ranges (after tus): a browser or a client on a bad
link sends a large MCAP part as consecutive chunks, each durable when answered, and asks where to
go on after a lost connection.

An upload is the file ``TOUR/uploads/PART-LENGTH.partial``: its size is the offset, its name the
declared length. A chunk must start at the offset (409 otherwise, naming it); the file is
fsynced before the answer. The chunk that completes the length hands the file to the same
validation and storage as ``POST /tours/{id}/frames`` (so a bad file is refused then, and the
upload is gone).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

from starlette.requests import Request

from service._upload import body_chunks
from service.errors import BadHeader, UploadConflict
from storage import crash_point, fsync_dir
from storage.exceptions import PartTooLarge

__all__ = ["UploadState", "receive_chunk", "upload_state"]

_NAME = re.compile(r"^(\d{6})-(\d+)\.partial$")


@dataclass(frozen=True)
class UploadState:
    offset: int
    length: int | None
    path: Path | None


def _dir(tour_dir: Path) -> Path:
    return tour_dir / "uploads"


def upload_state(tour_dir: Path, part: int) -> UploadState:
    """Where the upload of ``part`` stands (offset 0 and no length when none was started)."""
    d = _dir(tour_dir)
    if d.is_dir():
        for p in d.iterdir():
            m = _NAME.match(p.name)
            if m and int(m.group(1)) == part:
                return UploadState(p.stat().st_size, int(m.group(2)), p)
    return UploadState(0, None, None)


def _header_int(request: Request, name: str) -> int:
    raw = request.headers.get(name)
    if raw is None or not raw.isdigit() or len(raw) > 16:
        raise BadHeader(name, raw, "a non-negative integer")
    return int(raw)


async def receive_chunk(
    request: Request, tour_dir: Path, part: int, max_bytes: int, idle_s: float
) -> UploadState:
    """Append the body to the upload of ``part`` after checking the ``Upload-Offset`` and
    ``Upload-Length`` headers; fsynced before returning the new state."""
    length = _header_int(request, "Upload-Length")
    offset = _header_int(request, "Upload-Offset")
    if length == 0:
        raise UploadConflict("Upload-Length is 0: a part cannot be empty", 0)
    if length > max_bytes:
        raise PartTooLarge(max_bytes, length)
    st = upload_state(tour_dir, part)
    if st.path is not None and st.length != length and st.offset == 0:
        st.path.unlink()  # nothing held yet: start again with the new length
        st = UploadState(0, None, None)
    if st.length is not None and st.length != length:
        raise UploadConflict(
            f"part {part} is being uploaded with Upload-Length {st.length}, not {length}; "
            "finish it or delete the tour", st.offset,
        )  # fmt: skip
    if offset != st.offset:
        raise UploadConflict(
            f"Upload-Offset {offset} does not continue part {part}: the server holds "
            f"{st.offset} of {length} bytes; send from {st.offset}", st.offset,
        )  # fmt: skip
    path = st.path or _dir(tour_dir) / f"{part:06d}-{length}.partial"
    new = st.path is None
    path.parent.mkdir(parents=True, exist_ok=True)
    n = offset
    with open(path, "ab") as f:
        try:
            async for chunk in body_chunks(request, idle_s):
                if n + len(chunk) > length:
                    raise UploadConflict(
                        f"the chunk runs past Upload-Length {length} (at {n + len(chunk)})", n
                    )
                f.write(chunk)
                n += len(chunk)
                f.flush()
                crash_point("upload:chunk-written")
        finally:  # what arrived is kept: the offset says how far it got
            f.flush()
            os.fsync(f.fileno())
            if new:
                fsync_dir(path.parent)
    return UploadState(n, length, path)
