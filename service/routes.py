"""The HTTP routes: thin, each calling one `ServiceContext` operation (in a thread when it
blocks)."""

from __future__ import annotations

import dataclasses
import json
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.responses import FileResponse
from pydantic import ValidationError
from starlette.background import BackgroundTask
from starlette.concurrency import run_in_threadpool

from service import answers
from service._upload import MCAP_TYPES, media_type, receive_bytes, receive_to_file, require_mcap
from service.auth import Tenant
from service.context import ServiceContext
from service.errors import UnsupportedMediaType
from service.schemas import (
    AskRequest,
    AskResponse,
    ErrorBody,
    Health,
    PartAck,
    TourCreate,
    TourOut,
    TourPage,
    UploadStatus,
)
from service.tum_upload import ZIP_TYPES, import_zip
from service.uploads import receive_chunk, upload_state
from storage import temp_path
from storage.exceptions import InvalidTour
from storage.sources import SOURCE_PARAMETERS, SourceOptions
from storage.tours import TOUR_ID_PATTERN
from storage.tum import TumOptions, parse_camera

__all__ = ["open_router", "router"]


def authorize(request: Request) -> None:
    """Every tour route: the tenant of the bearer key (401), its rate (429), and a tour id in
    the path must be the tenant's (404 as for no tour)."""
    ctx: ServiceContext = request.app.state.ctx
    tenant = ctx.authenticate(request.headers.get("authorization"))
    request.state.tenant = tenant
    tour_id = request.path_params.get("tour_id")
    if tour_id is not None:
        ctx.own(tenant, tour_id)


open_router = APIRouter()  # no key needed: liveness
router = APIRouter(dependencies=[Depends(authorize)])


def get_ctx(request: Request) -> ServiceContext:
    return request.app.state.ctx


def _tenant(request: Request) -> Tenant:
    return request.state.tenant


def _tum_options(request: Request) -> TumOptions:
    """TUM import options from the query (camera, every, blur_threshold, max_dt, erode_px,
    up), the paper's preprocessing by default; 422 naming a bad one."""
    q = request.query_params
    try:
        return TumOptions(
            camera=parse_camera(q.get("camera", "fr1")), every=int(q.get("every", 10)),
            blur_threshold=float(q.get("blur_threshold", 100.0)),
            max_dt=float(q.get("max_dt", 0.02)), erode_px=int(q.get("erode_px", 20)),
            up=q.get("up", "z"),
        )  # fmt: skip
    except ValueError as e:
        raise InvalidTour(f"TUM import options: {e}") from None


def _source_options(request: Request) -> SourceOptions | None:
    """How to read an MCAP recording, from the query (``color_topic``, ``depth_topic``,
    ``calibration_topic``, ``pose_topic``, ``camera_frame``, ``up``); None when none is given;
    422 naming a bad value."""
    q = request.query_params
    if not any(k in q for k in SOURCE_PARAMETERS):
        return None
    return SourceOptions.from_query(q)


def _declared(request: Request, header: str = "content-length") -> int:
    """The size a request announces (0 when it does not), for the storage quota."""
    raw = request.headers.get(header) or "0"
    return int(raw) if raw.isdigit() else 0


Ctx = Annotated[ServiceContext, Depends(get_ctx)]
TourId = Annotated[str, Path(pattern=TOUR_ID_PATTERN, description="16 hex digits",
                             examples=["3f9c0a1b2c3d4e5f"])]  # fmt: skip


_SOURCE_DOC = {
    "color_topic": "the colour image topic (when several fit; default: found by schema)",
    "depth_topic": "the depth image topic",
    "calibration_topic": "the camera calibration topic",
    "pose_topic": "the moving pose topic (tf_static topics are always added)",
    "camera_frame": "the camera's optical frame (default: the colour images' frame_id)",
    "up": "the world's up axis: z (default), y, -y, auto (cameras and floor plane)",
}
_SOURCE_PARAMS: list[dict[str, Any]] = [
    {"name": n, "in": "query", "required": False, "description": _SOURCE_DOC[n],
     "schema": {"type": "string", "enum": ["z", "y", "-y", "auto"]} if n == "up"
     else {"type": "string"}}
    for n in SOURCE_PARAMETERS
]  # fmt: skip


def _errors(*codes: int) -> dict[int | str, dict[str, Any]]:
    return {c: {"model": ErrorBody} for c in codes}


_MCAP_BODY: dict[str, Any] = {
    "content": {
        "application/octet-stream": {
            "schema": {"type": "string", "format": "binary"},
            "example": "(an MCAP tour file: emqa sim tour --seed 1 --out sample.mcap)",
        }
    },
    "required": True,
}
_CREATE_BODY = {
    "content": {
        "application/json": {
            "schema": TourCreate.model_json_schema(),
            "example": {"name": "kitchen walk"},
        },
        **_MCAP_BODY["content"],
    },
    "required": False,
}


@open_router.get("/health", response_model=Health, summary="liveness")
def health(ctx: Ctx, request: Request) -> Health:
    return Health(status="ok", version=request.app.version, model=ctx.engine.version,
                  device=ctx.device, gpu=None if ctx.gpu is None else str(ctx.gpu))  # fmt: skip


@router.post(
    "/tours", status_code=201, response_model=TourOut, summary="create a tour",
    description="A JSON body (or none) creates an empty tour; an MCAP body "
    "(application/octet-stream, streamed) creates the tour with it as part 1.",
    openapi_extra={"requestBody": _CREATE_BODY, "parameters": _SOURCE_PARAMS},
    responses=_errors(400, 403, 409, 413, 415, 422),
)  # fmt: skip
async def create_tour(ctx: Ctx, request: Request, response: Response) -> TourOut:
    s = ctx.settings
    kind = media_type(request)
    if kind in MCAP_TYPES:
        opts = _source_options(request)
        ctx.check_bytes(_tenant(request), _declared(request))
        rec = await run_in_threadpool(ctx.create_tour, _tenant(request), None)
        try:
            tmp = ctx.store.incoming_path(rec.id)
            await receive_to_file(request, tmp, s.max_part_bytes, s.body_idle_timeout_s)
            ack = await run_in_threadpool(ctx.append_part, rec.id, 1, tmp, opts)
        except BaseException:
            await run_in_threadpool(ctx.delete_tour, rec.id)  # nothing stored half
            raise
        out = ack.tour
    elif kind in ZIP_TYPES:  # a zipped TUM RGB-D sequence, imported to part 1
        tum_opts = _tum_options(request)
        ctx.check_bytes(_tenant(request), _declared(request))
        rec = await run_in_threadpool(ctx.create_tour, _tenant(request), None)
        try:
            tmp = ctx.store.incoming_path(rec.id)
            await receive_to_file(request, tmp, s.max_part_bytes, s.body_idle_timeout_s)
            part = ctx.store.incoming_path(rec.id)
            try:
                summary = await run_in_threadpool(import_zip, tmp, part, tum_opts,
                                                  4 * s.max_part_bytes)  # fmt: skip
            finally:
                tmp.unlink(missing_ok=True)
            ack = await run_in_threadpool(ctx.append_part, rec.id, 1, part)
        except BaseException:
            await run_in_threadpool(ctx.delete_tour, rec.id)  # nothing stored half
            raise
        out = ack.tour
        response.headers["X-Emqa-Import"] = json.dumps(dataclasses.asdict(summary))
    elif kind in ("application/json", ""):
        opts = _source_options(request)
        raw = await receive_bytes(request, s.max_json_bytes, s.body_idle_timeout_s)
        try:
            body = TourCreate.model_validate_json(raw) if raw.strip() else TourCreate()
        except ValidationError as e:
            from fastapi.exceptions import RequestValidationError

            raise RequestValidationError(e.errors(include_url=False)) from None
        out = ctx.tour_out(
            await run_in_threadpool(ctx.create_tour, _tenant(request), body.name, opts)
        )
    else:
        raise UnsupportedMediaType(kind, ("application/json", *MCAP_TYPES, *ZIP_TYPES))
    response.headers["Location"] = f"/tours/{out.id}"
    return out


@router.post(
    "/tours/{tour_id}/frames", response_model=PartAck, status_code=201,
    summary="append one MCAP part",
    description="Parts are numbered from 1. The part is durable when answered (201). Sending "
    "a stored part again with the same bytes changes nothing (200); a gap or other bytes "
    "under a stored number is refused (409).",
    openapi_extra={"requestBody": _MCAP_BODY, "parameters": _SOURCE_PARAMS},
    responses={200: {"model": PartAck, "description": "already stored"},
               **_errors(404, 408, 409, 413, 415, 422)},
)  # fmt: skip
async def append_part(
    ctx: Ctx, request: Request, response: Response, tour_id: TourId,
    part: Annotated[str, Query(pattern=r"^[1-9][0-9]{0,8}$", description="part number, from 1",
                               examples=["1"])],
) -> PartAck:  # fmt: skip
    require_mcap(request)
    opts = _source_options(request)
    n = int(part)
    s = ctx.settings
    await run_in_threadpool(ctx.store.check_next, tour_id, n)  # 404 / 409 before the body
    ctx.check_bytes(_tenant(request), _declared(request))
    tmp = ctx.store.incoming_path(tour_id)
    await receive_to_file(request, tmp, s.max_part_bytes, s.body_idle_timeout_s)
    ack = await run_in_threadpool(ctx.append_part, tour_id, n, tmp, opts)
    if not ack.created:
        response.status_code = 200
    return ack


@router.get("/tours", response_model=TourPage, summary="list tours (paged, oldest first)")
def list_tours(
    ctx: Ctx, request: Request, offset: Annotated[int, Query(ge=0, le=2**62)] = 0,
    limit: Annotated[int, Query(ge=1, le=1000)] = 50,
) -> TourPage:  # fmt: skip
    return ctx.list_tours(offset, min(limit, ctx.settings.max_page_size), _tenant(request))


@router.get("/tours/{tour_id}", response_model=TourOut, responses=_errors(404))
def get_tour(ctx: Ctx, tour_id: TourId) -> TourOut:
    return ctx.get_tour(tour_id)


@router.delete("/tours/{tour_id}", status_code=204, responses=_errors(404))
def delete_tour(ctx: Ctx, tour_id: TourId) -> Response:
    ctx.delete_tour(tour_id)
    return Response(status_code=204)


@router.post(
    "/tours/{tour_id}/ask", response_model=AskResponse, summary="ask a question",
    description="Free phrasing (docs/api.md, 'Questions'): where is X / show me X / is there "
    "an X (a mask), how many Xs (`count`), when did you (first|last) see X (`when`), where "
    "are X and Y (`objects`). 422 names an unknown object and the nearest categories, says "
    "the forms understood for a sentence that is not a question about a place, and refuses "
    "room questions (not supported yet) and categories the loaded model was not trained on.",
    responses=_errors(400, 404, 409, 422, 503),
)  # fmt: skip
def ask(ctx: Ctx, tour_id: TourId, body: AskRequest) -> AskResponse:
    return answers.ask(ctx, tour_id, body)


@router.get(
    "/tours/{tour_id}/map.png", summary="predicted top-down semantic map with a legend",
    response_class=Response, responses={200: {"content": {"image/png": {}}}, **_errors(404, 409)},
)  # fmt: skip
def map_png(
    ctx: Ctx, tour_id: TourId,
    legend: Annotated[bool, Query(description="the legend on the right")] = True,
    path: Annotated[bool, Query(description="the camera path (start green, end red)")] = False,
) -> Response:  # fmt: skip
    return Response(ctx.map_png(tour_id, legend, path), media_type="image/png")


@router.get(
    "/tours/{tour_id}/trajectory.png", summary="the camera path on the predicted map",
    description="For checking poses at a glance: a path through walls or off the observed "
    "floor means the poses or their convention are wrong.",
    response_class=Response, responses={200: {"content": {"image/png": {}}}, **_errors(404, 409)},
)  # fmt: skip
def trajectory_png(ctx: Ctx, tour_id: TourId) -> Response:
    return Response(ctx.map_png(tour_id, legend=False, path=True), media_type="image/png")


@router.get(
    "/tours/{tour_id}/frames/{index}.jpg", summary="the colour image of one stored frame",
    response_class=Response, responses={200: {"content": {"image/jpeg": {}}}, **_errors(404, 422)},
)  # fmt: skip
def frame_jpg(ctx: Ctx, tour_id: TourId, index: Annotated[int, Path(ge=0)]) -> Response:
    return Response(ctx.frame_jpeg(tour_id, index), media_type="image/jpeg")


@router.get(
    "/tours/{tour_id}/export.mcap", summary="the recording plus what emqa made of it",
    description="The stored recording with the predicted semantic map and observed cells "
    "(foxglove.Grid), the camera path (foxglove.PosesInFrame) and, for every question asked "
    "of the tour, its top-down answer (foxglove.Grid) and per-frame masks (foxglove.RawImage). "
    "Opens in Foxglove; docs/foxglove.md lists the topics.",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_errors(404, 409)},
)  # fmt: skip
def export_mcap(ctx: Ctx, tour_id: TourId) -> FileResponse:
    target = ctx.store.tour_dir(tour_id) / "export.mcap"
    tmp = temp_path(target)
    try:
        with open(tmp, "wb") as f:
            ctx.export(tour_id, f)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    return FileResponse(tmp, media_type="application/octet-stream",
                        filename=f"{tour_id}-emqa.mcap",
                        background=BackgroundTask(tmp.unlink, missing_ok=True))  # fmt: skip


Part = Annotated[int, Path(ge=1, le=999_999, description="part number, from 1")]


@router.get(
    "/tours/{tour_id}/uploads/{part}", response_model=UploadStatus,
    summary="where a resumable upload of a part stands", responses=_errors(404, 422),
)  # fmt: skip
def get_upload(ctx: Ctx, tour_id: TourId, part: Part) -> UploadStatus:
    ctx.store.get(tour_id)
    stored = ctx.store.stored_part(tour_id, part)
    if stored is not None:
        return UploadStatus(part=part, offset=stored.bytes, length=stored.bytes, complete=True)
    st = upload_state(ctx.store.tour_dir(tour_id), part)
    return UploadStatus(part=part, offset=st.offset, length=st.length, complete=False)


@router.patch(
    "/tours/{tour_id}/uploads/{part}", response_model=UploadStatus,
    summary="send the next byte range of a part (resumable upload)",
    description="Headers `Upload-Length` (the part's size, the same on every chunk) and "
    "`Upload-Offset` (where this chunk starts: what the server holds). Each chunk is durable "
    "when answered. The chunk that completes the part stores it as `POST /tours/{id}/frames` "
    "would (201, with `ack`); a bad file is refused then (422) and its upload removed. A wrong "
    "offset answers 409 with the server's offset in `detail` and in `Upload-Offset`.",
    openapi_extra={"requestBody": _MCAP_BODY, "parameters": [
        {"name": h, "in": "header", "required": True,
         "schema": {"type": "integer", "minimum": 1 if h == "Upload-Length" else 0}}
        for h in ("Upload-Length", "Upload-Offset")] + _SOURCE_PARAMS},
    responses={201: {"model": UploadStatus, "description": "the part is complete and stored"},
               **_errors(400, 404, 408, 409, 413, 415, 422)},
)  # fmt: skip
async def patch_upload(
    ctx: Ctx, request: Request, response: Response, tour_id: TourId, part: Part
) -> UploadStatus:
    kind = media_type(request)
    if kind not in (*MCAP_TYPES, "application/offset+octet-stream"):
        raise UnsupportedMediaType(kind, (*MCAP_TYPES, "application/offset+octet-stream"))
    opts = _source_options(request)
    await run_in_threadpool(ctx.store.check_next, tour_id, part)
    if request.headers.get("upload-offset") == "0":
        ctx.check_bytes(_tenant(request), _declared(request, "upload-length"))
    s = ctx.settings
    d = ctx.store.tour_dir(tour_id)
    async with ctx.upload_lock(tour_id, part):
        st = await receive_chunk(request, d, part, s.max_part_bytes, s.body_idle_timeout_s)
        response.headers["Upload-Offset"] = str(st.offset)
        if st.offset < (st.length or 0) or st.path is None:
            return UploadStatus(part=part, offset=st.offset, length=st.length, complete=False)
        ack = await run_in_threadpool(ctx.append_part, tour_id, part, st.path, opts)
    response.status_code = 201
    return UploadStatus(part=part, offset=st.offset, length=st.length, complete=True, ack=ack)


@router.get(
    "/tours/{tour_id}/tour.mcap", summary="the stored recording as one MCAP file",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}}, **_errors(404, 409)},
)  # fmt: skip
def tour_mcap(ctx: Ctx, tour_id: TourId) -> FileResponse:
    path = ctx.tour_file(tour_id)
    return FileResponse(path, media_type="application/octet-stream",
                        filename=f"{tour_id}.mcap")  # fmt: skip
