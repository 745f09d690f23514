"""The suite's material: a generated tour cut into MCAP parts, and a running server."""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.house import HouseConfig
from sim.world import WorldConfig, write_tour
from storage.tourfile import TourWriter, read_frames

__all__ = ["SMALL", "Parts", "make_parts", "sha256_bytes"]

SMALL = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=4, max_area_m2=60.0))


@dataclass(frozen=True)
class Parts:
    """Part files in order, their bytes' SHA-256 and frame counts."""

    paths: list[Path]
    sha256: list[str]
    frames: list[int]


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def make_parts(
    out_dir: Path, frames: int, parts: int, seed: int = 5, config: WorldConfig = SMALL
) -> Parts:
    """A generated tour of ``frames`` frames cut into ``parts`` MCAP files (chunks of 64 KiB,
    so a part has several)."""
    out_dir.mkdir(parents=True, exist_ok=True)
    whole = out_dir / "whole.mcap"
    write_tour(seed, whole, "train", config, max_frames=frames)
    got = list(read_frames(whole))
    bounds = np.linspace(0, len(got), parts + 1).astype(int)
    paths, counts = [], []
    for k in range(parts):
        path = out_dir / f"part{k + 1}.mcap"
        with TourWriter(path, chunk_size=64 << 10) as w:
            for f in got[bounds[k] : bounds[k + 1]]:
                w.write_frame(f)
        paths.append(path)
        counts.append(int(bounds[k + 1] - bounds[k]))
    return Parts(paths, [sha256_bytes(p.read_bytes()) for p in paths], counts)
