"""Answering: questions answered in arrival order on one inference thread (`AnswerQueue`),
masks become PNGs and connected regions (`instances`), top-down answers become egocentric
masks."""

from __future__ import annotations

import base64
import logging
import queue
import threading
import time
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

_WAKE, _WARM = object(), object()  # the inference thread's own signals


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

    When no question has come for ``quiet_s``, the thread also prepares newly published
    memories (`warm`): what all questions about a memory share is computed once per version,
    and the first question after a change would otherwise pay it (about a second at 500x500
    cells on the 2-core CPU; `emqa bench`'s ``ask_cold_ms``). Only in quiet spells, because
    a question that comes while a memory is being prepared waits for it: under a steady load
    of questions (and of uploads, each asking for its tour to be prepared) nothing is."""

    quiet_s = 0.5

    def __init__(self, engine: MemoryEngine) -> None:
        self.engine = engine
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()
        self._closed = False
        # what to prepare: for each key (a tour), how to get its latest memory; oldest first
        self._warms: dict[str, Callable[[], SceneMemory | None]] = {}
        self._last_ask = float("-inf")  # when the last question was answered (monotonic)

    def answer(self, state: SceneMemory, question: str) -> np.ndarray:
        """(rows, cols) float32 probabilities for one question (blocks; call off the loop)."""
        self._ensure_worker()
        done: Future = Future()
        self._queue.put((state, question, done))
        return done.result()

    def warm(self, key: str, latest: Callable[[], SceneMemory | None]) -> None:
        """In the next quiet spell, prepare the answers of the memory ``latest()`` then gives
        (None: nothing to prepare); ``key`` (a tour) is prepared once however often it is
        asked for meanwhile. Nothing once the queue is closed.

        This never starts the inference thread (`start` or a question does): called from an
        ingest worker, it would start it at the worker's lower CPU priority (Linux threads
        inherit their creator's nice value), and under `emqa reliability --parts load`
        every question then took 30% longer (57-74 against 44-55 ms)."""
        with self._lock:
            if self._closed:
                return
            self._warms.pop(key, None)
            self._warms[key] = latest
        self._queue.put(_WAKE)

    def start(self) -> None:
        """Start the inference thread now (from a thread of normal priority)."""
        self._ensure_worker()

    def close(self) -> None:
        """Stop the inference thread once the questions already queued are answered (memories
        still waiting to be prepared are left: a question prepares its own)."""
        with self._lock:
            thread, self._thread, self._closed = self._thread, None, True
            self._warms.clear()
        if thread is not None:
            self._queue.put(None)
            thread.join()

    def _ensure_worker(self) -> None:
        with self._lock:
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name="emqa-answers",
                                                daemon=True)  # fmt: skip
                self._thread.start()

    def _next(self):
        """The next question (or wake-up, or None: stop); ``_WARM`` when a memory waits to be
        prepared and no question has come for ``quiet_s``."""
        while True:
            with self._lock:
                waiting = bool(self._warms)
            if not waiting:
                return self._queue.get()
            left = self._last_ask + self.quiet_s - time.monotonic()
            try:
                return self._queue.get(timeout=left) if left > 0 else self._queue.get_nowait()
            except queue.Empty:
                if left <= 0:
                    return _WARM

    def _work(self) -> None:
        while (item := self._next()) is not None:
            if item is _WAKE:
                continue
            if item is _WARM:
                self._prepare_oldest()
                continue
            state, question, done = item
            if not done.set_running_or_notify_cancel():
                continue
            try:
                done.set_result(self.engine.answer(state, [question])[0])
            except BaseException as e:  # the asker gets it; the worker goes on
                done.set_exception(e)
            finally:
                self._last_ask = time.monotonic()

    def _prepare_oldest(self) -> None:
        with self._lock:
            if not self._warms:
                return
            key = next(iter(self._warms))
            latest = self._warms.pop(key)
        try:
            state = latest()
            if state is not None:
                t0 = time.perf_counter()
                self.engine.prepare_answers(state)
                log.debug("%s: answers prepared in %.0f ms", key,
                          1000 * (time.perf_counter() - t0))  # fmt: skip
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
