"""Answering: questions answered in arrival order on one inference thread (`AnswerQueue`),
masks become PNGs and connected regions (`instances`), top-down answers become egocentric
masks; `ask` reads free phrasing (`models.phrasing`) and adds the answer kinds: how many,
when, several objects, and the rooms (`models.rooms`): which room an object is in, what a
room holds, and where-questions narrowed to a room."""

from __future__ import annotations

import base64
import logging
import queue
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from models.instances import instance_times
from models.memory import SceneMemory
from models.phrasing import QuestionError, QuestionKind, QuestionType, parse_question
from models.rooms import RoomConfig, RoomMap, segment_rooms
from service.engine import MemoryEngine
from service.errors import Busy, MemoryEmpty
from service.schemas import (
    AskRequest,
    AskResponse,
    CellBox,
    CountAnswer,
    CountedInstance,
    FrameRef,
    FrameSpan,
    Instance,
    ObjectAnswer,
    Parsed,
    RoomAnswer,
    RoomOut,
    TopdownMask,
    WhenAnswer,
)
from storage.conventions import CATEGORIES, SEEN_FRACTION, MapGeometry, intervals

if TYPE_CHECKING:
    from service.context import ServiceContext

__all__ = [
    "MAX_OBJECTS",
    "AnswerQueue",
    "CategoryNotInModel",
    "Region",
    "ask",
    "png_base64",
    "regions",
    "room_map",
]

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


# -- the kinds of answers ---------------------------------------------------------------------
MAX_OBJECTS = 8  # objects in one question: each is one more answer of the model


class CategoryNotInModel(QuestionError):
    def __init__(self, category: str, known: tuple[str, ...]) -> None:
        super().__init__(
            f"the loaded model knows {len(known)} categories; {category!r} needs weights "
            f"trained on {len(CATEGORIES)}", reason="category_not_in_model",
        )  # fmt: skip
        self.detail |= {"category": category, "model_categories": list(known)}


def _mask(b64: str) -> np.ndarray:
    """(rows, cols) bool of a `png_base64` mask."""
    img = cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:  # our own PNG: cannot happen unless the encoder broke
        raise ValueError("cannot decode the answer's PNG mask")
    return np.asarray(img) > 0


def ask(ctx: ServiceContext, tour_id: str, req: AskRequest, tries: int = 3) -> AskResponse:
    """A question in free phrasing: parsed (422 for an unknown object, a sentence that is not
    a question about a place, or a category the loaded model was not trained on), each
    object's template answered by `ServiceContext.ask`, and for counting and "when" the
    answer's instances and sightings read off the memory the answer came from (asked again,
    up to ``tries`` times, while an ingest moves the memory on meanwhile; 503 beyond). A
    question naming a room keeps the answer's cells in the rooms of that type (`room_map`);
    room_of names the rooms of the answer, room_contents what the rooms of a type hold. A room
    type the map does not have is an empty answer with its ``reason``, not an error: the
    question is well formed, and the tour may not have seen that room yet."""
    t0 = time.perf_counter()
    parsed = parse_question(req.question)
    if parsed.kind is QuestionKind.ROOM_CONTENTS:
        return _room_contents(ctx, tour_id, req, parsed.type, str(parsed.room), t0)
    if len(parsed.categories) > MAX_OBJECTS:
        raise QuestionError(
            f"{req.question!r} asks about {len(parsed.categories)} objects; at most "
            f"{MAX_OBJECTS} in one question", reason="too_many_objects",
        )  # fmt: skip
    known = ctx.engine.pipeline.categories
    for cat in parsed.categories:
        if cat not in known:
            raise CategoryNotInModel(cat, known)
    templates = [parsed.template(c) for c in parsed.categories]
    assert parsed.category is not None  # only room questions name no object
    for _ in range(tries):
        subs = [ctx.ask(tour_id, req.model_copy(update={"question": t})) for t in templates]
        snap = ctx.memories.snapshot(tour_id)
        if all(a.frames_in_memory == snap.frames for a in subs):
            break
    else:
        raise Busy(f"the memory of tour {tour_id!r} changed while {tries} tries were answered")
    update: dict = {
        "question": req.question,
        "parsed": Parsed(type=parsed.type, category=parsed.category),
        "kind": parsed.kind, "categories": list(parsed.categories), "templates": templates,
    }  # fmt: skip
    if parsed.room is not None or parsed.kind is QuestionKind.ROOM_OF:
        rm = room_map(ctx, snap.state)
        if parsed.room is not None:
            keep = np.isin(rm.labels, [r.label for r in rm.of_type(parsed.room)])
            subs = [_restricted(ctx, tour_id, snap.state, a, keep) for a in subs]
            update["rooms"] = _rooms_answer(rm, parsed.room, rm.of_type(parsed.room))
        else:
            update["rooms"] = _room_of(rm, _mask(subs[0].topdown.png_base64))
    first = subs[0]
    if parsed.kind in (QuestionKind.COUNT, QuestionKind.WHEN):
        mask = _mask(first.topdown.png_base64)
        if parsed.kind is QuestionKind.COUNT:
            update["count"] = _count(ctx, tour_id, snap.state, mask,
                                     ctx.settings.min_instance_cells)  # fmt: skip
        else:
            update["when"] = _when(ctx, tour_id, snap.state, mask, parsed.type)
    if parsed.kind is QuestionKind.SEVERAL:
        update["objects"] = [
            ObjectAnswer(category=c, template=t, topdown=a.topdown, instances=a.instances,
                         egocentric=a.egocentric)
            for c, t, a in zip(parsed.categories, templates, subs, strict=True)
        ]  # fmt: skip
    update["elapsed_ms"] = round((time.perf_counter() - t0) * 1000.0, 2)
    return first.model_copy(update=update)


# -- rooms ------------------------------------------------------------------------------------
def room_map(ctx: ServiceContext, state: SceneMemory) -> RoomMap:
    """The rooms of a memory (`models.rooms.segment_rooms` on its observed cells, heights and
    decoded map), computed once per version of the memory and kept in its ``cache``."""
    key = (state.temporal.n_frames, state.geom)
    hit = state.cache.get("rooms")
    if hit is not None and hit[0] == key:
        return hit[1]
    t0 = time.perf_counter()
    classes = ctx.engine.semantic_map(state)
    observed = state.observed_map().cpu().numpy()
    height = state.height_map()[0, 0].float().cpu().numpy()  # (rows, cols) m above the floor
    rm = segment_rooms(observed, height, classes, state.geom, RoomConfig())
    state.cache["rooms"] = (key, rm)
    log.debug("rooms segmented in %.0f ms", 1000 * (time.perf_counter() - t0))
    return rm


def _box(geom: MapGeometry, mask: np.ndarray) -> tuple[CellBox, np.ndarray]:
    """The bounding box of a non-empty (rows, cols) mask and the mask cut to it."""
    rows, cols = np.nonzero(mask)
    r0, r1, c0, c1 = int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1
    x0, y0 = geom.origin_x + c0 * geom.cell_m, geom.origin_y + r0 * geom.cell_m
    box = CellBox(row0=r0, row1=r1, col0=c0, col1=c1, min_m=(round(x0, 4), round(y0, 4)),
                  max_m=(round(x0 + (c1 - c0) * geom.cell_m, 4),
                         round(y0 + (r1 - r0) * geom.cell_m, 4)))  # fmt: skip
    return box, mask[r0:r1, c0:c1]


def _room_out(rm: RoomMap, room, share: float | None = None) -> RoomOut:
    box, cut = _box(rm.geom, rm.mask(room))
    return RoomOut(name=room.name, type=room.type, area_m2=room.area_m2,
                   centroid_m=room.centroid_m, box=box, png_base64=png_base64(cut),
                   contents=list(room.contents), share=share)  # fmt: skip


def _rooms_answer(rm: RoomMap, room_type: str, rooms: list) -> RoomAnswer:
    reason = None if rooms else ("no_rooms" if not rm.rooms else "room_type_not_found")
    cats: dict[str, float] = {}
    for r in rooms:
        for c, a in r.contents.items():
            cats[c] = cats.get(c, 0.0) + a
    return RoomAnswer(room=room_type, rooms=[_room_out(rm, r) for r in rooms],
                      contents=sorted(cats, key=lambda c: -cats[c]), found_types=rm.types(),
                      reason=reason)  # fmt: skip


def _room_of(rm: RoomMap, mask: np.ndarray) -> RoomAnswer:
    """The rooms an object's answer mask lies in (`RoomMap.rooms_of`: cells in no room count
    for a room within 0.6 m of them)."""
    found = rm.rooms_of(mask)
    reason = None
    if not mask.any():
        reason = "object_not_found"
    elif not rm.rooms:
        reason = "no_rooms"
    elif not found:
        reason = "outside_rooms"
    return RoomAnswer(room=None, rooms=[_room_out(rm, r, s) for r, s in found],
                      contents=list(found[0][0].contents) if found else [],
                      found_types=rm.types(), reason=reason)  # fmt: skip


def _restricted(ctx: ServiceContext, tour_id: str, state: SceneMemory, a: AskResponse,
                keep: np.ndarray) -> AskResponse:  # fmt: skip
    """An answer with its top-down mask cut to ``keep`` (the rooms asked about), its
    instances the regions left; egocentric masks are drawn from the mask that is left."""
    mask = _mask(a.topdown.png_base64) & keep
    s, g = ctx.settings, state.geom
    found = regions(mask, g, s.min_instance_cells, s.max_instances)
    seen = [ctx.engine.seen_frames(state, r.cells) for r in found]
    refs = _refs(ctx, tour_id, [f for pair in seen if pair for f in pair])
    instances = [
        Instance(centroid_m=r.centroid_m, area_m2=r.area_m2,
                 first_seen=refs[p[0]] if p else None, last_seen=refs[p[1]] if p else None)
        for r, p in zip(found, seen, strict=True)
    ]  # fmt: skip
    ego = a.egocentric
    if ego is not None:
        frames = {e.frame.index for e in ego}
        got = ctx.store.read_frames_at(tour_id, sorted(frames))
        ego = [e.model_copy(update={"png_base64": png_base64(
            ctx.engine.egocentric(mask, got[e.frame.index], g))}) for e in ego]  # fmt: skip
    topdown = a.topdown.model_copy(update={"png_base64": png_base64(mask)})
    return a.model_copy(update={"topdown": topdown, "instances": instances, "egocentric": ego})


def _room_contents(ctx: ServiceContext, tour_id: str, req: AskRequest, qtype: QuestionType,
                   room_type: str, t0: float) -> AskResponse:  # fmt: skip
    """What is in the rooms of a type: their categories and masks (no model answer: the
    decoded map's categories inside the rooms)."""
    rec = ctx.store.get(tour_id)  # TourNotFound -> 404
    snap = ctx.memories.snapshot(tour_id)
    if snap.frames == 0:
        raise MemoryEmpty(tour_id, rec.frames)
    rm = room_map(ctx, snap.state)
    rooms = rm.of_type(room_type)
    g = snap.state.geom
    mask = np.isin(rm.labels, [r.label for r in rooms])
    return AskResponse(
        question=req.question, parsed=Parsed(type=qtype, category=None),
        frames_in_memory=snap.frames,
        topdown=TopdownMask(origin_m=(g.origin_x, g.origin_y), cell_m=g.cell_m, rows=g.rows,
                            cols=g.cols, png_base64=png_base64(mask), threshold=ctx.threshold),
        instances=[], egocentric=None, model=ctx.engine.version,
        elapsed_ms=round((time.perf_counter() - t0) * 1000.0, 2),
        kind=QuestionKind.ROOM_CONTENTS, rooms=_rooms_answer(rm, room_type, rooms),
    )  # fmt: skip


def _refs(ctx: ServiceContext, tour_id: str, frames: list[int]) -> dict[int, FrameRef]:
    stamps = ctx.store.frame_stamps(tour_id, sorted(set(frames)))
    return {i: FrameRef(index=i, stamp_ns=stamps.get(i)) for i in frames}


def _count(
    ctx: ServiceContext, tour_id: str, state: SceneMemory, mask: np.ndarray, min_cells: int
) -> CountAnswer:
    """The answer mask's instances (`models.instances.instance_times`: connected regions,
    gaps of a cell bridged) of at least ``min_cells`` cells (the service's
    ``min_instance_cells``, the floor of the answer's `instances` too), largest first."""
    g, t = state.geom, state.temporal
    bits = t.bits.reshape(g.rows, g.cols, -1)  # (rows, cols, n_bins / 8)
    labels, sizes, first, last = instance_times(mask, bits, t.shift, t.n_frames)
    keep = sorted((i for i in range(len(sizes)) if sizes[i] >= min_cells),
                  key=lambda i: -int(sizes[i]))  # fmt: skip
    n = max(t.n_frames - 1, 0)
    refs = _refs(ctx, tour_id, [min(int(first[i]), n) for i in keep]
                 + [min(int(last[i]), n) for i in keep])  # fmt: skip
    out = []
    for i in keep:
        rows, cols = np.nonzero(labels == i + 1)
        r0, r1, c0, c1 = int(rows.min()), int(rows.max()) + 1, int(cols.min()), int(cols.max()) + 1
        x, y = g.cell_centre(rows, cols)
        x0, y0 = g.origin_x + c0 * g.cell_m, g.origin_y + r0 * g.cell_m
        box = CellBox(row0=r0, row1=r1, col0=c0, col1=c1, min_m=(round(x0, 4), round(y0, 4)),
                      max_m=(round(x0 + (c1 - c0) * g.cell_m, 4),
                             round(y0 + (r1 - r0) * g.cell_m, 4)))  # fmt: skip
        out.append(CountedInstance(
            centroid_m=(round(float(x.mean()), 4), round(float(y.mean()), 4)),
            area_m2=round(int(sizes[i]) * g.cell_m**2, 6), box=box,
            png_base64=png_base64(labels[r0:r1, c0:c1] == i + 1),
            first_seen=refs[min(int(first[i]), n)], last_seen=refs[min(int(last[i]), n)],
        ))  # fmt: skip
    return CountAnswer(count=len(out), min_area_m2=round(min_cells * g.cell_m**2, 6),
                       instances=out)  # fmt: skip


def _when(
    ctx: ServiceContext, tour_id: str, state: SceneMemory, mask: np.ndarray, kind: QuestionType
) -> WhenAnswer:
    """When the answer's cells were observed, from the memory's per-cell time bins
    (`models.temporal`): the bins in which more than `SEEN_FRACTION` of them were (any of
    them, where no bin reaches that), as runs of frames."""
    t = state.temporal
    w = 1 << t.shift
    cells = np.flatnonzero(mask.reshape(-1))
    used = -(-t.n_frames // w)
    seen = np.zeros(0, np.int64)
    if cells.size and used:
        on = np.unpackbits(t.bits[cells].numpy(), axis=1, bitorder="little")[:, :used]  # (N, used)
        counts = on.sum(0)
        hit = counts > SEEN_FRACTION * cells.size
        seen = np.flatnonzero(hit if hit.any() else counts > 0)
    if seen.size == 0:
        return WhenAnswer(answer=None, first_seen=None, last_seen=None, spans=[], frame_step=w,
                          source="memory")  # fmt: skip
    n = t.n_frames - 1
    runs = [(a * w, min(b * w + w - 1, n)) for a, b in intervals(seen)]
    refs = _refs(ctx, tour_id, [f for run in runs for f in run])
    spans = [FrameSpan(first=refs[a], last=refs[b]) for a, b in runs]
    first, last = spans[0].first, spans[-1].last
    return WhenAnswer(answer=first if kind is QuestionType.FIRST else last, first_seen=first,
                      last_seen=last, spans=spans, frame_step=w, source="memory")  # fmt: skip
