"""What the routes call: the store, the memories and the engine, and the operations on them.

Everything here is synchronous and may block (disk, models); routes run it in a thread.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path

import numpy as np

from models.pipeline import OutputSpace
from models.question import QuestionType, parse_question
from service.answers import AnswerBatcher, png_base64, regions
from service.engine import MemoryEngine
from service.errors import FrameOutOfRange, MemoryEmpty
from service.export import merge_parts
from service.ingest import MemoryManager
from service.render import semantic_map_png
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
    TopdownMask,
    TourOut,
    TourPage,
)
from service.settings import Settings
from storage._durable import commit, temp_path
from storage.tours import TourRecord, TourStore, scan_part

__all__ = ["ServiceContext"]

log = logging.getLogger(__name__)


class ServiceContext:
    """The service's state, built by `create_app` from the settings."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.store = TourStore(settings.data_dir)
        self.engine = MemoryEngine.from_settings(settings)
        self.memories = MemoryManager(
            self.store, self.engine, cache_bytes=settings.memory_cache_bytes,
            workers=settings.ingest_workers, batch_frames=settings.ingest_batch_frames,
        )  # fmt: skip
        self.batcher = AnswerBatcher(self.engine, settings.ask_batch_window_ms / 1000.0)

    def start(self) -> None:
        self.memories.start()

    def close(self) -> None:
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
            last_error=rec.last_error,
        )  # fmt: skip

    def get_tour(self, tour_id: str) -> TourOut:
        return self.tour_out(self.store.get(tour_id))

    def list_tours(self, offset: int, limit: int) -> TourPage:
        recs, total = self.store.page(offset, limit)
        return TourPage(tours=[self.tour_out(r) for r in recs], total=total, offset=offset,
                        limit=limit)  # fmt: skip

    def delete_tour(self, tour_id: str) -> None:
        self.store.delete(tour_id)
        self.memories.forget(tour_id)

    def append_part(self, tour_id: str, part: int, tmp: Path) -> PartAck:
        """Validate the received file ``tmp`` and store it as part ``part`` (consumes tmp)."""
        try:
            tol = self.settings.frame_tolerance_s
            scan = scan_part(tmp, tolerance_s=tol, max_pose_gap_s=2 * tol)
        except BaseException:
            tmp.unlink(missing_ok=True)
            raise
        rec, created = self.store.add_part(tour_id, part, tmp, scan)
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

    def map_png(self, tour_id: str) -> bytes:
        self.store.get(tour_id)
        snap = self.memories.snapshot(tour_id)
        if snap.frames == 0:
            raise MemoryEmpty(tour_id, self.store.get(tour_id).frames)
        classes = self.engine.semantic_map(snap.state)
        return semantic_map_png(classes, snap.state.observed_map().numpy())

    # -- questions ------------------------------------------------------------------------
    def ask(self, tour_id: str, req: AskRequest) -> AskResponse:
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
        probs = self.batcher.answer(state, req.question)  # (rows, cols)
        mask = probs >= s.answer_threshold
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
            ego = self._egocentric(tour_id, mask, geom, wanted)
        return AskResponse(
            question=req.question,
            parsed=Parsed(type=parsed.type, category=parsed.category),
            frames_in_memory=snap.frames,
            topdown=TopdownMask(
                origin_m=(geom.origin_x, geom.origin_y), cell_m=geom.cell_m, rows=geom.rows,
                cols=geom.cols, png_base64=png_base64(mask), threshold=s.answer_threshold,
            ),
            instances=instances,
            egocentric=ego,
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
