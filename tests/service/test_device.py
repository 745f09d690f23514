"""The service on a device: the setting checked, /health saying where the models run, and a
tour's memory built there and published as a CPU copy."""

from __future__ import annotations

import pytest
import torch
from fastapi.testclient import TestClient
from pydantic import ValidationError

from models.device import DeviceUnavailable
from models.memory import SceneMemory
from service.app import create_app
from tests.service._helpers import create_with_parts, make_settings, wait_ready


def test_a_garbage_device_setting_is_refused_with_the_forms(tmp_path) -> None:
    """test that Settings refuses a device that is none of the accepted forms, naming them."""
    with pytest.raises(ValidationError, match="expected auto, cpu, cuda or cuda:N"):
        make_settings(tmp_path / "data", device="gpu")


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_the_service_on_cuda_without_cuda_refuses_to_start(tmp_path) -> None:
    """test that an app asked to run on CUDA where there is none raises DeviceUnavailable
    (no silent CPU), before it touches the data folder."""
    with pytest.raises(DeviceUnavailable, match="--device cuda: "):
        create_app(make_settings(tmp_path / "data", device="cuda"))
    assert not (tmp_path / "data").exists()


def test_health_names_the_device_and_the_published_memory_is_on_the_cpu(
    tmp_path, tour, device: torch.device
) -> None:
    """test that /health says the device the models run on (``--device`` of the tests), and
    that a tour ingested there is published and saved as a CPU memory that answers."""
    settings = make_settings(tmp_path / "data", device=str(device))
    with TestClient(create_app(settings)) as c:
        h = c.get("/health").json()
        assert h["device"] == ("cpu" if device.type == "cpu" else f"cuda:{device.index or 0}")
        assert (h["gpu"] is None) == (device.type == "cpu")
        tid = create_with_parts(c, tour.parts[:1])
        assert wait_ready(c, tid)["frames_in_memory"] == 16
        ctx = c.app.state.ctx
        snap = ctx.memories.snapshot(tid)
        assert snap.state.features.device.type == "cpu"
        assert ctx.engine.pipeline.device.type == device.type
        r = c.post(f"/tours/{tid}/ask", json={"question": "where did you see the bed?"})
        assert r.status_code == 200, r.text
        saved = next((tmp_path / "data" / "tours" / tid).glob("memory-*.safetensors"))
        assert torch.equal(SceneMemory.load(saved).features, snap.state.features)
