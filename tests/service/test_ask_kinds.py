"""The kinds of answers through TestClient: free phrasing answered as its template, counting,
"when", several objects, the rooms (which room, what is in a room, where in a room), and the
errors (unknown object, not a question, a category the loaded model does not know)."""

from __future__ import annotations

import base64

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from models.encoder import EncoderConfig
from models.memory import MemoryConfig
from models.pipeline import Pipeline
from service.app import create_app
from sim.groundtruth import observed_cells
from sim.questions import SEEN_FRACTION
from storage.conventions import CATEGORIES, PAPER_NUM_CLASSES, ROOMS, MapGeometry
from storage.tourfile import read_frames
from tests.service._helpers import create_with_parts, make_settings, wait_ready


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
        ("which room is the tap in?", "unknown_object", "unknown object 'tap'"),
        ("what is in the garage?", "not_a_question", "cannot parse"),
        ("what is in the kitchen and the bedroom?", "not_a_question", "names 2 rooms"),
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
    """test that with a model of the paper's 12 categories (13 classes, saved and loaded as
    trained weights are) a question about an added category gets a 422 naming both counts,
    while a known one goes on to the memory."""
    if len(CATEGORIES) == 12:
        pytest.skip("the categories are the paper's 12: every model knows them all")
    w13 = tmp_path / "weights-13"
    Pipeline.random_init(EncoderConfig(widths=(8, 16, 32, 64), stem_width=8, feat_dim=16,
                                       num_classes=PAPER_NUM_CLASSES),
                         MemoryConfig(feat_dim=16, mem_dim=16, decoder_widths=(16,),
                                      num_classes=PAPER_NUM_CLASSES), 8).save_dir(w13)  # fmt: skip
    settings = make_settings(tmp_path / "data", weights_dir=w13, allow_untrained=False)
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
    for name in ("kind", "categories", "templates", "count", "when", "objects", "rooms"):
        assert props[name].get("description"), name
    for model in ("CountAnswer", "CountedInstance", "WhenAnswer", "FrameSpan", "ObjectAnswer",
                  "RoomAnswer", "RoomOut"):  # fmt: skip
        assert model in schemas
    for name in ("rooms", "contents", "found_types", "reason"):
        assert schemas["RoomAnswer"]["properties"][name].get("description"), name


# -- rooms: the whole fixture tour (48 frames) sees one room whole; the untrained test model
# decodes the map with one class almost everywhere, so the room's type is that class's (or, for
# a class that tells no room, its shape's: a hall); the tests read which from the answer ------
@pytest.fixture
def whole(client, tour) -> str:
    tour_id = create_with_parts(client, tour.parts)
    wait_ready(client, tour_id)
    return tour_id


def _room_masks(ans: dict) -> tuple[np.ndarray, list[np.ndarray]]:
    """(the answer's top-down mask, each answer room's mask on the whole map)."""
    td = ans["topdown"]
    out = []
    for room in ans["rooms"]["rooms"]:
        b, m = room["box"], np.zeros((td["rows"], td["cols"]), bool)
        own = _png(room["png_base64"]) > 0
        assert own.shape == (b["row1"] - b["row0"], b["col1"] - b["col0"]) and own.any()
        m[b["row0"] : b["row1"], b["col0"] : b["col1"]] = own
        out.append(m)
    return _png(td["png_base64"]) > 0, out


def _the_room(client, tour_id: str) -> str:
    """The one room type the fixture tour's map has."""
    types = _ask(client, tour_id, "which room is the bed in?")["rooms"]["found_types"]
    assert len(types) == 1, types
    return types[0]


def test_room_of_names_the_rooms_the_answer_lies_in(client, whole):
    """test that 'which room is the bed in?' answers the bed's own mask and the room it lies
    in, with the share of the answer in or near it and the room's contents."""
    ans = _ask(client, whole, "which room is the bed in?")
    plain = _ask(client, whole, "where did you see the bed?")
    assert ans["kind"] == "room_of" and ans["templates"] == ["where did you see the bed?"]
    assert ans["parsed"] == {"type": "spatial", "category": "bed"}
    assert ans["topdown"] == plain["topdown"] and ans["instances"] == plain["instances"]
    rooms = ans["rooms"]
    assert rooms["room"] is None and rooms["reason"] is None
    (t,) = rooms["found_types"]
    assert [(r["type"], r["name"]) for r in rooms["rooms"]] == [(t, t.replace("_", " "))]
    # one room: its share is the answer's cells in it or within 0.6 m of it
    mask, (room,) = _room_masks(ans)
    cell = ans["topdown"]["cell_m"]
    dist_m = cv2.distanceTransform((~room).astype(np.uint8), cv2.DIST_L2, 5) * cell
    near = (mask & (dist_m <= 0.6)).sum() / mask.sum()
    assert 0 < near < 1  # some of the untrained answer is far from the room
    assert rooms["rooms"][0]["share"] == pytest.approx(near, abs=1e-3)
    assert rooms["contents"] == rooms["rooms"][0]["contents"] and rooms["contents"]


def test_room_contents_lists_what_the_rooms_of_a_type_hold(client, whole):
    """test that 'what is in the <room>?' answers the rooms of that type with their masks (the
    answer's top-down mask is their union) and the categories decoded in them."""
    t = _the_room(client, whole)
    ans = _ask(client, whole, f"What's in the {t.replace('_', ' ')}?")
    assert ans["kind"] == "room_contents" and ans["templates"] == [] and ans["categories"] == []
    assert ans["parsed"] == {"type": "spatial", "category": None}
    rooms = ans["rooms"]
    assert (rooms["room"], rooms["reason"]) == (t, None)
    assert [r["type"] for r in rooms["rooms"]] == [t]
    assert rooms["contents"] == rooms["rooms"][0]["contents"] and rooms["contents"]
    mask, masks = _room_masks(ans)
    assert (mask == np.logical_or.reduce(masks)).all()
    cell = ans["topdown"]["cell_m"]
    assert rooms["rooms"][0]["area_m2"] == pytest.approx(masks[0].sum() * cell * cell, rel=1e-3)
    assert ans["instances"] == [] and ans["frames_in_memory"] == 48


def test_a_where_question_in_a_room_keeps_the_answer_in_rooms_of_that_type(client, whole):
    """test that 'where is the bed in the <room>?' is the bed's answer cut to the rooms of that
    type, and that in a room type the map lacks it is an empty 200 with its reason."""
    t = _the_room(client, whole)
    words, other = t.replace("_", " "), next(r for r in ROOMS if r != t).replace("_", " ")
    plain = _png(_ask(client, whole, "where is the bed?")["topdown"]["png_base64"]) > 0
    room = _room_masks(_ask(client, whole, f"what is in the {words}?"))[1][0]
    ans = _ask(client, whole, f"where is the bed in the {words}?")
    assert ans["kind"] == "where" and ans["rooms"]["room"] == t
    mask = _png(ans["topdown"]["png_base64"]) > 0
    assert (mask == (plain & room)).all() and mask.any() and (plain & ~room).any()
    cell = ans["topdown"]["cell_m"]
    assert sum(i["area_m2"] for i in ans["instances"]) <= mask.sum() * cell * cell + 1e-6
    none = _ask(client, whole, f"where is the bed in the {other}?")
    assert not (_png(none["topdown"]["png_base64"]) > 0).any() and none["instances"] == []
    assert none["rooms"]["reason"] == "room_type_not_found"
    assert none["rooms"]["found_types"] == [t]


def test_a_room_type_the_map_lacks_is_an_empty_answer_with_a_reason(client, whole, ready):
    """test that a room type the segmentation did not find is a 200 with no rooms and the
    reason room_type_not_found, and that a memory with no room yet says no_rooms."""
    t = _the_room(client, whole)
    other = next(r for r in ROOMS if r != t).replace("_", " ")
    ans = _ask(client, whole, f"what is in the {other}?")
    assert ans["rooms"]["rooms"] == [] and ans["rooms"]["contents"] == []
    assert ans["rooms"]["reason"] == "room_type_not_found"
    assert not (_png(ans["topdown"]["png_base64"]) > 0).any()
    few = _ask(client, ready, "what is in the bedroom?")  # 16 frames: no room's core seen
    assert few["rooms"]["reason"] == "no_rooms" and few["rooms"]["found_types"] == []
    assert _ask(client, ready, "which room is the bed in?")["rooms"]["reason"] in (
        "no_rooms", "object_not_found")  # fmt: skip


def test_room_questions_about_an_empty_or_unknown_tour_are_refused(client):
    """test that a room question about a tour with no frames is a 409 and about a tour that
    does not exist a 404."""
    tour_id = client.post("/tours", json={"name": "empty"}).json()["id"]
    assert _ask(client, tour_id, "what is in the kitchen?", status=409)["error"] == "MemoryEmpty"
    assert _ask(client, tour_id, "which room is the bed in?", status=409)["error"] == (
        "MemoryEmpty")  # fmt: skip
    assert _ask(client, "0123456789abcdef", "what is in the kitchen?", status=404)["error"] == (
        "TourNotFound")  # fmt: skip
