"""GET /tours/{id}/export.mcap: the recording plus emqa's products, re-read with the plain mcap
reader; the trajectory and frame images; the web page's static files."""

from __future__ import annotations

import base64
import re
from collections import Counter
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader

from service.export import UNSEEN_CLASS
from storage.conventions import CATEGORIES
from storage.tourfile import read_frames
from tests.service._helpers import create_with_parts, wait_ready

PROTO = {"foxglove.Grid": Grid, "foxglove.PosesInFrame": PosesInFrame,
         "foxglove.RawImage": RawImage}  # fmt: skip
QUESTIONS = ["where did you see the chair?", "where did you last see the table?"]
STATIC = Path(__file__).resolve().parents[2] / "service" / "static"


def _png(b64: str) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(base64.b64decode(b64), np.uint8), cv2.IMREAD_UNCHANGED)


def _grid(msg) -> np.ndarray:
    return np.frombuffer(msg.data, np.uint8).reshape(-1, msg.column_count)


def test_export_holds_the_recording_and_the_answers(client, tour, tmp_path: Path) -> None:
    tid = create_with_parts(client, tour.parts)
    info = wait_ready(client, tid)
    answers = {}
    for q in QUESTIONS:
        r = client.post(f"/tours/{tid}/ask", json={"question": q})
        assert r.status_code == 200, r.text
        answers[q] = _png(r.json()["topdown"]["png_base64"]) > 0
    client.post(f"/tours/{tid}/ask", json={"question": QUESTIONS[0]})  # asked twice: one topic
    r = client.get(f"/tours/{tid}/export.mcap")
    assert r.status_code == 200, r.text
    out = tmp_path / "export.mcap"
    out.write_bytes(r.content)

    with open(out, "rb") as f:
        got: dict[str, list] = {}
        meta: dict[str, dict] = {}
        for schema, channel, message in make_reader(f).iter_messages():
            decoded = message.data
            if channel.topic.startswith("/emqa/"):
                assert schema.encoding == channel.message_encoding == "protobuf"
                decoded = PROTO[schema.name].FromString(message.data)
            got.setdefault(channel.topic, []).append((message.log_time, decoded))
            meta[channel.topic] = dict(channel.metadata)
    # the recording, message for message
    original: Counter = Counter()
    for p in tour.parts:
        with open(p, "rb") as f:
            for _s, ch, _m in make_reader(f).iter_messages():
                original[ch.topic] += 1
    for topic, n in original.items():
        assert len(got[topic]) == n, topic
    g = info["map"]
    semantic = _grid(got["/emqa/semantic_map"][0][1])
    observed = _grid(got["/emqa/observed"][0][1]).astype(bool)
    assert semantic.shape == observed.shape == (g["rows"], g["cols"])
    assert observed.any() and (semantic[~observed] == UNSEEN_CLASS).all()
    assert semantic[observed].max() <= len(CATEGORIES)
    grid = got["/emqa/semantic_map"][0][1]
    assert (grid.pose.position.x, grid.pose.position.y) == tuple(g["origin_m"])
    assert grid.cell_size.x == g["cell_m"] and grid.frame_id == "world"
    path = got["/emqa/camera_path"][0][1]
    assert len(path.poses) == info["frames"]
    frames = [f for p in tour.parts for f in read_frames(p)]
    np.testing.assert_allclose([path.poses[0].position.x, path.poses[0].position.y],
                               frames[0].c2w[:2, 3], atol=1e-9)  # fmt: skip
    stamps = {f.stamp_ns for f in frames}
    for k, q in enumerate(QUESTIONS):
        topdown = got[f"/emqa/answers/{k}/topdown"]
        assert meta[f"/emqa/answers/{k}/topdown"]["question"] == q
        np.testing.assert_array_equal(_grid(topdown[0][1]) > 0, answers[q])
        masks = got[f"/emqa/answers/{k}/mask"]
        assert masks, "the answer is in view somewhere"
        for t, img in masks:
            assert t in stamps and img.encoding == "mono8" and img.frame_id == "camera"
            assert (img.width, img.height) == (frames[0].rgb.shape[1], frames[0].rgb.shape[0])
    assert "/emqa/answers/2/topdown" not in got


def test_trajectory_frames_and_bare_map(client, tour) -> None:
    tid = create_with_parts(client, tour.parts)
    info = wait_ready(client, tid)
    g = info["map"]
    bare = cv2.imdecode(np.frombuffer(client.get(f"/tours/{tid}/map.png?legend=false").content,
                                      np.uint8), cv2.IMREAD_COLOR)  # fmt: skip
    assert bare.shape[:2] == (g["rows"], g["cols"])
    r = client.get(f"/tours/{tid}/trajectory.png")
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    traj = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)
    assert traj.shape == bare.shape and (traj != bare).any()  # the path is drawn
    first = next(read_frames(tour.parts[0]))
    r = client.get(f"/tours/{tid}/frames/0.jpg")
    assert r.status_code == 200 and r.headers["content-type"] == "image/jpeg"
    img = cv2.imdecode(np.frombuffer(r.content, np.uint8), cv2.IMREAD_COLOR)[..., ::-1]
    assert img.shape == first.rgb.shape
    assert np.abs(img.astype(int) - first.rgb).mean() < 8  # JPEG of the same picture
    n = info["frames"]
    assert client.get(f"/tours/{tid}/frames/{n}.jpg").status_code == 422
    assert client.get(f"/tours/{tid}/frames/-1.jpg").status_code == 422
    assert client.get("/tours/0123456789abcdef/frames/0.jpg").status_code == 404


def test_the_page_is_served_and_knows_the_categories(client) -> None:
    r = client.get("/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert '<script src="/static/app.js">' in r.text
    js = client.get("/static/app.js")
    assert js.status_code == 200
    listed = re.search(r"const CATEGORIES = \[(.*?)\];", js.text, re.S).group(1)
    assert re.findall(r'"(\w+)"', listed) == list(CATEGORIES)
    assert client.get("/static/style.css").status_code == 200
    assert client.get("/static/../settings.py").status_code == 404
    assert (STATIC / "index.html").exists()


def test_the_cli_export_writes_the_same_topics(client, tour, settings, tmp_path: Path) -> None:
    from service.cli import main

    tid = create_with_parts(client, tour.parts)
    wait_ready(client, tid)
    client.post(f"/tours/{tid}/ask", json={"question": QUESTIONS[0]})
    out = tmp_path / "cli.mcap"
    args = ["export", "--data-dir", str(settings.data_dir), "--tour", tid, "--out", str(out),
            "--weights-dir", str(settings.weights_dir), "--allow-untrained",
            "--question", QUESTIONS[1]]  # fmt: skip
    assert main(args) == 0
    with open(out, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    assert {"/emqa/semantic_map", "/emqa/answers/0/topdown", "/emqa/answers/1/topdown"} <= topics
    assert main([*args[:4], "fedcba9876543210", *args[5:]]) == 2  # unknown tour
    assert main([*args[:-1], "where did you see the spaceship?"]) == 2
    assert main(["export", "--data-dir", str(tmp_path / "nothing"), "--tour", tid,
                 "--out", str(out)]) == 2  # fmt: skip
