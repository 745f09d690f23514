"""The memory store (checksum, model version, atomic switch) and the byte-budget LRU cache."""

from __future__ import annotations

import json
from pathlib import Path

from storage.memories import LRUCache, MemoryStore


def _writer(data: bytes):
    def write(path: Path) -> None:
        path.write_bytes(data)

    return write


def test_a_saved_memory_loads_back_with_its_info(tmp_path):
    """test that save then load gives the same bytes and the saved counts."""
    (tmp_path / "t").mkdir()
    store = MemoryStore(tmp_path)
    store.save("t", _writer(b"abc"), model_version="v1", parts=2, frames=7, extra={"k": 1})
    value, info = store.load("t", Path.read_bytes, model_version="v1")
    assert value == b"abc" and (info.parts, info.frames, info.extra) == (2, 7, {"k": 1})


def test_a_newer_save_replaces_the_old_file(tmp_path):
    """test that a second save switches memory.json and removes the older file."""
    (tmp_path / "t").mkdir()
    store = MemoryStore(tmp_path)
    store.save("t", _writer(b"one"), model_version="v1", parts=1, frames=1)
    store.save("t", _writer(b"two"), model_version="v1", parts=2, frames=2)
    assert len(list((tmp_path / "t").glob("memory-*.safetensors"))) == 1
    assert store.load("t", Path.read_bytes, model_version="v1")[0] == b"two"


def test_a_corrupt_or_foreign_memory_is_unusable(tmp_path):
    """test that a failed checksum or another model version makes load say why."""
    (tmp_path / "t").mkdir()
    store = MemoryStore(tmp_path)
    store.save("t", _writer(b"abc"), model_version="v1", parts=1, frames=1)
    assert "v1" in store.load("t", Path.read_bytes, model_version="v2")[1]
    info = json.loads((tmp_path / "t" / "memory.json").read_text())
    (tmp_path / "t" / info["file"]).write_bytes(b"abd")
    value, why = store.load("t", Path.read_bytes, model_version="v1")
    assert value is None and "checksum" in why
    assert store.load("nothing", Path.read_bytes, model_version="v1") == (None, "no saved memory")


def test_the_cache_evicts_least_recently_used_past_its_budget():
    """test that the LRU keeps at most its byte budget, evicting the least recently used."""
    cache: LRUCache[str] = LRUCache(10)
    cache.put("a", "A", 4)
    cache.put("b", "B", 4)
    assert cache.get("a") == "A"  # b is now the least recently used
    cache.put("c", "C", 4)
    assert "b" not in cache and cache.get("a") == "A" and cache.get("c") == "C"
    assert cache.nbytes == 8
    cache.put("huge", "H", 11)
    assert "huge" not in cache and cache.nbytes == 8
