"""Answering: questions answered in arrival order on one inference thread (`AnswerQueue`),
masks become PNGs and connected regions (`instances`), top-down answers become egocentric
masks."""

from __future__ import annotations

import base64
import itertools
import logging
import queue
import threading
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass

import cv2
import numpy as np

from models.memory import SceneMemory
from service.engine import MemoryEngine
from storage.conventions import MapGeometry

__all__ = ["AnswerQueue", "Region", "png_base64", "regions"]

log = logging.getLogger(__name__)

_ASK, _STOP, _WARM = 0, 1, 2  # what the inference thread takes first


def png_base64(mask: np.ndarray) -> str:
    """A bool/uint8 (H, W) mask as a base64 PNG of 0/255 (row 0 first, as the array)."""
    ok, buf = cv2.imencode(".png", mask.astype(np.uint8) * np.uint8(255))
    if not ok:  # cv2 fails only on an empty image
        raise ValueError(f"cannot encode a {mask.shape} mask as PNG")
    return base64.b64encode(buf.tobytes()).decode("ascii")


class AnswerQueue:
    """Questions answered one at a time, in arrival order, on one inference thread.

    A question's model work (the cached LingUNet encoding aside) is all per question and bound
    by memory bandwidth: answered side by side in request threads they only contend for the
    two cores (and every torch call brings its own OpenMP team), and answered as a batch each
    waits for the whole batch. In order, one at a time, a question waits for those before it
    only: `emqa reliability --parts load` measured the difference (docs/reliability.md). The
    rest of an ask (regions, PNGs, egocentric masks) stays in the request's thread.

    While no question waits, the thread also prepares newly published memories (`warm`): what
    all questions about a memory share is computed once per version, and the first question
    after a change would otherwise pay it (about a second at 500x500 cells on the 2-core CPU;
    `emqa bench`'s ``ask_cold_ms``)."""

    def __init__(self, engine: MemoryEngine) -> None:
        self.engine = engine
        self._queue: queue.PriorityQueue = queue.PriorityQueue()
        self._seq = itertools.count()  # arrival order within a priority
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closed = False

    def answer(self, state: SceneMemory, question: str) -> np.ndarray:
        """(rows, cols) float32 probabilities for one question (blocks; call off the loop)."""
        self._ensure_worker()
        done: Future = Future()
        self._queue.put((_ASK, next(self._seq), (state, question, done)))
        return done.result()

    def warm(self, state: SceneMemory, current: Callable[[], bool]) -> None:
        """Prepare ``state``'s answers when no question waits, if ``current()`` still says
        it is the memory questions will read (a newer one may have been published since).
        Nothing once the queue is closed."""
        if self._ensure_worker(unless_closed=True):
            self._queue.put((_WARM, next(self._seq), (state, current)))

    def close(self) -> None:
        """Stop the inference thread once the questions already queued are answered (memories
        still waiting to be prepared are left: a question prepares its own)."""
        with self._lock:
            thread, self._thread, self._closed = self._thread, None, True
        if thread is not None:
            self._queue.put((_STOP, next(self._seq), None))
            thread.join()

    def _ensure_worker(self, unless_closed: bool = False) -> bool:
        """Start the inference thread if none runs; False (and none started) when
        ``unless_closed`` and the queue is closed."""
        with self._lock:
            if unless_closed and self._closed:
                return False
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name="emqa-answers",
                                                daemon=True)  # fmt: skip
                self._thread.start()
            return True

    def _work(self) -> None:
        while True:
            kind, _, item = self._queue.get()
            if kind == _STOP:
                return
            if kind == _WARM:
                self._prepare(*item)
                continue
            state, question, done = item
            if not done.set_running_or_notify_cancel():
                continue
            try:
                done.set_result(self.engine.answer(state, [question])[0])
            except BaseException as e:  # the asker gets it; the worker goes on
                done.set_exception(e)

    def _prepare(self, state: SceneMemory, current: Callable[[], bool]) -> None:
        try:
            if current():
                self.engine.prepare_answers(state)
        except Exception:  # a question about it will meet (and report) the same
            log.exception("preparing a memory's answers failed")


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
