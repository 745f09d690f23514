"""What the routes call: the store, the memories and the engine, and the operations on them.

Everything here is synchronous and may block (disk, models); routes run it in a thread.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
import threading
import time
from pathlib import Path
from typing import BinaryIO

import numpy as np

from models.device import describe_device, resolve_device
from models.memory import SceneMemory
from models.pipeline import OutputSpace
from models.question import QuestionType, parse_question
from service._allocator import tune_allocator
from service.answers import AnswerQueue, png_base64, regions
from service.auth import KeyRing, RateLimiter, Tenant
from service.engine import MemoryEngine
from service.errors import Busy, FrameOutOfRange, MemoryEmpty, QuotaExceeded
from service.export import AnswerProducts, TourProducts, merge_parts, write_export
from service.ingest import MemoryManager
from service.render import jpeg, semantic_map_png
from service.schemas import (
    AskRequest,
    AskResponse,
    EgocentricMask,
    FrameRef,
    IngestProgress,
    Instance,
    MapPlacement,
    Parsed,
    PartAck,
    SourceOut,
    TopdownMask,
    TourOut,
    TourPage,
)
from service.settings import Settings
from storage import commit, crash_point, temp_path
from storage.recovery import recover
from storage.sources import SourceOptions
from storage.tours import TourRecord, TourStore, scan_part

__all__ = ["ServiceContext"]

log = logging.getLogger(__name__)


class ServiceContext:
    """The service's state, built by `create_app` from the settings."""

    def __init__(self, settings: Settings) -> None:
        tune_allocator()  # also where the app is served without `emqa serve`
        self.settings = settings
        device = resolve_device(settings.device)  # DeviceUnavailable before any file is opened
        self.store = TourStore(settings.data_dir)
        self.engine = MemoryEngine.from_settings(settings)
        self.engine.pipeline.to(device)
        self.engine.pipeline.cuda_precision = settings.cuda_precision
        info = describe_device(device)  # what /health says of it
        self.device, self.gpu = str(info["device"]), info.get("gpu")
        self.memories = MemoryManager(
            self.store, self.engine, cache_bytes=settings.memory_cache_bytes,
            workers=settings.ingest_workers, batch_frames=settings.ingest_batch_frames,
            nice=settings.ingest_nice, on_idle=self._prepare_answers,
        )  # fmt: skip
        self.answers = AnswerQueue(self.engine)
        self._upload_locks: dict[tuple[str, int], asyncio.Lock] = {}
        t, cfg = settings.answer_threshold, self.engine.pipeline.cfg
        self.threshold = t if t is not None else cfg.answer_threshold
        e = settings.egocentric_threshold
        self.ego_threshold = e if e is not None else t if t is not None else (
            cfg.egocentric_answer_threshold)  # fmt: skip
        self.keys = KeyRing(settings.keys_file)
        self.limiter = RateLimiter()
        self._pending_asks = 0
        self._asks_lock = threading.Lock()

    # -- tenants --------------------------------------------------------------------------
    def authenticate(self, authorization: str | None) -> Tenant:
        """The request's tenant (401 without a valid key), one request off its rate (429)."""
        tenant = self.keys.authenticate(authorization)
        self.limiter.take(tenant)
        return tenant

    def own(self, tenant: Tenant, tour_id: str) -> TourRecord:
        """The tour if it is the tenant's; 404 as for no tour otherwise."""
        return self.store.owned(tour_id, tenant.name)

    def create_tour(
        self, tenant: Tenant, name: str | None, options: SourceOptions | None = None
    ) -> TourRecord:
        tours, _ = self.store.usage(tenant.name)
        if tours >= tenant.max_tours:
            raise QuotaExceeded(f"tenant {tenant.name!r} has {tours} tours, its quota; "
                                "delete some first")  # fmt: skip
        rec = self.store.create(name, tenant.name)
        if options is not None:
            self.store.set_options(rec.id, options)
        return rec

    def check_bytes(self, tenant: Tenant, incoming: int) -> None:
        """QuotaExceeded when ``incoming`` more bytes would pass the tenant's storage quota."""
        _, used = self.store.usage(tenant.name)
        if used + incoming > tenant.max_bytes:
            raise QuotaExceeded(f"tenant {tenant.name!r} stores {used} bytes; {incoming} more "
                                f"would pass its quota of {tenant.max_bytes}")  # fmt: skip

    def upload_lock(self, tour_id: str, part: int) -> asyncio.Lock:
        """One writer at a time per resumable upload (the event loop's thread only)."""
        return self._upload_locks.setdefault((tour_id, part), asyncio.Lock())

    def start(self, recover_folder: bool = True) -> None:
        """Log the mode, bring the data folder back in order after a crash (the serving process
        only: ``recover_folder=False`` for a tool beside a running server, whose temporary
        files are live) and catch up unfinished ingests."""
        if self.keys.single_user:
            log.warning("single-user mode: no keys file, every request is tenant 'local' "
                        "(serve --keys-file FILE for API keys)")  # fmt: skip
        else:
            log.info("%d tenants with API keys from %s", len(self.keys.tenants),
                     self.settings.keys_file)  # fmt: skip
        if recover_folder:
            report = recover(self.store, verify=self.settings.verify_parts_on_start)
            log.info("start-up check: %d parts checked, %d leftovers removed, %d tours "
                     "damaged", report.parts_checked, len(report.removed),
                     len(report.damaged))  # fmt: skip
        self.answers.start()  # here, at normal priority: not from a niced ingest worker
        self.memories.start()

    def _prepare_answers(self, tour_id: str) -> None:
        """A tour's ingest caught up: its memory's answers prepared in the next quiet spell
        (the memory published last by then)."""

        def latest() -> SceneMemory | None:
            snap = self.memories.cache.get(tour_id)
            return None if snap is None or not snap.frames else snap.state

        self.answers.warm(tour_id, latest)

    def close(self) -> None:
        self.answers.close()
        self.memories.close()
        self.store.close()

    # -- tours ----------------------------------------------------------------------------
    def tour_out(self, rec: TourRecord) -> TourOut:
        g = self.memories.geometry(rec.id)
        placement = None
        if g is not None:
            placement = MapPlacement(origin_m=(g.origin_x, g.origin_y), cell_m=g.cell_m,
                                     rows=g.rows, cols=g.cols)  # fmt: skip
        return TourOut(
            id=rec.id, name=rec.name, status=rec.status, frames=rec.frames,
            frames_in_memory=rec.frames_in_memory, parts=rec.parts, map=placement,
            model=self.engine.version,
            ingest=IngestProgress(
                parts_stored=rec.parts, parts_in_memory=rec.parts_in_memory,
                frames_stored=rec.frames, frames_in_memory=rec.frames_in_memory,
                running=self.memories.busy(rec.id),
            ),
            last_error=rec.damaged or rec.last_error, source=self._source_out(rec.id),
        )  # fmt: skip

    def _source_out(self, tour_id: str) -> SourceOut | None:
        r = self.store.roles(tour_id)
        if r is None:
            return None
        return SourceOut(color_topic=r.color, depth_topic=r.depth, calibration_topic=r.calibration,
                         pose_topics=[*r.poses, *r.static], camera_frame=r.camera_frame,
                         up=r.up.value, up_rotation=list(r.up_rotation))  # fmt: skip

    def get_tour(self, tour_id: str) -> TourOut:
        return self.tour_out(self.store.get(tour_id))

    def list_tours(self, offset: int, limit: int, tenant: Tenant) -> TourPage:
        recs, total = self.store.page(offset, limit, tenant.name)
        return TourPage(tours=[self.tour_out(r) for r in recs], total=total, offset=offset,
                        limit=limit)  # fmt: skip

    def delete_tour(self, tour_id: str) -> None:
        self.store.delete(tour_id)
        self.memories.forget(tour_id)

    def append_part(
        self, tour_id: str, part: int, tmp: Path, options: SourceOptions | None = None
    ) -> PartAck:
        """Validate the received file ``tmp`` and store it as part ``part`` (consumes tmp).

        ``options``: how to read the recording (query parameters); the tour's first part
        fixes them, later parts are read the same way (409 when they ask otherwise)."""
        crash_point("part:received")
        try:
            s = self.settings
            have = self.store.get(tour_id).frames
            tol = s.frame_tolerance_s
            source = self.store.read_source(tour_id, options)
            scan = scan_part(tmp, tolerance_s=tol, max_pose_gap_s=max(s.max_pose_gap_s, tol),
                             max_pixels=s.max_image_pixels,
                             max_frames=max(0, s.max_frames_per_tour - have),
                             source=source)  # fmt: skip
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        rec, created = self.store.add_part(tour_id, part, tmp, scan, options)
        if created:
            self.memories.schedule(tour_id)
        return PartAck(part=rec.part, frames=rec.frames, first_frame=rec.first_frame,
                       sha256=rec.sha256, created=created,
                       tour=self.get_tour(tour_id))  # fmt: skip

    def tour_file(self, tour_id: str) -> Path:
        """One MCAP file of the stored recording (a part itself when there is one)."""
        self.store.get(tour_id)  # 404 for an unknown tour
        parts = self.store.parts(tour_id)
        if not parts:
            raise MemoryEmpty(tour_id, 0)
        if len(parts) == 1:
            return self.store.part_path(tour_id, 1)
        d = self.store.tour_dir(tour_id)
        target = d / f"export-{len(parts):06d}.mcap"
        if not target.exists():
            tmp = temp_path(target)
            try:
                with open(tmp, "wb") as f:
                    merge_parts([self.store.part_path(tour_id, p.part) for p in parts], f)
                commit(tmp, target)
            finally:
                tmp.unlink(missing_ok=True)
            for old in d.glob("export-*.mcap"):
                if old != target:
                    with contextlib.suppress(FileNotFoundError):
                        old.unlink()
        return target

    def _ready_snapshot(self, tour_id: str):
        rec = self.store.get(tour_id)
        snap = self.memories.snapshot(tour_id)
        if snap.frames == 0:
            raise MemoryEmpty(tour_id, rec.frames)
        return snap

    def complete_snapshot(self, tour_id: str, timeout_s: float = 3600.0):
        """The memory of every stored frame, built now if it is missing or behind (offline
        tools; needs `start`)."""
        rec = self.store.get(tour_id)
        snap = self.memories.snapshot(tour_id)
        if snap.frames < rec.frames:
            self.memories.schedule(tour_id)
            self.memories.wait_idle(tour_id, timeout_s)
            snap = self.memories.snapshot(tour_id)
        return snap

    def map_png(self, tour_id: str, legend: bool = True, path: bool = False) -> bytes:
        """The predicted semantic map; ``path``: with the camera path (start green, end red)."""
        snap = self._ready_snapshot(tour_id)
        classes = self.engine.semantic_map(snap.state)
        cells = None
        if path:
            g = snap.state.geom
            xyz = self.store.camera_path(tour_id)[: snap.frames]
            cells = np.stack([(xyz[:, 1] - g.origin_y) / g.cell_m - 0.5,
                              (xyz[:, 0] - g.origin_x) / g.cell_m - 0.5], 1)  # fmt: skip
        return semantic_map_png(classes, snap.state.observed_map().cpu().numpy(), cells, legend)

    def frame_jpeg(self, tour_id: str, index: int) -> bytes:
        """The colour image of one stored frame."""
        rec = self.store.get(tour_id)
        if not 0 <= index < rec.frames:
            raise FrameOutOfRange([index], rec.frames, 1)
        return jpeg(self.store.read_frames_at(tour_id, [index])[index].rgb)

    def export(self, tour_id: str, out: BinaryIO, max_mask_frames: int = 200) -> None:
        """The recording plus the semantic map, observed cells, camera path and the answers to
        every question asked so far, as Foxglove topics (``service.export``); egocentric masks
        on at most ``max_mask_frames`` evenly spaced frames."""
        snap = self._ready_snapshot(tour_id)
        state, g = snap.state, snap.state.geom
        asked = self.store.questions(tour_id)
        probs = [self.answers.answer(state, q) for q in asked]
        answers = [AnswerProducts(q, p >= self.threshold)
                   for q, p in zip(asked, probs, strict=True)]  # fmt: skip
        ego_masks = [p >= self.ego_threshold for p in probs]
        every = max(1, math.ceil(snap.frames / max_mask_frames))
        if answers:
            for p in self.store.parts(tour_id):
                if p.first_frame >= snap.frames:
                    break
                for f in self.store.iter_part_frames(tour_id, p.part):
                    if f.index >= snap.frames:
                        break
                    if f.index % every:
                        continue
                    for a, e in zip(answers, ego_masks, strict=True):
                        m = self.engine.egocentric(e, f, g)
                        if m.any():
                            a.frames.append((f.stamp_ns, m))
        stamps = self.store.frame_stamps(tour_id, list(range(snap.frames)))
        products = TourProducts(
            geom=g, classes=self.engine.semantic_map(state),
            observed=state.observed_map().cpu().numpy(),
            path_stamps_ns=[stamps[i] for i in sorted(stamps)],
            path_xyz=self.store.camera_path(tour_id)[: snap.frames], answers=answers,
        )  # fmt: skip
        write_export([self.store.part_path(tour_id, p.part) for p in self.store.parts(tour_id)],
                     products, out)  # fmt: skip

    # -- questions ------------------------------------------------------------------------
    def ask(self, tour_id: str, req: AskRequest) -> AskResponse:
        """One question; at most ``max_pending_asks`` wait at a time (503 beyond)."""
        with self._asks_lock:
            if self._pending_asks >= self.settings.max_pending_asks:
                raise Busy(f"{self._pending_asks} questions are waiting")
            self._pending_asks += 1
        try:
            return self._ask(tour_id, req)
        finally:
            with self._asks_lock:
                self._pending_asks -= 1

    def _ask(self, tour_id: str, req: AskRequest) -> AskResponse:
        t0 = time.perf_counter()
        parsed = parse_question(req.question)  # QuestionError -> 422
        rec = self.store.get(tour_id)
        snap = self.memories.snapshot(tour_id)
        if snap.frames == 0:
            raise MemoryEmpty(tour_id, rec.frames)
        s = self.settings
        if req.frames is not None and (
            len(req.frames) > s.max_egocentric_frames
            or any(not 0 <= f < snap.frames for f in req.frames)
        ):
            raise FrameOutOfRange(req.frames, snap.frames, s.max_egocentric_frames)
        state, geom = snap.state, snap.state.geom
        probs = self.answers.answer(state, req.question)  # (rows, cols)
        mask = probs >= self.threshold
        self.store.record_question(tour_id, req.question)
        found = regions(mask, geom, s.min_instance_cells, s.max_instances)
        seen = [self.engine.seen_frames(state, r.cells) for r in found]
        stamps = self.store.frame_stamps(
            tour_id, sorted({f for pair in seen if pair for f in pair})
        )

        def ref(i: int | None) -> FrameRef | None:
            return None if i is None else FrameRef(index=i, stamp_ns=stamps.get(i))

        instances = [
            Instance(centroid_m=r.centroid_m, area_m2=r.area_m2,
                     first_seen=ref(p[0] if p else None), last_seen=ref(p[1] if p else None))
            for r, p in zip(found, seen, strict=True)
        ]  # fmt: skip
        ego = None
        if req.output is OutputSpace.EGOCENTRIC:
            wanted = (
                req.frames if req.frames is not None else self._default_frames(parsed.type, seen)
            )
            ego = self._egocentric(tour_id, probs >= self.ego_threshold, geom, wanted)
        return AskResponse(
            question=req.question,
            parsed=Parsed(type=parsed.type, category=parsed.category),
            frames_in_memory=snap.frames,
            topdown=TopdownMask(
                origin_m=(geom.origin_x, geom.origin_y), cell_m=geom.cell_m, rows=geom.rows,
                cols=geom.cols, png_base64=png_base64(mask), threshold=self.threshold,
            ),
            instances=instances,
            egocentric=ego,
            egocentric_threshold=None if ego is None else self.ego_threshold,
            model=self.engine.version,
            elapsed_ms=round((time.perf_counter() - t0) * 1000.0, 2),
        )  # fmt: skip

    def _default_frames(self, kind: QuestionType, seen: list[tuple[int, int] | None]) -> list[int]:
        """Where the answer was seen: first sightings for 'first', last for 'last', both for
        spatial questions; largest regions first, at most max_egocentric_frames."""
        out: list[int] = []
        for pair in seen:
            if pair is None:
                continue
            picks = {QuestionType.FIRST: [pair[0]], QuestionType.LAST: [pair[1]]}.get(kind, pair)
            out += [f for f in picks if f not in out]
        return out[: self.settings.max_egocentric_frames]

    def _egocentric(self, tour_id: str, mask: np.ndarray, geom, frames: list[int]) -> list:
        got = self.store.read_frames_at(tour_id, frames)
        out = []
        for i in frames:
            f = got[i]
            m = self.engine.egocentric(mask, f, geom)
            out.append(EgocentricMask(frame=FrameRef(index=i, stamp_ns=f.stamp_ns),
                                      width=f.intr.width, height=f.intr.height,
                                      png_base64=png_base64(m)))  # fmt: skip
        return out
