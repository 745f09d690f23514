"""Durable file writes on POSIX: write a temporary file, fsync it, rename it over the target,
fsync the directory. After `commit` returns, the file survives a crash or power loss."""

from __future__ import annotations

import contextlib
import os
import secrets
from collections.abc import Iterator
from pathlib import Path
from typing import BinaryIO

from storage._faults import crash_point

__all__ = ["commit", "fsync_dir", "temp_path", "write_bytes", "writing"]


def fsync_dir(path: Path) -> None:
    """fsync a directory so that renames and creations inside it are durable."""
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def temp_path(target: Path) -> Path:
    """A fresh temporary name beside ``target`` (same filesystem, so rename is atomic)."""
    return target.with_name(f".{target.name}.{secrets.token_hex(6)}.tmp")


def commit(tmp: Path, target: Path, step: str = "file") -> None:
    """fsync ``tmp``, rename it to ``target`` and fsync the directory. ``step`` names the
    kind of file for the reliability suite's crash points (``storage._faults``)."""
    crash_point(f"{step}:written")
    with open(tmp, "rb+") as f:
        os.fsync(f.fileno())
    crash_point(f"{step}:fsynced")
    os.replace(tmp, target)
    crash_point(f"{step}:renamed")
    fsync_dir(target.parent)


@contextlib.contextmanager
def writing(target: Path, step: str = "file") -> Iterator[BinaryIO]:
    """Write ``target`` through a temporary file committed on success, removed on error."""
    tmp = temp_path(target)
    try:
        with open(tmp, "wb") as f:
            yield f
        commit(tmp, target, step)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(target: Path, data: bytes, step: str = "file") -> None:
    """Durably replace ``target`` with ``data``."""
    with writing(target, step) as f:
        f.write(data)
