"""The service's settings: one object built in ``main()`` and passed to ``create_app``."""

from __future__ import annotations

from pathlib import Path

from pydantic import BaseModel, ConfigDict

__all__ = ["Settings"]


class Settings(BaseModel):
    model_config = ConfigDict(frozen=True, strict=True)

    data_dir: Path = Path("data")
