"""Fixtures for the service tests: tiny tours (160x120, 48 frames in 3 parts) rendered once per
session, settings with storage in ``tmp_path`` and tiny untrained models."""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from tests.service._helpers import make_settings
from tests.service._tours import make_parts


@dataclass(frozen=True)
class Tour:
    whole: Path
    parts: list[Path]


@pytest.fixture(scope="session")
def tour(tmp_path_factory: pytest.TempPathFactory) -> Tour:
    whole, parts = make_parts(tmp_path_factory.mktemp("tour"), frames=48, parts=3)
    return Tour(whole, parts)


@pytest.fixture
def settings(tmp_path: Path) -> Settings:
    return make_settings(tmp_path / "data")


@pytest.fixture
def client(settings: Settings) -> Iterator[TestClient]:
    with TestClient(create_app(settings)) as c:
        yield c
