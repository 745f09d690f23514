"""emqa storage: tour files (MCAP), the tour store (parts + SQLite index) and memory store.

Besides the stores, what the service builds on: durable file writes (`temp_path`, `commit`,
`fsync_dir`), the crash points the reliability suite kills the server at (`crash_point`, the
`CRASH_ENV` variable naming one of `CRASH_STEPS`), MCAP records read lazily (`iter_records`)
and the Foxglove schemas' descriptors (`file_descriptor_set`).
"""

from storage._durable import commit, fsync_dir, temp_path
from storage._faults import ENV as CRASH_ENV
from storage._faults import STEPS as CRASH_STEPS
from storage._faults import crash_point
from storage._foxglove import file_descriptor_set
from storage._mcapstream import iter_records
from storage.exceptions import (
    InvalidTour,
    PartConflict,
    PartOutOfOrder,
    PartTooLarge,
    SourceConflict,
    StorageError,
    TourNotFound,
)
from storage.memories import LRUCache, MemoryInfo, MemoryStore
from storage.recovery import RecoveryReport, recover
from storage.sources import Roles, SourceOptions, Up, discover
from storage.tours import (
    TOUR_ID_PATTERN,
    PartRecord,
    PartScan,
    TourRecord,
    TourStatus,
    TourStore,
    scan_part,
)

__all__ = [
    "CRASH_ENV",
    "CRASH_STEPS",
    "TOUR_ID_PATTERN",
    "InvalidTour",
    "LRUCache",
    "MemoryInfo",
    "MemoryStore",
    "PartConflict",
    "PartOutOfOrder",
    "PartRecord",
    "PartScan",
    "PartTooLarge",
    "RecoveryReport",
    "Roles",
    "SourceConflict",
    "SourceOptions",
    "StorageError",
    "TourNotFound",
    "TourRecord",
    "TourStatus",
    "TourStore",
    "Up",
    "commit",
    "crash_point",
    "discover",
    "file_descriptor_set",
    "fsync_dir",
    "iter_records",
    "recover",
    "scan_part",
    "temp_path",
]
