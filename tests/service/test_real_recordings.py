"""A real recording through the service: the TUM fr3_cabinet keyframes imported with up=auto,
ingested over HTTP with the shipped weights and asked where the cabinet was; the same frames
without the floor's depth refused by name over HTTP and by the CLI."""

from __future__ import annotations

import base64
import dataclasses
import io
import math
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.settings import Settings
from storage.tourfile import TourFrame, TourWriter, read_frames
from storage.tum import TumOptions, import_tum, parse_camera
from tests.service._helpers import MCAP, wait_ready
from tests.storage.test_tum import write_tum

REAL = Path(__file__).resolve().parents[3] / "shared" / "real"
CABINET = REAL / "fr3_cabinet"
pytestmark = pytest.mark.skipif(
    not CABINET.is_dir(), reason=f"the real TUM sequence fr3_cabinet is not at {CABINET}"
)
OPTS = dict(camera="fr3", every="1", up="auto")


def _options(**kw: str) -> TumOptions:
    o = {**OPTS, **kw}
    return TumOptions(camera=parse_camera(o["camera"]), every=int(o["every"]), up=o["up"])


@pytest.fixture(scope="module")
def imported(tmp_path_factory) -> tuple[Path, dict]:
    """fr3_cabinet imported with up=auto, and the importer's summary."""
    out = tmp_path_factory.mktemp("real") / "cabinet.mcap"
    s = import_tum(CABINET, out, _options())
    return out, {"kept": s.kept, "up_axis": s.up_axis, "up_evidence": s.up_evidence,
                 "floor_z": s.floor_z_m}  # fmt: skip


def _without_floor(frame: TourFrame, floor_z: float) -> TourFrame:
    """The frame with no depth where it sees the floor (as a black or shiny floor, which
    returns no light to a structured-light sensor): nothing within 0.3 m of it."""
    i, d = frame.intr, frame.depth_m.copy()
    v, u = np.mgrid[0 : d.shape[0], 0 : d.shape[1]]
    rays = np.stack([(u - i.cx) / i.fx, (v - i.cy) / i.fy, np.ones(u.shape)], -1)  # (H, W, 3)
    ray_z = rays @ frame.c2w[2, :3]  # (H, W) world z per metre of depth
    d[frame.c2w[2, 3] + ray_z * d < floor_z + 0.3] = 0.0  # world z of each pixel's point
    return dataclasses.replace(frame, depth_m=d)


@pytest.fixture(scope="module")
def floorless(imported, tmp_path_factory) -> tuple[Path, Path]:
    """The imported cabinet with its floor's depth removed: as our tour file, and as a TUM
    folder."""
    path, summary = imported
    floor_z = summary["floor_z"]
    out = tmp_path_factory.mktemp("floorless")
    frames = [_without_floor(f, floor_z) for f in read_frames(path)]
    with TourWriter(out / "tour.mcap") as w:
        for f in frames:
            w.write_frame(f)
    write_tum(frames, out / "seq")
    return out / "tour.mcap", out / "seq"


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Settings:
    """The shipped weights at their calibrated thresholds, storage in a temporary folder."""
    return Settings(data_dir=tmp_path_factory.mktemp("real-data") / "data")


@pytest.mark.slow
def test_the_real_cabinet_is_imported_asked_and_answered(imported, trained) -> None:
    """test that fr3_cabinet imported with up=auto (its floor within 5° of the motion capture's
    +z) ingests over HTTP with every frame in memory, keeps its up under up=auto again, and
    answers "where did you see the drawers?" with a mask of the map's shape."""
    path, summary = imported
    assert summary["kept"] == 58
    up = np.asarray(summary["up_axis"])
    assert math.degrees(math.acos(up[2])) < 5.0, summary["up_evidence"]
    with TestClient(create_app(trained)) as client:
        r = client.post("/tours", params={"up": "auto"}, content=path.read_bytes(), headers=MCAP)
        assert r.status_code == 201, r.text
        tour_id = r.json()["id"]
        body = wait_ready(client, tour_id, timeout_s=120.0)
        assert body["status"] == "ready", body
        assert body["frames_in_memory"] == body["frames"] == 58
        rot = np.asarray(body["source"]["up_rotation"]).reshape(3, 3)
        assert rot[2, 2] > math.cos(math.radians(2.0))  # already z-up: found again, unturned
        r = client.post(
            f"/tours/{tour_id}/ask", json={"question": "where did you see the drawers?"}
        )
        assert r.status_code == 200, r.text
        answer = r.json()
    assert answer["parsed"]["category"] == "drawers"
    assert answer["frames_in_memory"] == 58
    td, grid = answer["topdown"], body["map"]
    assert (td["rows"], td["cols"], td["cell_m"]) == (grid["rows"], grid["cols"], grid["cell_m"])
    assert td["origin_m"] == pytest.approx(grid["origin_m"])
    mask = cv2.imdecode(np.frombuffer(base64.b64decode(td["png_base64"]), np.uint8), -1)
    assert mask.shape == (grid["rows"], grid["cols"])
    assert set(np.unique(mask)) <= {0, 255}
    frames = list(read_frames(path))
    for ego in answer["egocentric"] or []:
        assert 0 <= ego["frame"]["index"] < len(frames)
        assert (ego["width"], ego["height"]) == (640, 480)


def test_a_real_recording_without_a_floor_is_refused_over_http(floorless, tmp_path) -> None:
    """test that the cabinet's frames without the floor's depth answer 422 naming the
    candidates, sent as our tour file with up=auto and as a zipped TUM folder with up=auto."""
    cropped, folder = floorless
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, f"seq/{p.relative_to(folder)}")
    settings = Settings(data_dir=tmp_path / "data", weights_dir=tmp_path / "no-weights",
                        allow_untrained=True)  # fmt: skip
    with TestClient(create_app(settings)) as client:
        r = client.post("/tours", params={"up": "auto"}, content=cropped.read_bytes(),
                        headers=MCAP)  # fmt: skip
        assert r.status_code == 422, r.text
        assert "up=auto: no floor found" in r.json()["message"]
        assert "candidates: cameras" in r.json()["message"]
        r = client.post("/tours", params=OPTS, content=buf.getvalue(),
                        headers={"content-type": "application/zip"})  # fmt: skip
        assert r.status_code == 422, r.text
        assert "up=auto: no floor found" in r.json()["message"]
        assert client.get("/tours").json()["total"] == 0


def test_the_cli_exits_2_on_a_real_recording_without_a_floor(floorless, tmp_path, capsys):
    """test that `emqa import tum|mcap ... --up auto` exit 2 with the reason, writing nothing."""
    from service.cli import main

    out = tmp_path / "x.mcap"
    argv = ["import", "tum", str(floorless[1]), "--camera", "fr3", "--every", "1", "--up", "auto",
            "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    assert "up=auto: no floor found" in capsys.readouterr().err
    assert main(["import", "mcap", str(floorless[0]), "--up", "auto", "--out", str(out)]) == 2
    assert "up=auto: no floor found" in capsys.readouterr().err
    assert not out.exists()
