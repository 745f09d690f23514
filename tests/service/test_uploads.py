"""Resumable uploads (PATCH /tours/{id}/uploads/{part}): byte ranges, offsets, completion."""

from __future__ import annotations

from pathlib import Path

from tests.service._helpers import wait_ready

OCTETS = {"content-type": "application/offset+octet-stream"}


def _patch(client, tour_id: str, part: int, data: bytes, offset: int, length: int):
    headers = {**OCTETS, "upload-offset": str(offset), "upload-length": str(length)}
    return client.patch(f"/tours/{tour_id}/uploads/{part}", content=data, headers=headers)


def _new(client) -> str:
    return client.post("/tours", json={"name": "upload"}).json()["id"]


def test_chunks_store_the_part_as_one_post_would(client, tour) -> None:
    data = tour.parts[0].read_bytes()
    tid = _new(client)
    assert client.get(f"/tours/{tid}/uploads/1").json() == {
        "part": 1, "offset": 0, "length": None, "complete": False, "ack": None}  # fmt: skip
    step = len(data) // 3 + 1
    for lo in range(0, len(data), step):
        r = _patch(client, tid, 1, data[lo : lo + step], lo, len(data))
        done = lo + step >= len(data)
        assert r.status_code == (201 if done else 200), r.text
        body = r.json()
        assert body["offset"] == min(lo + step, len(data)) == int(r.headers["upload-offset"])
        assert body["complete"] is done
    ack = body["ack"]
    assert ack["part"] == 1 and ack["created"] and ack["frames"] > 0
    assert wait_ready(client, tid)["frames_in_memory"] == ack["frames"]
    st = client.get(f"/tours/{tid}/uploads/1").json()
    assert st["complete"] and st["offset"] == st["length"] == len(data)
    assert not list((Path(client.app.state.settings.data_dir) / "tours" / tid).glob("uploads/*"))


def test_a_wrong_offset_is_refused_with_the_servers_offset(client, tour) -> None:
    data = tour.parts[0].read_bytes()
    tid = _new(client)
    assert _patch(client, tid, 1, data[:1000], 0, len(data)).status_code == 200
    r = _patch(client, tid, 1, data[2000:3000], 2000, len(data))  # a gap
    assert r.status_code == 409
    assert r.json()["detail"] == {"offset": 1000} and r.headers["upload-offset"] == "1000"
    assert "send from 1000" in r.json()["message"]
    r = _patch(client, tid, 1, data[:1000], 0, len(data))  # a chunk sent twice
    assert r.status_code == 409 and r.json()["detail"] == {"offset": 1000}
    r = _patch(client, tid, 1, data[1000:2000], 1000, len(data) + 1)  # another length
    assert r.status_code == 409 and "Upload-Length" in r.json()["message"]
    # resuming from the server's offset completes the part
    r = _patch(client, tid, 1, data[1000:], 1000, len(data))
    assert r.status_code == 201 and r.json()["complete"]


def test_bad_headers_sizes_and_files(client, tour, settings) -> None:
    tid = _new(client)
    r = client.patch(f"/tours/{tid}/uploads/1", content=b"abc", headers=OCTETS)
    assert r.status_code == 400 and "Upload-Length" in r.json()["message"]
    r = _patch(client, tid, 1, b"abc", 0, settings.max_part_bytes + 1)
    assert r.status_code == 413
    r = _patch(client, tid, 1, b"abcdef", 0, 3)  # runs past the length
    assert r.status_code == 409 and "past Upload-Length 3" in r.json()["message"]
    r = _patch(client, tid, 2, b"abc", 0, 3)  # part 2 before part 1
    assert r.status_code == 409
    r = client.patch(f"/tours/{tid}/uploads/1", content=b"abc",
                     headers={"content-type": "text/plain", "upload-offset": "0",
                              "upload-length": "3"})  # fmt: skip
    assert r.status_code == 415
    assert _patch(client, "0123456789abcdef", 1, b"abc", 0, 3).status_code == 404
    # a complete upload that is no MCAP: refused as a POST would be, and the upload is gone
    junk = b"not an mcap file at all"
    r = _patch(client, tid, 1, junk, 0, len(junk))
    assert r.status_code == 422, r.text
    assert client.get(f"/tours/{tid}/uploads/1").json()["offset"] == 0
    assert client.get(f"/tours/{tid}").json()["parts"] == 0
