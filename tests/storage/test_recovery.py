"""Start-up recovery (storage.recovery): leftovers of a crash removed, stored parts checked,
memory leftovers removed. The crashes are real: a subprocess SIGKILLs itself at a named step
(storage._faults)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from storage.memories import MemoryStore
from storage.recovery import recover
from storage.tours import TourStatus, TourStore
from tests.storage._parts import add_part, small_part

ROOT = Path(__file__).resolve().parents[2]


def _crash_adding(data: Path, tour_id: str, part: int, src: Path, step: str) -> None:
    """Add a part in a subprocess armed to SIGKILL itself at ``step``; it must die there."""
    code = textwrap.dedent(f"""
        from pathlib import Path
        from storage.tours import TourStore, scan_part
        store = TourStore(Path({str(data)!r}))
        tmp = store.incoming_path({tour_id!r})
        tmp.write_bytes(Path({str(src)!r}).read_bytes())
        store.add_part({tour_id!r}, {part}, tmp, scan_part(tmp))
    """)
    env = {**os.environ, "PYTHONPATH": str(ROOT), "EMQA_CRASH_AT": step}
    run = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, timeout=60)
    assert run.returncode == -signal.SIGKILL, run.stderr.decode()[-2000:]


def _leftovers(data: Path) -> list[str]:
    return sorted(str(p.relative_to(data)) for p in data.rglob("*")
                  if p.name.startswith(".") or p.name.endswith(".tmp"))  # fmt: skip


@pytest.mark.parametrize(
    "step", ["part:written", "part:fsynced", "part:renamed", "part:dir-fsynced", "part:indexed"]
)
def test_a_crash_adding_a_part_leaves_the_index_and_files_consistent(tmp_path, step):
    """test that after a SIGKILL at each step of storing a part, recovery leaves no temporary
    file, part 1 intact, and part 2 either stored whole (crash after the index commit) or
    absent so that sending it again stores it."""
    data = tmp_path / "d"
    a, b = small_part(tmp_path / "a.mcap", 0, 3), small_part(tmp_path / "b.mcap", 3, 2)
    store = TourStore(data)
    tid = store.create("t").id
    add_part(store, tid, 1, a)
    store.close()
    _crash_adding(data, tid, 2, b, step)
    store = TourStore(data)
    report = recover(store)
    assert _leftovers(data) == [] and not report.damaged
    parts = store.parts(tid)
    assert store.part_path(tid, 1).read_bytes() == a.read_bytes()
    if step == "part:indexed":
        assert [p.part for p in parts] == [1, 2]
        assert store.part_path(tid, 2).read_bytes() == b.read_bytes()
    else:
        assert [p.part for p in parts] == [1]
        assert sorted(p.name for p in (data / "tours" / tid / "parts").iterdir()) == [
            "000001.mcap"]  # fmt: skip
        assert add_part(store, tid, 2, b)[1]  # the resend stores it
    assert store.get(tid).frames == 5


def test_a_missing_or_changed_part_marks_the_tour_damaged(tmp_path):
    """test that recovery marks a tour damaged when a stored part is gone, cut or has a flipped
    bit, leaves intact tours alone, and that damaged tours are not scheduled for ingest."""
    data = tmp_path / "d"
    store = TourStore(data)
    src = small_part(tmp_path / "a.mcap", 0, 3)
    ids = [store.create(n).id for n in ("ok", "gone", "cut", "flip")]
    for tid in ids:
        add_part(store, tid, 1, src)
    store.part_path(ids[1], 1).unlink()
    raw = src.read_bytes()
    store.part_path(ids[2], 1).write_bytes(raw[:-10])
    flipped = bytearray(raw)
    flipped[len(raw) // 2] ^= 0x10
    store.part_path(ids[3], 1).write_bytes(bytes(flipped))
    report = recover(store)
    assert sorted(report.damaged) == sorted(ids[1:])
    assert "missing" in report.damaged[ids[1]] and "bytes" in report.damaged[ids[2]]
    assert "SHA-256" in report.damaged[ids[3]]
    assert [store.get(t).status for t in ids] == [TourStatus.INGESTING] + [
        TourStatus.DAMAGED] * 3  # fmt: skip
    assert store.ids_behind() == [ids[0]]
    # sizes alone do not see the flipped bit, and do not clear the mark the SHA-256 set
    assert sorted(recover(store, verify=False).damaged) == sorted(ids[1:3])
    assert store.get(ids[3]).status is TourStatus.DAMAGED


def test_orphans_of_creates_deletes_and_memory_saves_are_removed(tmp_path):
    """test that recovery removes a tour folder the index does not know, a half-deleted tour,
    temporaries and a memory file that memory.json does not name, and keeps partial uploads
    and the current memory."""
    data = tmp_path / "d"
    store = TourStore(data)
    tid = store.create("t").id
    mem = MemoryStore(store.tours_dir)
    mem.save(tid, lambda p: p.write_bytes(b"memory one"), model_version="m", parts=0, frames=0)
    info = mem.info(tid)
    assert info is not None
    d = store.tour_dir(tid)
    (d / "memory-0123456789abcdef.safetensors").write_bytes(b"a save that crashed")
    (d / ".memory.safetensors.abc.tmp").write_bytes(b"x")
    (d / "parts" / ".incoming-abc.tmp").write_bytes(b"x")
    (d / "uploads").mkdir()
    (d / "uploads" / "000001-100.partial").write_bytes(b"kept")
    (store.tours_dir / "00000000deadbeef" / "parts").mkdir(parents=True)
    (store.tours_dir / f".deleted-{tid}-1234").mkdir()
    report = recover(store)
    assert len(report.removed) == 5, report.removed
    assert _leftovers(data) == []
    assert sorted(p.name for p in d.iterdir()) == sorted(
        [info.file, "memory.json", "parts", "uploads"])  # fmt: skip
    assert (d / "uploads" / "000001-100.partial").read_bytes() == b"kept"
    assert sorted(p.name for p in store.tours_dir.iterdir()) == [tid]
