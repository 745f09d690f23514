"""Recordings as they come, through the HTTP API: a ROS 2 bag of the test tour gives the same
map and answers as our own file; reading options are kept for later parts and restarts."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.cli import main
from storage.tourfile import read_frames
from tests.service._helpers import MCAP, create_with_parts, wait_ready
from tests.storage._recordings import OPTICAL, write_ros2

QUESTIONS = ["where did you see the chair", "where did you last see the table"]


@pytest.fixture(scope="module")
def ros_parts(tour, tmp_path_factory):
    """The test tour's frames as ROS 2 bags, cut where its own parts are cut (the static
    transforms in the first part only)."""
    d = tmp_path_factory.mktemp("ros")
    out = {}
    for pose in ("pose_stamped", "tf"):
        paths = []
        for k, part in enumerate(tour.parts):
            frames = list(read_frames(part))
            static = k == 0  # /tf_static only in the first part, as rosbag2 records it
            paths.append(write_ros2(frames, d / f"{pose}-{k + 1}.mcap", pose=pose, static=static))
        out[pose] = paths
    return out


def _answers(client, tour_id: str) -> list:
    out = []
    for q in QUESTIONS:
        r = client.post(f"/tours/{tour_id}/ask", json={"question": q})
        assert r.status_code == 200, r.text
        out.append(r.json()["topdown"])
    return out


def test_a_ros2_recording_gives_the_same_map_and_answers(client, tour, ros_parts) -> None:
    """test that the same frames as a ROS 2 bag (found by schema) give our file's memory."""
    ours = create_with_parts(client, tour.parts)
    theirs = create_with_parts(client, ros_parts["pose_stamped"])
    for tour_id in (ours, theirs):
        assert wait_ready(client, tour_id)["status"] == "ready"
    a, b = (client.get(f"/tours/{t}").json() for t in (ours, theirs))
    assert (a["frames"], a["map"]) == (b["frames"], b["map"])
    assert (
        client.get(f"/tours/{ours}/map.png").content
        == client.get(f"/tours/{theirs}/map.png").content
    )
    assert _answers(client, ours) == _answers(client, theirs)


def test_reading_options_are_kept_for_later_parts_and_restarts(settings, ros_parts) -> None:
    """test that the first part's options (and static transforms) read the later parts, other
    options are refused (409), and a restarted server reads the stored parts the same way."""
    parts = ros_parts["tf"]
    with TestClient(create_app(settings)) as client:
        query = f"camera_frame={OPTICAL}&pose_topic=/tf"
        r = client.post(f"/tours?{query}", content=parts[0].read_bytes(), headers=MCAP)
        assert r.status_code == 201, r.text
        tour_id = r.json()["id"]
        src = r.json()["source"]
        assert (src["color_topic"], src["pose_topics"], src["camera_frame"], src["up"]) == (
            "/camera/color/image_raw",
            ["/tf", "/tf_static"],
            OPTICAL,
            "z",
        )
        r = client.post(f"/tours/{tour_id}/frames?part=2", content=parts[1].read_bytes(),
                        headers=MCAP)  # fmt: skip
        assert r.status_code == 201, r.text
        r = client.post(f"/tours/{tour_id}/frames?part=3&up=y", content=parts[2].read_bytes(),
                        headers=MCAP)  # fmt: skip
        assert r.status_code == 409, r.text
        assert r.json()["error"] == "SourceConflict" and "up=y" in r.json()["message"]
        body = parts[2].read_bytes()
        headers = {"content-type": "application/offset+octet-stream", "Upload-Offset": "0",
                   "Upload-Length": str(len(body))}  # fmt: skip
        r = client.patch(f"/tours/{tour_id}/uploads/3?camera_frame=camera_link", content=body,
                         headers=headers)  # fmt: skip
        assert r.status_code == 409 and "camera_frame=camera_link" in r.json()["message"], r.text
        assert wait_ready(client, tour_id)["status"] == "ready"
        jpg = client.get(f"/tours/{tour_id}/frames/20.jpg").content
        path = client.get(f"/tours/{tour_id}/trajectory.png").content
    with TestClient(create_app(settings)) as client:
        assert client.get(f"/tours/{tour_id}").json()["frames"] == 32
        assert client.get(f"/tours/{tour_id}/frames/20.jpg").content == jpg
        assert client.get(f"/tours/{tour_id}/trajectory.png").content == path
        r = client.post(f"/tours/{tour_id}/frames?part=3", content=parts[2].read_bytes(),
                        headers=MCAP)  # fmt: skip
        assert r.status_code == 201, r.text


def test_a_recording_that_does_not_fit_is_refused_naming_what_is_missing(
    client, tour, tmp_path
) -> None:
    """test that a bag whose tf chain does not reach the camera answers 422 naming it, and a
    bad option value answers 422 too; nothing is stored."""
    frames = list(read_frames(tour.parts[0]))
    bad = write_ros2(frames, tmp_path / "bad.mcap", static=False)
    r = client.post("/tours", content=bad.read_bytes(), headers=MCAP)
    assert r.status_code == 422, r.text
    msg = r.json()["message"]
    assert f"no pose for camera frame {OPTICAL!r}; /tf has: base_link, map, odom" in msg
    r = client.post("/tours?up=sideways", content=bad.read_bytes(), headers=MCAP)
    assert r.status_code == 422 and "up='sideways'" in r.json()["message"]
    assert client.get("/tours").json()["total"] == 0


def test_emqa_import_mcap_writes_our_tour_of_a_ros2_bag(tour, ros_parts, tmp_path, capsys) -> None:
    """test that `emqa import mcap` turns a bag into our format with the same frames, and
    refuses a bag that does not fit (exit 1, the reason on stderr)."""
    out = tmp_path / "ours.mcap"
    assert main(["import", "mcap", str(ros_parts["tf"][0]), "--out", str(out)]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["poses"] == ["/tf", "/tf_static"] and report["camera_frame"] == OPTICAL
    for a, b in zip(read_frames(tour.parts[0]), read_frames(out), strict=True):
        assert np.array_equal(a.rgb, b.rgb) and np.array_equal(a.depth_m, b.depth_m)
        np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-6)
    bad = write_ros2(list(read_frames(tour.parts[0])), tmp_path / "bad.mcap", calibration=False)
    assert main(["import", "mcap", str(bad), "--out", str(tmp_path / "no.mcap")]) == 1
    assert "no calibration topic" in capsys.readouterr().err
    assert not (tmp_path / "no.mcap").exists()
