"""Tour memories on disk (checksummed, durable) and in RAM (an LRU cache with a byte budget).

On disk a memory is ``tours/<id>/memory-<sha256[:16]>.safetensors`` plus ``memory.json``, which
names the current file with its sha256, the model version that made it and how many parts and
frames it holds. The memory file is committed first, then ``memory.json`` (atomically switching
to it), then older memory files are removed: a crash at any point leaves a consistent pair. A
file whose checksum fails, or that another model version made, is reported unusable so that the
caller rebuilds it from the tour's MCAP parts.

The store does not know what a memory is: callers hand it a function that writes one to a path
and one that reads it back.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

from storage._durable import commit, fsync_dir, temp_path, write_bytes
from storage.tours import sha256_file

__all__ = ["LRUCache", "MemoryInfo", "MemoryStore"]

log = logging.getLogger(__name__)

T = TypeVar("T")
INFO_FILE = "memory.json"


@dataclass(frozen=True)
class MemoryInfo:
    """What ``memory.json`` says about the memory file beside it."""

    file: str
    sha256: str
    bytes: int
    model_version: str
    parts: int
    frames: int
    extra: dict = field(default_factory=dict)  # the caller's small JSON facts (e.g. geometry)


class MemoryStore:
    """Save and load tour memories under ``tours_dir/<id>/`` (see the module docstring)."""

    def __init__(self, tours_dir: Path) -> None:
        self.tours_dir = Path(tours_dir)

    def save(
        self, tour_id: str, write: Callable[[Path], None], *, model_version: str, parts: int,
        frames: int, extra: dict | None = None,
    ) -> MemoryInfo:  # fmt: skip
        """Durably store the memory that ``write(path)`` writes; returns its info."""
        d = self.tours_dir / tour_id
        tmp = temp_path(d / "memory.safetensors")
        try:
            write(tmp)
            sha = sha256_file(tmp)
            target = d / f"memory-{sha[:16]}.safetensors"
            size = tmp.stat().st_size
            commit(tmp, target, "memory")
        finally:
            tmp.unlink(missing_ok=True)
        info = MemoryInfo(target.name, sha, size, model_version, parts, frames, extra or {})
        write_bytes(d / INFO_FILE, json.dumps(asdict(info)).encode(), "memory-info")
        for old in d.glob("memory-*.safetensors"):
            if old.name != target.name:
                old.unlink(missing_ok=True)
        fsync_dir(d)
        return info

    def stale_files(self, tour_id: str) -> list[Path]:
        """Memory files that ``memory.json`` does not name (a save that crashed part-way)."""
        info = self.info(tour_id)
        d = self.tours_dir / tour_id
        return [p for p in sorted(d.glob("memory-*.safetensors"))
                if info is None or p.name != info.file]  # fmt: skip

    def info(self, tour_id: str) -> MemoryInfo | None:
        try:
            raw = json.loads((self.tours_dir / tour_id / INFO_FILE).read_text())
            return MemoryInfo(**raw)
        except FileNotFoundError:
            return None
        except (ValueError, TypeError) as e:
            log.warning("tour %s: unreadable %s (%s); the memory will be rebuilt", tour_id,
                        INFO_FILE, e)  # fmt: skip
            return None

    def load(
        self, tour_id: str, read: Callable[[Path], T], *, model_version: str
    ) -> tuple[T, MemoryInfo] | tuple[None, str]:
        """(memory, info), or (None, why it is unusable: missing, checksum, model version)."""
        info = self.info(tour_id)
        if info is None:
            return None, "no saved memory"
        if info.model_version != model_version:
            return None, (f"saved memory made by model {info.model_version}, "
                          f"serving {model_version}")  # fmt: skip
        path = self.tours_dir / tour_id / info.file
        try:
            sha = sha256_file(path)
        except FileNotFoundError:
            return None, f"memory file {info.file} missing"
        if sha != info.sha256:
            return None, f"memory file {info.file} fails its checksum"
        try:
            return read(path), info
        except Exception as e:  # a file that passed its checksum but does not load
            return None, f"memory file {info.file} does not load: {type(e).__name__}: {e}"


class LRUCache(Generic[T]):
    """Least-recently-used cache holding at most ``budget_bytes`` of values. Thread-safe."""

    def __init__(self, budget_bytes: int) -> None:
        self.budget = int(budget_bytes)
        self._items: OrderedDict[str, tuple[T, int]] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()

    @property
    def nbytes(self) -> int:
        return self._bytes

    def __len__(self) -> int:
        return len(self._items)

    def __contains__(self, key: str) -> bool:
        return key in self._items

    def get(self, key: str) -> T | None:
        with self._lock:
            item = self._items.get(key)
            if item is None:
                return None
            self._items.move_to_end(key)
            return item[0]

    def put(self, key: str, value: T, nbytes: int) -> None:
        """Insert or replace; evicts the least recently used values past the budget (a value
        larger than the whole budget is not kept)."""
        with self._lock:
            self._pop(key)
            if nbytes > self.budget:
                return
            self._items[key] = (value, nbytes)
            self._bytes += nbytes
            while self._bytes > self.budget:
                self._pop(next(iter(self._items)))

    def pop(self, key: str) -> None:
        with self._lock:
            self._pop(key)

    def _pop(self, key: str) -> None:
        item = self._items.pop(key, None)
        if item is not None:
            self._bytes -= item[1]
