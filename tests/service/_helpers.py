"""Helpers of the service tests."""

from __future__ import annotations

import time
from pathlib import Path

from service.settings import ModelPreset, Settings

MCAP = {"content-type": "application/octet-stream"}


def make_settings(data_dir: Path, **overrides: object) -> Settings:
    """Settings for tests: tiny untrained models (a threshold that keeps every observed cell,
    so masks are not empty), storage under ``data_dir``."""
    base: dict = dict(
        data_dir=data_dir, weights_dir=data_dir.parent / "no-weights",
        allow_untrained=True, random_init_preset=ModelPreset.TINY, answer_threshold=1e-4,
    )  # fmt: skip
    return Settings(**{**base, **overrides})


def wait_ready(client, tour_id: str, timeout_s: float = 60.0) -> dict:
    """Poll GET /tours/{id} until the memory holds every stored part."""
    deadline = time.monotonic() + timeout_s
    while True:
        body = client.get(f"/tours/{tour_id}").json()
        if body["status"] in ("ready", "failed", "empty") or time.monotonic() > deadline:
            return body
        time.sleep(0.05)


def create_with_parts(client, parts: list[Path]) -> str:
    """A new tour with the given parts appended in order; returns its id."""
    r = client.post("/tours", json={"name": "test"})
    assert r.status_code == 201, r.text
    tour_id = r.json()["id"]
    for k, p in enumerate(parts, start=1):
        r = client.post(f"/tours/{tour_id}/frames?part={k}", content=p.read_bytes(), headers=MCAP)
        assert r.status_code == 201, r.text
    return tour_id
