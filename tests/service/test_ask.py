"""Questions through TestClient: the answer's placement, regions, egocentric masks, growth with
the tour, memories that survive a restart (or are rebuilt when unusable), and memories
prepared for questions while the service is idle."""

from __future__ import annotations

import base64
import json
import os
import threading
import time

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from tests.service._helpers import MCAP, create_with_parts, make_settings, wait_ready


def _png(b64: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)


def _ask(client, tour_id: str, **body) -> dict:
    r = client.post(f"/tours/{tour_id}/ask", json=body)
    assert r.status_code == 200, r.text
    return r.json()


def test_a_topdown_answer_is_placed_on_the_tours_map(client, tour):
    """test that the top-down mask is a rows x cols PNG placed like the tour's map."""
    tour_id = create_with_parts(client, tour.parts[:1])
    m = wait_ready(client, tour_id)["map"]
    ans = _ask(client, tour_id, question="Where is my couch?")
    assert ans["parsed"] == {"type": "spatial", "category": "sofa"}
    td = ans["topdown"]
    assert (td["origin_m"], td["cell_m"], td["rows"], td["cols"]) == (
        m["origin_m"], m["cell_m"], m["rows"], m["cols"])  # fmt: skip
    assert _png(td["png_base64"]).shape == (m["rows"], m["cols"])
    assert ans["frames_in_memory"] == 16 and ans["model"].startswith("random-init-")


def test_question_forms_and_synonyms_are_parsed(client, tour):
    """test that the three forms and synonyms map onto type and category."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    cases = {
        "where did you first see the bookcase?": ("first", "shelving"),
        "When did you last see a dresser?": ("last", "drawers"),
        "where did you see the washbasin": ("spatial", "sink"),
        "where is my pillow?": ("spatial", "cushion"),
    }
    for q, (kind, cat) in cases.items():
        assert _ask(client, tour_id, question=q)["parsed"] == {"type": kind, "category": cat}


def test_instances_are_regions_of_the_mask_with_sightings(client, tour):
    """test that instances are the mask's regions in metres with first/last frames seen."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    ans = _ask(client, tour_id, question="where did you see the chair?")
    mask = _png(ans["topdown"]["png_base64"]) > 0
    cell = ans["topdown"]["cell_m"]
    assert ans["instances"], "the test threshold keeps every observed cell"
    total = sum(i["area_m2"] for i in ans["instances"])
    assert total <= mask.sum() * cell * cell + 1e-9
    ox, oy = ans["topdown"]["origin_m"]
    for inst in ans["instances"]:
        x, y = inst["centroid_m"]
        assert ox <= x <= ox + ans["topdown"]["cols"] * cell
        assert oy <= y <= oy + ans["topdown"]["rows"] * cell
        first, last = inst["first_seen"], inst["last_seen"]
        assert 0 <= first["index"] <= last["index"] < 16
        assert first["stamp_ns"] == first["index"] * 100_000_000  # the sim's 10 frames/s


def test_egocentric_answers_default_to_where_it_was_seen(client, tour):
    """test that an egocentric answer without frames draws masks in the sighting frames."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    ans = _ask(client, tour_id, question="where did you last see the table?", output="egocentric")
    ego = ans["egocentric"]
    assert 1 <= len(ego) <= 4
    lasts = {i["last_seen"]["index"] for i in ans["instances"]}
    for e in ego:
        assert e["frame"]["index"] in lasts
        assert _png(e["png_base64"]).shape == (e["height"], e["width"]) == (120, 160)


def test_egocentric_answers_in_requested_frames(client, tour):
    """test that an egocentric answer draws one mask per requested frame, in order."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    ans = _ask(client, tour_id, question="where is my sofa?", output="egocentric", frames=[15, 0])
    assert [e["frame"]["index"] for e in ans["egocentric"]] == [15, 0]
    assert all(_png(e["png_base64"]).any() for e in ans["egocentric"])
    assert ans["egocentric_threshold"] == 1e-4  # the answer threshold, without one of its own


def test_egocentric_masks_use_their_own_threshold(tmp_path, tour):
    """test that --egocentric-threshold thresholds the egocentric masks only: the top-down
    answer keeps the answer threshold's cells while the masks drawn from the same answer at
    a threshold no cell reaches are empty, and the response names both thresholds."""
    settings = make_settings(tmp_path / "data", egocentric_threshold=0.9999)
    with TestClient(create_app(settings)) as c:
        tour_id = create_with_parts(c, tour.parts[:1])
        wait_ready(c, tour_id)
        body = {"question": "where is my sofa?", "output": "egocentric", "frames": [15, 0]}
        ans = _ask(c, tour_id, **body)
        assert _png(ans["topdown"]["png_base64"]).any() and ans["topdown"]["threshold"] == 1e-4
        assert ans["egocentric_threshold"] == 0.9999
        assert [e["frame"]["index"] for e in ans["egocentric"]] == [15, 0]
        assert not any(_png(e["png_base64"]).any() for e in ans["egocentric"])
        assert _ask(c, tour_id, question="where is my sofa?")["egocentric_threshold"] is None


def test_answers_change_as_the_memory_grows(client, tour):
    """test that a question asked mid-tour and again after more parts sees a grown memory."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    q = "where did you last see the cushion?"
    before = _ask(client, tour_id, question=q)
    for k in (2, 3):
        r = client.post(f"/tours/{tour_id}/frames?part={k}",
                        content=tour.parts[k - 1].read_bytes(), headers=MCAP)  # fmt: skip
        assert r.status_code == 201
    wait_ready(client, tour_id)
    after = _ask(client, tour_id, question=q)
    assert (before["frames_in_memory"], after["frames_in_memory"]) == (16, 48)
    area = [sum(i["area_m2"] for i in a["instances"]) for a in (before, after)]
    assert area[1] > area[0]
    assert max(i["last_seen"]["index"] for i in after["instances"]) >= 16


def test_a_restart_loads_the_memory_instead_of_ingesting(tmp_path, tour):
    """test that after a restart the tour is ready at once and answers the same."""
    settings = make_settings(tmp_path / "data")
    q = {"question": "where is my sofa?"}
    with TestClient(create_app(settings)) as c:
        tour_id = create_with_parts(c, tour.parts[:2])
        wait_ready(c, tour_id)
        first = c.post(f"/tours/{tour_id}/ask", json=q).json()
    with TestClient(create_app(settings)) as c:
        body = c.get(f"/tours/{tour_id}").json()
        assert body["status"] == "ready" and body["ingest"]["running"] is False
        again = c.post(f"/tours/{tour_id}/ask", json=q).json()
    assert again["topdown"] == first["topdown"] and again["instances"] == first["instances"]


def test_a_corrupt_memory_is_rebuilt_from_the_parts(tmp_path, tour):
    """test that a memory failing its checksum is rebuilt and answers as before."""
    settings = make_settings(tmp_path / "data")
    q = {"question": "where is my sofa?"}
    with TestClient(create_app(settings)) as c:
        tour_id = create_with_parts(c, tour.parts[:1])
        wait_ready(c, tour_id)
        first = c.post(f"/tours/{tour_id}/ask", json=q).json()
    d = settings.data_dir / "tours" / tour_id
    mem = d / json.loads((d / "memory.json").read_text())["file"]
    data = bytearray(mem.read_bytes())
    data[-1] ^= 0xFF
    mem.write_bytes(bytes(data))
    with TestClient(create_app(settings)) as c:
        c.get(f"/tours/{tour_id}/map.png")  # the first read finds the corrupt memory
        assert wait_ready(c, tour_id)["frames_in_memory"] == 16
        again = c.post(f"/tours/{tour_id}/ask", json=q).json()
    assert again["topdown"] == first["topdown"]


def test_a_memory_of_another_model_is_rebuilt(tmp_path, tour):
    """test that a memory saved by another model version is rebuilt with the serving model."""
    with TestClient(create_app(make_settings(tmp_path / "data"))) as c:
        tour_id = create_with_parts(c, tour.parts[:1])
        wait_ready(c, tour_id)
        old_model = c.get("/health").json()["model"]
    other = make_settings(tmp_path / "data", random_init_seed=1)
    with TestClient(create_app(other)) as c:
        c.post(f"/tours/{tour_id}/ask", json={"question": "where is my sofa?"})
        assert wait_ready(c, tour_id)["frames_in_memory"] == 16
        info = json.loads((other.data_dir / "tours" / tour_id / "memory.json").read_text())
        assert info["model_version"] == c.get("/health").json()["model"] != old_model


def test_concurrent_asks_are_answered_in_turn_with_the_same_masks(client, tour):
    """test that questions asked from 8 threads at once get the masks they get one by one
    (the inference queue), and that an error in one answer reaches its asker only."""
    from concurrent.futures import ThreadPoolExecutor

    from models.memory import SceneMemory
    from storage.conventions import MapGeometry

    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    qs = [f"where did you {w}see the {c}?" for w in ("", "first ", "last ")
          for c in ("sofa", "bed", "chair", "table")]  # fmt: skip
    alone = [_ask(client, tour_id, question=q)["topdown"]["png_base64"] for q in qs]
    with ThreadPoolExecutor(8) as pool:
        together = list(pool.map(lambda q: _ask(client, tour_id, question=q), qs))
    assert [a["topdown"]["png_base64"] for a in together] == alone
    answers = client.app.state.ctx.answers
    empty = SceneMemory.create(8, MapGeometry(0.0, 0.0, 0.02, 0, 0), 256)
    with ThreadPoolExecutor(2) as pool:
        bad = pool.submit(answers.answer, empty, qs[0])
        good = pool.submit(lambda: _ask(client, tour_id, question=qs[1]))
        with pytest.raises(ValueError, match="empty"):
            bad.result()
        assert good.result()["topdown"]["png_base64"] == alone[1]


def _wait_until(cond, timeout_s: float = 30.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.02)
    return True


def test_a_published_memory_is_prepared_for_questions_while_idle(client, tour):
    """test that once a tour's ingest has caught up, the inference thread prepares what all
    questions about its memory share, without a question; that a question then answers as on
    a memory it prepares itself; and that the memory prepared is the one published by its
    turn (none: nothing)."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    ctx = client.app.state.ctx
    state = ctx.memories.snapshot(tour_id).state
    assert _wait_until(lambda: bool(state.cache)), "the published memory was not prepared"
    q = "where did you first see the sofa?"
    fresh = state.copy()  # the same memory, nothing kept
    assert not fresh.cache
    np.testing.assert_array_equal(ctx.answers.answer(state, q), ctx.answers.answer(fresh, q))
    gone, latest = state.copy(), state.copy()
    ctx.answers.warm("a", lambda: None)  # its tour has no memory by its turn
    ctx.answers.warm("b", lambda: latest)
    assert _wait_until(lambda: bool(latest.cache))
    assert not gone.cache


def test_memories_are_prepared_only_in_quiet_spells_and_the_latest_of_a_tour(client, tour):
    """test that a memory waits to be prepared while questions keep coming (here: no quiet
    spell of an hour), that asking again for the same tour replaces its first request, and
    that once questions stop for the quiet spell the waiting tours are prepared in order."""
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    ctx = client.app.state.ctx
    answers, state = ctx.answers, ctx.memories.snapshot(tour_id).state
    q = "where did you see the sofa?"
    answers.quiet_s = 3600.0
    answers.answer(state, q)  # a question just now: no quiet spell for an hour
    older, newer, other = state.copy(), state.copy(), state.copy()
    calls: list[str] = []

    def latest(key: str, mem):
        return lambda: calls.append(key) or mem

    answers.warm("tour-a", latest("a-older", older))
    answers.warm("tour-a", latest("a-newer", newer))  # replaces the first
    answers.warm("tour-b", latest("b", other))
    answers.answer(state, q)  # answered at once, ahead of the memories waiting
    assert not (older.cache or newer.cache or other.cache) and not calls
    answers.quiet_s = 0.0
    answers.warm("tour-c", latest("c", state.copy()))  # wakes the thread
    assert _wait_until(lambda: len(calls) == 3)
    assert calls == ["a-newer", "b", "c"]
    assert newer.cache and other.cache and not older.cache


@pytest.mark.skipif(not hasattr(os, "getpriority"), reason="thread priorities: Linux")
def test_the_inference_thread_keeps_the_normal_priority_beside_niced_ingest(client, tour):
    """test that the thread answering questions runs at the process's priority, not at the
    ingest workers' lower one, also when an ingest (which asks for its memory to be prepared)
    comes before any question: Linux threads inherit their creator's nice value."""
    assert client.app.state.settings.ingest_nice > 0
    tour_id = create_with_parts(client, tour.parts[:1])
    wait_ready(client, tour_id)
    _ask(client, tour_id, question="where did you see the sofa?")
    answers = client.app.state.ctx.answers._thread
    assert answers is not None and answers.native_id is not None
    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    assert os.getpriority(os.PRIO_PROCESS, answers.native_id) == base
