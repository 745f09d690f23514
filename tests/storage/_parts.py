"""Tiny tour parts for the store's tests: 32x24 frames, flat colours, depth 1 m, identity poses."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from storage.conventions import Intrinsics
from storage.tourfile import TourFrame, TourWriter
from storage.tours import TourStore, scan_part


def small_part(path: Path, start: int, n: int) -> Path:
    """Frames ``start`` .. ``start + n - 1`` (stamps 0.1 s apart) as one part file."""
    intr = Intrinsics.from_hfov(32, 24)
    with TourWriter(path) as w:
        for i in range(start, start + n):
            rgb = np.full((24, 32, 3), i % 255, np.uint8)
            w.write_frame(TourFrame(i, i * 100_000_000, rgb, np.ones((24, 32), np.float32), intr,
                                    np.eye(4)))  # fmt: skip
    return path


def add_part(store: TourStore, tour_id: str, part: int, src: Path):
    """Store a copy of ``src`` as part ``part`` the way the service does (scan, then add)."""
    tmp = store.incoming_path(tour_id)
    tmp.write_bytes(src.read_bytes())
    return store.add_part(tour_id, part, tmp, scan_part(tmp))
