"""The kinds of answers through TestClient: free phrasing answered as its template, counting,
"when", several objects, and the 422s (unknown object, not a question, rooms, a category the
loaded model does not know)."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from sim.groundtruth import observed_cells
from sim.questions import SEEN_FRACTION
from storage.conventions import CATEGORIES, MapGeometry
from storage.tourfile import read_frames
from tests.service._helpers import create_with_parts, make_settings, wait_ready

SHIPPED_WEIGHTS = Path(__file__).parents[2] / "weights"


def _png(b64: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)


def _ask(client, tour_id: str, question: str, status: int = 200, **body) -> dict:
    r = client.post(f"/tours/{tour_id}/ask", json={"question": question, **body})
    assert r.status_code == status, r.text
    return r.json()


@pytest.fixture
def ready(client, tour) -> str:
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    return tour_id


def test_free_phrasing_is_answered_as_its_template(client, ready):
    """test that a free phrasing gets the same answer as its template, and says so."""
    free = _ask(client, ready, "Where's the couch?")
    templ = _ask(client, ready, "where did you see the sofa?")
    assert free["question"] == "Where's the couch?" and free["kind"] == "where"
    assert free["templates"] == ["where did you see the sofa?"] == templ["templates"]
    assert free["parsed"] == {"type": "spatial", "category": "sofa"}
    assert free["topdown"] == templ["topdown"] and free["instances"] == templ["instances"]
    assert free["count"] is None and free["when"] is None and free["objects"] is None


def test_how_many_counts_the_answers_instances(client, ready, settings):
    """test that a counting question gives as many instances as it counts, each a region of
    the answer mask of at least the minimum area, with its box, mask and sightings."""
    ans = _ask(client, ready, "how many chairs did you see?")
    assert ans["kind"] == "count" and ans["templates"] == ["where did you see the chair?"]
    mask = _png(ans["topdown"]["png_base64"]) > 0
    count, cell = ans["count"], ans["topdown"]["cell_m"]
    assert count["count"] == len(count["instances"]) >= 1  # the test threshold: a big region
    floor = settings.min_instance_cells  # the floor of the answer's instances too
    assert count["min_area_m2"] == pytest.approx(floor * cell * cell)
    covered = np.zeros_like(mask)
    for inst in count["instances"]:
        b = inst["box"]
        own = _png(inst["png_base64"]) > 0
        assert own.shape == (b["row1"] - b["row0"], b["col1"] - b["col0"])
        region = np.zeros_like(mask)
        region[b["row0"] : b["row1"], b["col0"] : b["col1"]] = own
        assert (region <= mask).all() and not (region & covered).any()
        covered |= region
        assert inst["area_m2"] == pytest.approx(own.sum() * cell * cell)
        assert own.sum() >= floor
        assert 0 <= inst["first_seen"]["index"] <= inst["last_seen"]["index"] < 16
        assert inst["first_seen"]["stamp_ns"] == inst["first_seen"]["index"] * 100_000_000


def test_when_gives_the_frames_the_answer_was_seen_in(client, ready, tour):
    """test that a when-question gives the runs of frames in which more than 10% of the
    answer's cells were observed, as the frames' own depth projects onto the map, and the
    last (or first) of them as the answer."""
    last = _ask(client, ready, "when did you last see the sofa?")
    first = _ask(client, ready, "When did you first see the couch?")
    assert (last["kind"], last["parsed"]["type"], first["parsed"]["type"]) == (
        "when", "last", "first")  # fmt: skip
    w = last["when"]
    assert w["source"] == "memory" and w["frame_step"] == 1 and w["spans"]
    assert w["answer"] == w["last_seen"] == w["spans"][-1]["last"]
    assert first["when"]["answer"] == first["when"]["first_seen"] == first["when"]["spans"][0][
        "first"]  # fmt: skip
    td = last["topdown"]
    mask = _png(td["png_base64"]).reshape(-1) > 0
    geom = MapGeometry(td["origin_m"][0], td["origin_m"][1], td["cell_m"], td["rows"], td["cols"])
    truth = []  # frames whose depth observes more than 10% of the answer's cells
    for k, f in enumerate(read_frames(tour.parts[0])):
        hit = np.count_nonzero(mask[observed_cells(f.depth_m, f.intr, f.c2w, geom)])
        if hit > SEEN_FRACTION * mask.sum():
            truth.append(k)
    seen = [i for s in w["spans"] for i in range(s["first"]["index"], s["last"]["index"] + 1)]
    assert len(set(seen) ^ set(truth)) <= 2, (seen, truth)  # the memory drops far depth
    for s in w["spans"]:
        assert s["first"]["stamp_ns"] == s["first"]["index"] * 100_000_000


def test_several_objects_get_one_answer_each(client, ready):
    """test that a question about several objects answers each as asked alone, in order."""
    ans = _ask(client, ready, "where did you see the table and the chairs?")
    assert ans["kind"] == "several" and ans["categories"] == ["table", "chair"]
    objs = ans["objects"]
    assert [o["category"] for o in objs] == ["table", "chair"]
    assert [o["template"] for o in objs] == ans["templates"] == [
        "where did you see the table?", "where did you see the chair?"]  # fmt: skip
    assert objs[0]["topdown"] == ans["topdown"]
    alone = _ask(client, ready, "where did you see the chair?")
    assert objs[1]["topdown"] == alone["topdown"] and objs[1]["instances"] == alone["instances"]


@pytest.mark.parametrize(
    ("question", "reason", "says"),
    [
        ("where's the tap?", "unknown_object", "unknown object 'tap'"),
        ("what colour is the sofa?", "not_a_question", "cannot parse"),
        ("how many chairs and tables did you see?", "one_object", "one object at a time"),
        ("which room is the bed in?", "rooms_not_supported", "room questions are not supported"),
        ("what is in the kitchen?", "rooms_not_supported", "room questions are not supported"),
        ("where is the sink in the bathroom?", "rooms_not_supported", "not supported yet"),
        (
            "where are the bed, the sofa, the chair, the table, the lamp, the tv, the rug, the "
            "clock and the bin?",
            "too_many_objects",
            "at most 8 in one question",
        ),
    ],
)
def test_questions_outside_the_forms_get_a_422_saying_why(client, ready, question, reason, says):
    """test that each question the service cannot answer gets a 422 naming the reason."""
    body = _ask(client, ready, question, status=422)
    assert body["error"] == "QuestionError" or body["error"].endswith(("Supported", "Model"))
    assert says in body["message"] and body["detail"]["reason"] == reason


def test_an_unknown_object_gets_the_nearest_categories(client, ready):
    """test that the 422 for an unknown word lists the nearest known categories."""
    body = _ask(client, ready, "where is the faucet?", status=422)
    assert body["detail"]["word"] == "faucet" and body["detail"]["nearest"][0] == "sink"
    body = _ask(client, ready, "hello there", status=422)
    assert "where is/are/was the X?" in body["detail"]["forms"]


def test_a_category_the_loaded_model_does_not_know_is_refused(tmp_path):
    """test that with the shipped weights (the paper's 12 categories) a question about an
    added category gets a 422 naming both counts, while a known one goes on to the memory."""
    if len(CATEGORIES) == 12:
        pytest.skip("the categories are the paper's 12: every model knows them all")
    settings = make_settings(tmp_path / "data", weights_dir=SHIPPED_WEIGHTS)
    with TestClient(create_app(settings)) as c:
        tour_id = c.post("/tours", json={"name": "empty"}).json()["id"]
        body = _ask(c, tour_id, "where is the telly?", status=422)
        assert body["message"] == (
            f"the loaded model knows 12 categories; 'tv' needs weights trained on "
            f"{len(CATEGORIES)}")  # fmt: skip
        assert body["detail"]["model_categories"] == list(CATEGORIES[:12])
        assert _ask(c, tour_id, "where is the settee?", status=409)["error"] == "MemoryEmpty"


def test_openapi_documents_the_new_answer_fields(client):
    """test that the OpenAPI schema describes each field the answer kinds add."""
    schemas = client.get("/openapi.json").json()["components"]["schemas"]
    props = schemas["AskResponse"]["properties"]
    for name in ("kind", "categories", "templates", "count", "when", "objects"):
        assert props[name].get("description"), name
    for model in ("CountAnswer", "CountedInstance", "WhenAnswer", "FrameSpan", "ObjectAnswer"):
        assert model in schemas
