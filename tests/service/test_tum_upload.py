"""POST /tours with a zipped TUM RGB-D sequence: imported to part 1; hostile archives refused."""

from __future__ import annotations

import io
import json
import zipfile
from pathlib import Path

from storage.tourfile import read_frames
from tests.service._helpers import wait_ready
from tests.storage.test_tum import write_tum

ZIP = {"content-type": "application/zip"}


def _zip(folder: Path) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        for p in sorted(folder.rglob("*")):
            if p.is_file():
                zf.write(p, f"seq/{p.relative_to(folder)}")
    return buf.getvalue()


def test_a_zipped_tum_sequence_becomes_a_tour(client, tour, tmp_path) -> None:
    frames = list(read_frames(tour.parts[0]))
    write_tum(frames, tmp_path / "seq")
    i = frames[0].intr
    params = {"camera": f"{i.fx},{i.fy},{i.cx},{i.cy}", "every": "1", "blur_threshold": "0",
              "erode_px": "0"}  # fmt: skip
    r = client.post("/tours", params=params, content=_zip(tmp_path / "seq"), headers=ZIP)
    assert r.status_code == 201, r.text
    summary = json.loads(r.headers["x-emqa-import"])
    assert summary["kept"] == len(frames) == r.json()["frames"]
    assert wait_ready(client, r.json()["id"])["frames_in_memory"] == len(frames)
    # the defaults (every 10th frame) keep fewer
    r = client.post("/tours", params={**params, "every": "10"}, content=_zip(tmp_path / "seq"),
                    headers=ZIP)  # fmt: skip
    assert r.status_code == 201 and r.json()["frames"] == -(-len(frames) // 10)


def test_bad_archives_are_refused_and_leave_nothing(client, tour, tmp_path) -> None:
    before = client.get("/tours").json()["total"]
    slip = io.BytesIO()
    with zipfile.ZipFile(slip, "w") as zf:
        zf.writestr("../../evil.txt", "x")
    empty = io.BytesIO()
    with zipfile.ZipFile(empty, "w") as zf:
        zf.writestr("readme.txt", "no sequence here")
    cases = [(slip.getvalue(), "outside the archive"), (b"PK\x03\x04 not really", "zip"),
             (empty.getvalue(), "rgb.txt")]  # fmt: skip
    for body, words in cases:
        r = client.post("/tours", content=body, headers=ZIP)
        assert r.status_code == 422 and words in r.json()["message"], r.text
    frames = list(read_frames(tour.parts[0]))[:5]
    write_tum(frames, tmp_path / "seq")
    r = client.post("/tours", params={"camera": "fr9"}, content=_zip(tmp_path / "seq"), headers=ZIP)
    assert r.status_code == 422 and "camera" in r.json()["message"]
    r = client.post("/tours", params={"max_dt": "0.001", "blur_threshold": "0"},
                    content=_zip(tmp_path / "seq"), headers=ZIP)  # fmt: skip
    assert r.status_code == 422 and "kept no frame" in r.json()["message"]
    assert client.get("/tours").json()["total"] == before
    assert not (tmp_path.parent / "evil.txt").exists()
