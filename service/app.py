"""The HTTP application. Only this package imports FastAPI; routes stay thin."""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from service.context import ServiceContext
from service.errors import install_error_handlers
from service.routes import open_router, router
from service.settings import Settings

__all__ = ["VERSION", "create_app"]

VERSION = "0.1.0"
STATIC_DIR = Path(__file__).with_name("static")


def create_app(settings: Settings) -> FastAPI:
    """The service for ``settings``: opens the store and loads the models (nothing is built at
    import time). Lifespan start catches up unfinished ingests; shutdown waits for them."""
    ctx = ServiceContext(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        ctx.start()
        try:
            yield
        finally:
            ctx.close()

    app = FastAPI(
        title="emqa", version=VERSION, lifespan=lifespan,
        description="Episodic Memory Question Answering over posed RGB-D tours: stream a tour "
        "in as MCAP, ask where you saw things.",
    )  # fmt: skip
    app.state.settings = settings
    app.state.ctx = ctx
    install_error_handlers(app)
    app.include_router(open_router)
    app.include_router(router)
    app.mount("/static", StaticFiles(directory=STATIC_DIR), name="static")

    @app.get("/", include_in_schema=False)
    def page() -> FileResponse:
        """The web page (plain HTML, CSS and JavaScript in service/static)."""
        return FileResponse(STATIC_DIR / "index.html", media_type="text/html")

    return app
