"""emqa storage: tour files (MCAP), the tour store (parts + SQLite index) and memory store."""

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
    "discover",
    "recover",
    "scan_part",
]
