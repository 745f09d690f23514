"""The tour endpoints through TestClient: create, append parts, get, list, delete, download."""

from __future__ import annotations

import cv2
import numpy as np

from storage.tourfile import read_frames
from tests.service._helpers import MCAP, create_with_parts, wait_ready


def test_health_answers_ok_and_names_the_model(client):
    """test that /health answers ok with the service and model versions."""
    body = client.get("/health").json()
    assert body["status"] == "ok" and body["model"].startswith("random-init-")


def test_create_with_json_makes_an_empty_tour_with_location(client):
    """test that POST /tours with JSON makes an empty tour and answers 201 with Location."""
    r = client.post("/tours", json={"name": "walk"})
    assert r.status_code == 201
    body = r.json()
    assert r.headers["location"] == f"/tours/{body['id']}"
    assert (body["name"], body["frames"], body["status"], body["map"]) == ("walk", 0, "empty", None)


def test_create_without_body_makes_an_unnamed_tour(client):
    """test that POST /tours without a body makes an unnamed empty tour."""
    r = client.post("/tours")
    assert r.status_code == 201 and r.json()["name"] is None


def test_create_with_mcap_ingests_it(client, tour):
    """test that POST /tours with an MCAP body stores it as part 1 and ingests it."""
    r = client.post("/tours", content=tour.parts[0].read_bytes(), headers=MCAP)
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["frames"] == 16 and body["parts"] == 1
    done = wait_ready(client, body["id"])
    assert done["status"] == "ready" and done["frames_in_memory"] == 16
    m = done["map"]
    assert m["rows"] > 0 and m["cols"] > 0 and m["cell_m"] == 0.02


def test_parts_append_in_order_and_grow_the_memory(client, tour):
    """test that parts appended in order are all stored and all end up in memory."""
    tour_id = create_with_parts(client, tour.parts)
    body = wait_ready(client, tour_id)
    assert body["frames"] == body["frames_in_memory"] == 48
    assert body["ingest"] == {"parts_stored": 3, "parts_in_memory": 3, "frames_stored": 48,
                              "frames_in_memory": 48, "running": False}  # fmt: skip


def test_the_same_part_twice_changes_nothing(client, tour, settings):
    """test that sending a stored part again answers 200 and changes nothing."""
    tour_id = create_with_parts(client, tour.parts[:1])
    again = client.post(f"/tours/{tour_id}/frames?part=1", content=tour.parts[0].read_bytes(),
                        headers=MCAP)  # fmt: skip
    assert again.status_code == 200 and again.json()["created"] is False
    assert client.get(f"/tours/{tour_id}").json()["frames"] == 16
    stored = sorted(p.name for p in (settings.data_dir / "tours" / tour_id / "parts").iterdir())
    assert stored == ["000001.mcap"]


def test_a_gap_in_parts_is_refused_with_409(client, tour):
    """test that part 3 after part 1 is refused with 409 naming the expected part."""
    tour_id = create_with_parts(client, tour.parts[:1])
    r = client.post(f"/tours/{tour_id}/frames?part=3", content=tour.parts[2].read_bytes(),
                    headers=MCAP)  # fmt: skip
    assert r.status_code == 409 and "the next is 2" in r.json()["message"]


def test_other_bytes_under_a_stored_part_number_are_refused(client, tour):
    """test that a different file sent as an already stored part is refused with 409."""
    tour_id = create_with_parts(client, tour.parts[:1])
    r = client.post(f"/tours/{tour_id}/frames?part=1", content=tour.parts[1].read_bytes(),
                    headers=MCAP)  # fmt: skip
    assert r.status_code == 409 and "other content" in r.json()["message"]


def test_a_part_not_after_the_tour_in_time_is_refused(client, tour):
    """test that a part whose frames are not after the stored ones is refused with 409."""
    tour_id = create_with_parts(client, tour.parts[1:2])
    r = client.post(f"/tours/{tour_id}/frames?part=2", content=tour.parts[0].read_bytes(),
                    headers=MCAP)  # fmt: skip
    assert r.status_code == 409 and "not after the tour's last frame" in r.json()["message"]


def test_list_pages_through_tours(client):
    """test that GET /tours pages with offset and limit and reports the total."""
    ids = [client.post("/tours", json={}).json()["id"] for _ in range(3)]
    first = client.get("/tours?limit=2").json()
    second = client.get("/tours?offset=2&limit=2").json()
    assert first["total"] == second["total"] == 3
    assert [t["id"] for t in first["tours"] + second["tours"]] == ids


def test_delete_removes_the_tour_and_its_files(client, tour, settings):
    """test that DELETE removes the tour: 204, then 404, and its directory is gone."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    assert client.delete(f"/tours/{tour_id}").status_code == 204
    assert client.get(f"/tours/{tour_id}").status_code == 404
    assert client.delete(f"/tours/{tour_id}").status_code == 404
    assert not (settings.data_dir / "tours" / tour_id).exists()


def test_tour_mcap_of_one_part_is_the_part(client, tour):
    """test that the recording of a one-part tour is the part's bytes."""
    tour_id = create_with_parts(client, tour.parts[:1])
    r = client.get(f"/tours/{tour_id}/tour.mcap")
    assert r.status_code == 200 and r.content == tour.parts[0].read_bytes()


def test_tour_mcap_of_several_parts_holds_every_frame(client, tour, tmp_path):
    """test that the recording of a three-part tour is one MCAP with all frames in order."""
    tour_id = create_with_parts(client, tour.parts)
    r = client.get(f"/tours/{tour_id}/tour.mcap")
    assert r.status_code == 200
    out = tmp_path / "got.mcap"
    out.write_bytes(r.content)
    got = [f.stamp_ns for f in read_frames(out)]
    want = [f.stamp_ns for f in read_frames(tour.whole)]
    assert got == want


def test_map_png_is_a_coloured_map_with_a_legend(client, tour):
    """test that map.png is a colour PNG as tall as the map and wider by the legend."""
    tour_id = create_with_parts(client, tour.parts[:1])
    m = wait_ready(client, tour_id)["map"]
    r = client.get(f"/tours/{tour_id}/map.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape[0] >= m["rows"] and img.shape[1] > m["cols"]


def test_map_png_before_any_frame_is_409(client):
    """test that map.png of an empty tour is refused with 409 saying why."""
    tour_id = client.post("/tours").json()["id"]
    r = client.get(f"/tours/{tour_id}/map.png")
    assert r.status_code == 409 and "no frames in memory" in r.json()["message"]


def test_openapi_lists_every_endpoint_with_examples(client):
    """test that the OpenAPI document has every route and examples for the bodies."""
    spec = client.get("/openapi.json").json()
    paths = set(spec["paths"])
    assert {"/health", "/tours", "/tours/{tour_id}", "/tours/{tour_id}/frames",
            "/tours/{tour_id}/ask", "/tours/{tour_id}/map.png",
            "/tours/{tour_id}/tour.mcap"} <= paths  # fmt: skip
    assert "examples" in spec["components"]["schemas"]["AskRequest"]
