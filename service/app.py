"""The HTTP application. Only this package imports FastAPI; routes stay thin."""

from __future__ import annotations

from fastapi import FastAPI

from service.settings import Settings

__all__ = ["create_app"]

VERSION = "0.1.0"


def create_app(settings: Settings) -> FastAPI:
    """The service for ``settings``; nothing is built at import time."""
    app = FastAPI(title="emqa", version=VERSION,
                  description="Episodic Memory Question Answering over posed RGB-D tours.")
    app.state.settings = settings

    @app.get("/health", summary="liveness")
    def health() -> dict:
        return {"status": "ok", "version": VERSION}

    return app
