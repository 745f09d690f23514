"""Answering: questions on one memory share a pass (`AnswerBatcher`), masks become PNGs and
connected regions (`instances`), top-down answers become egocentric masks."""

from __future__ import annotations

import base64
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from models.memory import SceneMemory
from service.engine import MemoryEngine
from storage.conventions import MapGeometry

__all__ = ["AnswerBatcher", "Region", "png_base64", "regions"]


def png_base64(mask: np.ndarray) -> str:
    """A bool/uint8 (H, W) mask as a base64 PNG of 0/255 (row 0 first, as the array)."""
    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * np.uint8(255))
    if not ok:  # cv2 fails only on an empty image
        raise ValueError(f"cannot encode a {mask.shape} mask as PNG")
    return base64.b64encode(buf.tobytes()).decode("ascii")


@dataclass
class _Batch:
    questions: list[str] = field(default_factory=list)
    done: threading.Event = field(default_factory=threading.Event)
    result: np.ndarray | None = None
    error: BaseException | None = None
    closed: bool = False


class AnswerBatcher:
    """Questions arriving on the same memory snapshot within ``window_s`` of each other are
    answered in one `MemoryEngine.answer` call (one memory encoding, batched decodes)."""

    def __init__(self, engine: MemoryEngine, window_s: float) -> None:
        self.engine = engine
        self.window_s = window_s
        self._lock = threading.Lock()
        self._pending: dict[int, _Batch] = {}

    def answer(self, state: SceneMemory, question: str) -> np.ndarray:
        """(rows, cols) float32 probabilities for one question (blocks; call off the loop)."""
        key = id(state)
        with self._lock:
            batch = self._pending.get(key)
            leader = batch is None
            if batch is None:
                batch = self._pending[key] = _Batch()
            index = len(batch.questions)
            batch.questions.append(question)
        if leader:
            if self.window_s > 0:
                time.sleep(self.window_s)
            with self._lock:
                self._pending.pop(key, None)
            try:
                batch.result = self.engine.answer(state, batch.questions)
            except BaseException as e:
                batch.error = e
            finally:
                batch.done.set()
        else:
            batch.done.wait()
        if batch.error is not None:
            raise batch.error
        assert batch.result is not None
        return batch.result[index]


@dataclass(frozen=True)
class Region:
    """A connected answer region: centroid (world x, y m), area (m²), cells (flat ids)."""

    centroid_m: tuple[float, float]
    area_m2: float
    cells: np.ndarray


def regions(mask: np.ndarray, geom: MapGeometry, min_cells: int, limit: int) -> list[Region]:
    """The 8-connected regions of a (rows, cols) mask with at least ``min_cells`` cells,
    largest first, at most ``limit``."""
    n, labels, stats, centroids = cv2.connectedComponentsWithStats(
        mask.astype(np.uint8), connectivity=8
    )
    order = sorted(range(1, n), key=lambda i: -int(stats[i, cv2.CC_STAT_AREA]))
    out: list[Region] = []
    for i in order:
        area = int(stats[i, cv2.CC_STAT_AREA])
        if area < min_cells or len(out) >= limit:
            break
        cx, cy = centroids[i]  # (col, row) in cell units, cell centres at integers
        x, y = geom.cell_centre(np.asarray(cy), np.asarray(cx))
        cells = np.flatnonzero(labels.reshape(-1) == i)
        out.append(Region((round(float(x), 4), round(float(y), 4)),
                          round(area * geom.cell_m**2, 6), cells))  # fmt: skip
    return out
