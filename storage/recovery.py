"""Start-up recovery: after a crash (a SIGKILL, a power loss) the data folder may hold what a
write in progress left behind. Before serving, ``recover`` makes it match the index again:

- temporary files (``.*.tmp``: parts being received or committed, memories and exports being
  written) are removed; so are the folders of tours deleted half-way (``.deleted-*``) and tour
  folders the index does not know (a create that crashed before its commit);
- a part file beyond the tour's indexed parts (renamed, index not committed: never
  acknowledged) is removed, so the client's resend stores it again;
- every indexed part is checked against its row (size, and with ``verify`` its SHA-256); a
  missing or changed one marks the tour damaged (status ``damaged``, nothing ingested from it);
- memory files other than the one ``memory.json`` names are removed (a save that crashed after
  its rename); a memory whose checksum fails is rebuilt later, on first use
  (``storage.memories``).

Partial resumable uploads (``uploads/*.partial``) are kept: their size is the offset to resume
from.
"""

from __future__ import annotations

import logging
import re
import shutil
from dataclasses import dataclass, field
from pathlib import Path

from storage.memories import MemoryStore
from storage.tours import TourStore, sha256_file

__all__ = ["RecoveryReport", "recover"]

log = logging.getLogger(__name__)

_PART = re.compile(r"^(\d{6})\.mcap$")
_ID = re.compile(r"^[0-9a-f]{16}$")


@dataclass
class RecoveryReport:
    """What ``recover`` removed and found, as paths relative to the data folder."""

    removed: list[str] = field(default_factory=list)
    damaged: dict[str, str] = field(default_factory=dict)  # tour id -> why
    parts_checked: int = 0


def _remove(path: Path, root: Path, report: RecoveryReport) -> None:
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path, ignore_errors=True)
    else:
        path.unlink(missing_ok=True)
    report.removed.append(str(path.relative_to(root)))


def _temporaries(d: Path) -> list[Path]:
    return [p for p in d.iterdir() if p.name.startswith(".") and p.name.endswith(".tmp")]


def recover(store: TourStore, verify: bool = True) -> RecoveryReport:
    """Bring the data folder back to what the index says (see the module docstring)."""
    report = RecoveryReport()
    root = store.root
    known = set(store.all_ids())
    for p in sorted(store.tours_dir.iterdir()):
        half_deleted = p.name.startswith(".")  # .deleted-* folders (and temporaries)
        unknown = p.is_dir() and _ID.match(p.name) is not None and p.name not in known
        if half_deleted or unknown:
            _remove(p, root, report)
    memories = MemoryStore(store.tours_dir)
    for tour_id in sorted(known):
        d = store.tour_dir(tour_id)
        rec = store.get(tour_id)
        for sub in (d, d / "parts", d / "uploads"):
            if sub.is_dir():
                for tmp in _temporaries(sub):
                    _remove(tmp, root, report)
        parts_dir = d / "parts"
        if parts_dir.is_dir():
            for f in sorted(parts_dir.iterdir()):
                m = _PART.match(f.name)
                if m and int(m.group(1)) > rec.parts:
                    _remove(f, root, report)  # renamed but never indexed nor acknowledged
        for f in memories.stale_files(tour_id):
            _remove(f, root, report)
        problems = []
        for part in store.parts(tour_id):
            path = store.part_path(tour_id, part.part)
            report.parts_checked += 1
            if not path.is_file():
                problems.append(f"part {part.part} is missing")
            elif path.stat().st_size != part.bytes:
                problems.append(f"part {part.part} holds {path.stat().st_size} bytes, "
                                f"stored {part.bytes}")  # fmt: skip
            elif verify and sha256_file(path) != part.sha256:
                problems.append(f"part {part.part} fails its SHA-256")
        if problems:
            why = "damaged: " + "; ".join(problems)
            report.damaged[tour_id] = why
            store.set_damaged(tour_id, why)
            log.error("tour %s: %s", tour_id, why)
        elif rec.damaged and verify:
            store.set_damaged(tour_id, None)  # repaired by hand
    if report.removed:
        log.warning("start-up recovery removed %d leftovers: %s", len(report.removed),
                    ", ".join(report.removed[:20]))  # fmt: skip
    return report
