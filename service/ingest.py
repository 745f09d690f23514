"""Tour memories kept up to date off the event loop: a worker pool ingests stored parts, saves
the memory after each part and publishes it to an LRU cache; readers take immutable snapshots.

One tour ingests on one worker at a time (its parts in order); different tours ingest in
parallel on ``ingest_workers`` threads. A question never waits for an ingest: it reads the last
published snapshot. The workers run at a lower CPU priority (``nice``, Linux): a question is
someone waiting, an ingest is background work that catches up when questions leave the CPU.

A part ingests into a copy of the memory on the models' device (a GPU's, where they run
there); what is published and saved is its CPU copy, which the questions' masks, time bins and
the files read.
"""

from __future__ import annotations

import functools
import logging
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from models.memory import SceneMemory
from service.engine import MemoryEngine
from storage import crash_point
from storage.conventions import MapGeometry
from storage.exceptions import TourNotFound
from storage.memories import LRUCache, MemoryStore
from storage.tours import TourStore

__all__ = ["MemoryManager", "Snapshot"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Snapshot:
    """A published memory: never mutated. ``parts``/``frames``: what it holds."""

    state: SceneMemory
    parts: int
    frames: int


def _lower_priority(nice: int) -> None:
    """Raise this thread's nice value by ``nice`` (Linux threads are scheduled one by one;
    the threads torch starts from here inherit it). Elsewhere: nothing, logged once."""
    if nice <= 0:
        return
    try:
        tid = threading.get_native_id()
        os.setpriority(os.PRIO_PROCESS, tid, min(19, os.getpriority(os.PRIO_PROCESS, tid) + nice))
    except (AttributeError, OSError) as e:
        log.info("ingest workers keep the normal priority (%s)", e)


def _geom_dict(g: MapGeometry) -> dict:
    return g.to_dict()


class MemoryManager:
    """Memories of the tours in ``store`` (see the module docstring)."""

    def __init__(
        self, store: TourStore, engine: MemoryEngine, *, cache_bytes: int, workers: int,
        batch_frames: int = 16, nice: int = 0,
        on_idle: Callable[[str], None] | None = None,
    ) -> None:  # fmt: skip
        """``on_idle(tour_id)``: called on the worker when a tour's ingest has caught up
        (nothing more queued)."""
        self.store = store
        self.on_idle = on_idle
        self.engine = engine
        self.memories = MemoryStore(store.tours_dir)
        self.cache: LRUCache[Snapshot] = LRUCache(cache_bytes)
        self.batch_frames = batch_frames
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="emqa-ingest",
                                        initializer=_lower_priority, initargs=(nice,))  # fmt: skip
        self._lock = threading.Lock()
        self._load_locks: dict[str, threading.Lock] = {}
        self._running: set[str] = set()
        self._dirty: set[str] = set()
        self._idle = threading.Condition(self._lock)

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Catch up tours whose memory lacks stored parts (after a restart)."""
        for tour_id in self.store.ids_behind():
            self.schedule(tour_id)

    def close(self) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)

    def busy(self, tour_id: str) -> bool:
        with self._lock:
            return tour_id in self._running

    def wait_idle(self, tour_id: str, timeout_s: float) -> bool:
        """Block until no ingest of the tour runs or is queued (tests, CLI)."""
        deadline = time.monotonic() + timeout_s
        with self._idle:
            while tour_id in self._running:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._idle.wait(left)
        return True

    # -- ingest ---------------------------------------------------------------------------
    def schedule(self, tour_id: str) -> None:
        """Ingest the tour's stored parts the memory lacks (coalesced while one runs)."""
        with self._lock:
            if tour_id in self._running:
                self._dirty.add(tour_id)
                return
            self._running.add(tour_id)
        self._pool.submit(self._run, tour_id)

    def _run(self, tour_id: str) -> None:
        try:
            while True:
                self._catch_up(tour_id)
                with self._lock:
                    if tour_id not in self._dirty:
                        break
                    self._dirty.discard(tour_id)
            if self.on_idle is not None:
                self.on_idle(tour_id)
        finally:
            with self._idle:
                self._running.discard(tour_id)
                self._dirty.discard(tour_id)
                self._idle.notify_all()

    def _catch_up(self, tour_id: str) -> None:
        part = 0
        try:
            snap = self.snapshot(tour_id, rebuild=False)
            rec = self.store.get(tour_id)
            if snap.parts > rec.parts_in_memory:  # a crash after the save, before the record
                self.store.set_memory_progress(tour_id, snap.parts, snap.frames)
            for p in self.store.parts(tour_id)[snap.parts :]:
                part = p.part
                t0 = time.perf_counter()
                pipe = self.engine.pipeline
                work = pipe.memory_on(snap.state, copy=True)  # on the models' device
                n = self.engine.ingest(work, self.store.iter_part_frames(tour_id, p.part),
                                       self.batch_frames)  # fmt: skip
                state = pipe.memory_on(work, "cpu")
                snap = Snapshot(state, p.part, snap.frames + n)
                with self._load_lock(tour_id):  # a reader never sees a half-switched pair
                    self.memories.save(
                        tour_id, functools.partial(self.engine.save, state),
                        model_version=self.engine.version, parts=snap.parts,
                        frames=snap.frames, extra={"geom": _geom_dict(state.geom)},
                    )  # fmt: skip
                    self.cache.put(tour_id, snap, self.engine.nbytes(state))
                crash_point("memory:saved")
                self.store.set_memory_progress(tour_id, snap.parts, snap.frames)
                log.info("tour %s: part %d ingested, %d frames in %.2f s", tour_id, p.part, n,
                         time.perf_counter() - t0)  # fmt: skip
        except TourNotFound:
            self.cache.pop(tour_id)  # deleted meanwhile
        except Exception as e:
            if not self._exists(tour_id):
                self.cache.pop(tour_id)
                return
            log.exception("tour %s: ingesting part %d failed", tour_id, part)
            self.store.set_error(tour_id, f"ingesting part {part} failed: {type(e).__name__}: {e}")

    def _exists(self, tour_id: str) -> bool:
        try:
            self.store.get(tour_id)
        except TourNotFound:
            return False
        return True

    # -- reading --------------------------------------------------------------------------
    def snapshot(self, tour_id: str, rebuild: bool = True) -> Snapshot:
        """The tour's published memory: from the cache, else loaded from disk. A missing,
        corrupt or other-model memory gives an empty snapshot and (``rebuild``) schedules
        rebuilding it from the stored parts."""
        snap = self.cache.get(tour_id)
        if snap is not None:
            return snap
        with self._load_lock(tour_id):
            snap = self.cache.get(tour_id)
            if snap is not None:
                return snap
            rec = self.store.get(tour_id)
            value, info = self.memories.load(tour_id, self.engine.load,
                                             model_version=self.engine.version)  # fmt: skip
            if value is not None and not isinstance(info, str):
                snap = Snapshot(value, info.parts, info.frames)
                self.cache.put(tour_id, snap, self.engine.nbytes(value))
                return snap
            snap = Snapshot(self.engine.pipeline.memory_on(self.engine.new_state(), "cpu"), 0, 0)
            if rec.parts and rec.parts_in_memory:  # a memory was saved but is unusable
                log.warning("tour %s: %s; rebuilding the memory from its %d parts", tour_id,
                            info, rec.parts)  # fmt: skip
                self.store.set_memory_progress(tour_id, 0, 0)
            if rec.parts and rebuild:
                self.schedule(tour_id)
            return snap

    def _load_lock(self, tour_id: str) -> threading.Lock:
        with self._lock:
            return self._load_locks.setdefault(tour_id, threading.Lock())

    def geometry(self, tour_id: str) -> MapGeometry | None:
        """The memory's map geometry without loading it (None before the first frame)."""
        snap = self.cache.get(tour_id)
        if snap is not None:
            g = snap.state.geom
        else:
            info = self.memories.info(tour_id)
            if info is None or "geom" not in info.extra:
                return None
            try:
                g = MapGeometry(**info.extra["geom"])
            except TypeError:
                return None
        return g if g.rows and g.cols else None

    def forget(self, tour_id: str) -> None:
        self.cache.pop(tour_id)
        with self._lock:
            self._load_locks.pop(tour_id, None)
