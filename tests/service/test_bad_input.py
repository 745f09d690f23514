"""Bad input through TestClient: a clear 4xx naming the problem, nothing stored half."""

from __future__ import annotations

import math

import pytest

from storage.topics import CALIBRATION_TOPIC, COLOR_TOPIC, DEPTH_TOPIC, POSE_TOPIC
from tests.service._helpers import MCAP, create_with_parts, make_settings, wait_ready
from tests.service._tours import rewrite


def _shift_pose(topic: str, msg: dict) -> dict:
    if topic == POSE_TOPIC:
        ts = msg["timestamp"]
        sec, nsec = divmod(ts["sec"] * 1_000_000_000 + ts["nsec"] + 30_000_000, 1_000_000_000)
        msg["timestamp"] = {"sec": sec, "nsec": nsec}
    return msg


def _edit(topic_want: str, change):
    def edit(topic: str, msg: dict) -> dict:
        if topic == topic_want:
            change(msg)
        return msg

    return edit


BROKEN = {
    "no colour": (dict(drop_topics=(COLOR_TOPIC,)), COLOR_TOPIC),
    "no depth": (dict(drop_topics=(DEPTH_TOPIC,)), DEPTH_TOPIC),
    "no calibration": (dict(drop_topics=(CALIBRATION_TOPIC,)), CALIBRATION_TOPIC),
    "no pose": (dict(drop_topics=(POSE_TOPIC,)), POSE_TOPIC),
    "pose 30 ms late": (dict(edit=_shift_pose), "no pose"),
    "calibration size": (
        dict(edit=_edit(CALIBRATION_TOPIC, lambda m: m.update(width=320, height=240))),
        "sizes disagree",
    ),
    "depth units": (
        dict(edit=_edit(DEPTH_TOPIC, lambda m: m.update(encoding="16SC1"))),
        "unsupported depth encoding",
    ),
    "nan pose": (
        dict(edit=_edit(POSE_TOPIC, lambda m: m["translation"].update(x=math.nan))),
        "non-finite pose",
    ),
    "non-rotation pose": (
        dict(edit=_edit(POSE_TOPIC, lambda m: m.update(rotation={"x": 0, "y": 0, "z": 0, "w": 3}))),
        "not a unit quaternion",
    ),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_a_broken_part_is_refused_with_422_and_not_stored(client, tour, tmp_path, settings, case):
    """test that each kind of broken MCAP part answers 422 naming the problem, stores nothing."""
    kwargs, words = BROKEN[case]
    bad = rewrite(tour.parts[0], tmp_path / "bad.mcap", **kwargs)
    tour_id = client.post("/tours").json()["id"]
    r = client.post(f"/tours/{tour_id}/frames?part=1", content=bad.read_bytes(), headers=MCAP)
    assert r.status_code == 422, r.text
    assert r.json()["error"] == "InvalidTour" and words in r.json()["message"]
    assert client.get(f"/tours/{tour_id}").json()["parts"] == 0
    assert list((settings.data_dir / "tours" / tour_id / "parts").iterdir()) == []


def test_a_broken_mcap_create_leaves_no_tour(client, tour, tmp_path):
    """test that POST /tours with a broken MCAP answers 422 and leaves no tour behind."""
    bad = rewrite(tour.parts[0], tmp_path / "bad.mcap", drop_topics=(POSE_TOPIC,))
    r = client.post("/tours", content=bad.read_bytes(), headers=MCAP)
    assert r.status_code == 422 and POSE_TOPIC in r.json()["message"]
    assert client.get("/tours").json()["total"] == 0


def test_not_mcap_is_422(client):
    """test that a body that is not MCAP answers 422."""
    r = client.post("/tours", content=b"this is not a tour" * 10, headers=MCAP)
    assert r.status_code == 422 and r.json()["error"] == "InvalidTour"


def test_a_truncated_part_is_422(client, tour):
    """test that a part cut short answers 422 saying it is truncated."""
    tour_id = client.post("/tours").json()["id"]
    data = tour.parts[0].read_bytes()
    r = client.post(f"/tours/{tour_id}/frames?part=1", content=data[: len(data) // 2],
                    headers=MCAP)  # fmt: skip
    assert r.status_code == 422 and "truncated" in r.json()["message"]


def test_an_oversized_part_is_413(tmp_path, tour):
    """test that a part over max_part_bytes answers 413 and is not stored."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    with TestClient(create_app(make_settings(tmp_path / "d", max_part_bytes=1000))) as c:
        tour_id = c.post("/tours").json()["id"]
        r = c.post(f"/tours/{tour_id}/frames?part=1", content=tour.parts[0].read_bytes(),
                   headers=MCAP)  # fmt: skip
        assert r.status_code == 413 and "at most 1000 bytes" in r.json()["message"]
        assert c.get(f"/tours/{tour_id}").json()["parts"] == 0


def test_frame_count_and_image_size_limits(tmp_path, tour):
    """test that a tour past max_frames_per_tour, or frames past max_image_pixels, are refused
    (422) and nothing of the part is stored."""
    from fastapi.testclient import TestClient

    from service.app import create_app

    settings = make_settings(tmp_path / "d", max_frames_per_tour=20)
    with TestClient(create_app(settings)) as c:
        tour_id = c.post("/tours").json()["id"]
        assert c.post(f"/tours/{tour_id}/frames?part=1", content=tour.parts[0].read_bytes(),
                      headers=MCAP).status_code == 201  # 16 frames  # fmt: skip
        r = c.post(f"/tours/{tour_id}/frames?part=2", content=tour.parts[1].read_bytes(),
                   headers=MCAP)  # fmt: skip
        assert r.status_code == 422 and "frames allowed" in r.json()["message"]
        assert c.get(f"/tours/{tour_id}").json()["frames"] == 16
    with TestClient(create_app(make_settings(tmp_path / "e", max_image_pixels=100))) as c:
        tour_id = c.post("/tours").json()["id"]
        r = c.post(f"/tours/{tour_id}/frames?part=1", content=tour.parts[0].read_bytes(),
                   headers=MCAP)  # fmt: skip
        assert r.status_code == 422 and "pixels allowed" in r.json()["message"]
        assert c.get(f"/tours/{tour_id}").json()["parts"] == 0


def test_a_wrong_content_type_is_415(client, tour):
    """test that a part sent as text/plain answers 415 naming the accepted types."""
    tour_id = client.post("/tours").json()["id"]
    r = client.post(f"/tours/{tour_id}/frames?part=1", content=b"x",
                    headers={"content-type": "text/plain"})  # fmt: skip
    assert r.status_code == 415 and "application/octet-stream" in r.json()["message"]


@pytest.mark.parametrize(
    "method, path",
    [("get", "/tours/0123456789abcdef"), ("delete", "/tours/0123456789abcdef"),
     ("get", "/tours/0123456789abcdef/map.png"), ("get", "/tours/0123456789abcdef/tour.mcap")],
)  # fmt: skip
def test_an_unknown_tour_is_404(client, method, path):
    """test that an unknown tour id answers 404 naming the id."""
    r = getattr(client, method)(path)
    assert r.status_code == 404 and "0123456789abcdef" in r.json()["message"]


def test_an_unknown_tour_part_is_404(client, tour):
    """test that appending to an unknown tour answers 404."""
    r = client.post("/tours/0123456789abcdef/frames?part=1", content=b"x", headers=MCAP)
    assert r.status_code == 404


@pytest.mark.parametrize("bad_id", ["xyz", "0123456789ABCDEF", "..%2f..%2fetc", "a" * 17])
def test_a_malformed_tour_id_is_refused(client, bad_id):
    """test that an id not of 16 lower-case hex digits never reaches storage (404/422)."""
    r = client.get(f"/tours/{bad_id}")
    assert r.status_code in (404, 422) and "message" in r.json()


@pytest.mark.parametrize("part", ["0", "-1", "one", "1.0"])
def test_a_bad_part_number_is_422(client, part):
    """test that a part number that is no positive integer answers 422."""
    tour_id = client.post("/tours").json()["id"]
    r = client.post(f"/tours/{tour_id}/frames?part={part}", content=b"x", headers=MCAP)
    assert r.status_code == 422 and "part" in r.json()["message"]


@pytest.mark.parametrize(
    "body, words",
    [
        ({"question": "where is my unicorn?"}, "unknown object 'unicorn'"),
        ({"question": "what is the meaning of life?"}, "cannot parse"),
        ({"question": ""}, "question"),
        ({"question": "where is my sofa?", "output": "sideways"}, "output"),
        ({"question": "where is my sofa?", "frames": [1.0]}, "frames"),
        ({"question": "where is my sofa?", "frames": [True]}, "frames"),
        ({"question": "where is my sofa?", "frames": [999]}, "not all in 0..15"),
        ({"question": "where is my sofa?", "extra": 1}, "extra"),
        ({"question": 5}, "question"),
    ],
)
def test_a_malformed_question_is_422(client, tour, body, words):
    """test that a bad question body answers 422 with a message naming the problem."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    r = client.post(f"/tours/{tour_id}/ask", json=body)
    assert r.status_code == 422, r.text
    assert words in r.json()["message"]


def test_an_unknown_object_lists_what_can_be_asked(client, tour):
    """test that the 422 for an unknown object lists the 12 categories."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    msg = client.post(f"/tours/{tour_id}/ask", json={"question": "where is my toaster?"}).json()
    assert all(c in msg["message"] for c in ("sofa", "shelving", "sink", "cushion"))


def test_a_bad_create_body_is_422(client):
    """test that POST /tours with a non-object or a non-string name answers 422."""
    assert client.post("/tours", json={"name": 3}).status_code == 422
    assert client.post("/tours", content=b"{", headers={"content-type": "application/json"}
                       ).status_code == 422  # fmt: skip
    assert client.get("/tours").json()["total"] == 0


def test_asking_an_empty_tour_is_409(client):
    """test that a question to a tour without frames answers 409 saying so."""
    tour_id = client.post("/tours").json()["id"]
    r = client.post(f"/tours/{tour_id}/ask", json={"question": "where is my sofa?"})
    assert r.status_code == 409 and "no frames in memory" in r.json()["message"]
