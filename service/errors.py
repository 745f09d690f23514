"""The service's exceptions and the one handler that turns every error into JSON.

Storage and model errors map to 404/409/413/422 by class; request-validation errors to 422
with pydantic's details; anything unforeseen to a JSON 500 (logged).
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect
from starlette.routing import Match, Route

from models.question import QuestionError
from storage.exceptions import (
    InvalidTour,
    PartConflict,
    PartOutOfOrder,
    PartTooLarge,
    SourceConflict,
    TourNotFound,
)

__all__ = [
    "BadHeader",
    "BodyTimeout",
    "Busy",
    "FrameOutOfRange",
    "MemoryEmpty",
    "QuotaExceeded",
    "RateLimited",
    "ServiceError",
    "Unauthorized",
    "UnsupportedMediaType",
    "UploadConflict",
    "install_error_handlers",
]

log = logging.getLogger(__name__)


class ServiceError(Exception):
    """Base of the errors the service itself raises."""


class MemoryEmpty(ServiceError):
    def __init__(self, tour_id: str, frames_stored: int) -> None:
        state = "its parts are being ingested" if frames_stored else "send frames first"
        super().__init__(
            f"tour {tour_id!r} has no frames in memory yet ({frames_stored} stored; {state})"
        )


class FrameOutOfRange(ServiceError):
    def __init__(self, frames: list[int], n_frames: int, limit: int) -> None:
        if n_frames == 0:
            super().__init__(f"frames {frames} asked, but the tour has no frames yet")
            return
        super().__init__(
            f"frames {frames} not all in 0..{n_frames - 1} (the frames in memory), "
            f"or more than {limit} asked"
        )


class UnsupportedMediaType(ServiceError):
    def __init__(self, got: str, allowed: tuple[str, ...]) -> None:
        super().__init__(f"Content-Type {got!r} not accepted here; send one of {list(allowed)}")


class UploadConflict(ServiceError):
    """A chunk that does not continue a resumable upload; ``offset`` is where to go on."""

    def __init__(self, message: str, offset: int) -> None:
        super().__init__(message)
        self.offset = offset
        self.detail = {"offset": offset} if offset >= 0 else None
        self.headers = {"Upload-Offset": str(offset)} if offset >= 0 else {}


class Unauthorized(ServiceError):
    def __init__(self, why: str) -> None:
        super().__init__(f"unauthorized: {why}")
        self.headers = {"WWW-Authenticate": "Bearer"}


class RateLimited(ServiceError):
    def __init__(self, tenant: str, wait_s: float) -> None:
        super().__init__(f"too many requests for tenant {tenant!r}; retry in {wait_s:.2f} s")
        self.headers = {"Retry-After": str(max(1, round(wait_s + 0.5)))}


class Busy(ServiceError):
    def __init__(self, what: str, retry_s: int = 1) -> None:
        super().__init__(f"the server is busy: {what}; retry in {retry_s} s")
        self.headers = {"Retry-After": str(retry_s)}


class QuotaExceeded(ServiceError):
    pass


class BadHeader(ServiceError):
    def __init__(self, name: str, got: str | None, want: str) -> None:
        super().__init__(f"header {name} must be {want}, got {got!r}")


class BodyTimeout(ServiceError):
    def __init__(self, idle_s: float, received: int) -> None:
        super().__init__(f"no body data for {idle_s:g} s after {received} bytes; gave up")


_STATUS: tuple[tuple[type[Exception], int], ...] = (
    (TourNotFound, 404),
    (PartOutOfOrder, 409),
    (PartConflict, 409),
    (SourceConflict, 409),
    (UploadConflict, 409),
    (MemoryEmpty, 409),
    (PartTooLarge, 413),
    (UnsupportedMediaType, 415),
    (BodyTimeout, 408),
    (InvalidTour, 422),
    (QuestionError, 422),
    (FrameOutOfRange, 422),
    (ClientDisconnect, 400),
    (BadHeader, 400),
    (Unauthorized, 401),
    (QuotaExceeded, 403),
    (RateLimited, 429),
    (Busy, 503),
)


def _body(
    name: str, message: str, status: int, detail: object = None,
    headers: dict[str, str] | None = None,
) -> JSONResponse:  # fmt: skip
    return JSONResponse({"error": name, "message": message, "detail": detail}, status_code=status,
                        headers=headers)  # fmt: skip


def install_error_handlers(app: FastAPI) -> None:
    async def known(request: Request, exc: Exception) -> JSONResponse:
        status = next(s for cls, s in _STATUS if isinstance(exc, cls))
        return _body(type(exc).__name__, str(exc), status, getattr(exc, "detail", None),
                     getattr(exc, "headers", None))  # fmt: skip

    async def validation(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        errors = exc.errors()
        parts = [
            f"{'.'.join(str(x) for x in e.get('loc', ()))}: {e.get('msg', '')}" for e in errors
        ]
        detail = [{k: v for k, v in e.items() if k in ("loc", "msg", "type")} for e in errors]
        return _body("RequestValidationError", "; ".join(parts) or "invalid request", 422,
                     detail)  # fmt: skip

    async def http(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, StarletteHTTPException)
        message = str(exc.detail)
        headers = dict(exc.headers or {})
        if exc.status_code == 404 and message == "Not Found":
            message = f"no route {request.method} {request.url.path}"
        if exc.status_code == 405:  # every method of the path (Starlette names one route's)
            allowed = sorted({m for r in request.app.routes if isinstance(r, Route)
                              and r.matches(request.scope)[0] is not Match.NONE
                              for m in (r.methods or ())})  # fmt: skip
            headers["Allow"] = ", ".join(allowed)
            message = f"{request.method} is not allowed on {request.url.path}; use {allowed}"
        return _body("HTTPException", message, exc.status_code, headers=headers)

    async def unexpected(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _body(type(exc).__name__, f"internal error: {exc}", 500)

    for cls, _ in _STATUS:
        app.add_exception_handler(cls, known)
    app.add_exception_handler(RequestValidationError, validation)
    app.add_exception_handler(StarletteHTTPException, http)
    app.add_exception_handler(Exception, unexpected)
