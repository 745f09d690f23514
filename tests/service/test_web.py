"""The web page in a real browser: Debian's headless Chromium driven by Playwright uploads a
generated tour through the page, waits for the memory, asks a question and checks that the
answer overlay and the frame thumbnails appear (the same as the API answers). Screenshots of
each step go to $EMQA_SCREENSHOTS (docs/img for the docs), else to the test's tmp dir."""

from __future__ import annotations

import os
import zipfile
from pathlib import Path

import pytest

from service.settings import DEFAULT_WEIGHTS_DIR
from sim.world import WorldConfig, write_tour
from storage.tourfile import read_frames, read_ground_truth
from tests.service.test_e2e import serve
from tests.storage.test_tum import write_tum

CHROMIUM = Path("/usr/bin/chromium")
FLAGS = [
    "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]  # fmt: skip


def _need_browser():
    if not CHROMIUM.exists():
        if os.environ.get("CI"):
            pytest.fail(f"{CHROMIUM} missing: .ci/install installs Debian's chromium")
        pytest.skip(f"no {CHROMIUM} (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if os.environ.get("CI"):
            raise
        pytest.skip("playwright not installed (pip install -e '.[dev]')")
    return sync_playwright


@pytest.mark.slow
def test_upload_ask_and_see_the_answer_in_the_browser(tmp_path: Path) -> None:
    sync_playwright = _need_browser()
    shots = Path(os.environ.get("EMQA_SCREENSHOTS", tmp_path / "shots"))
    shots.mkdir(parents=True, exist_ok=True)
    tour = tmp_path / "walk.mcap"
    write_tour(7, tour, "test", WorldConfig(), max_frames=150)
    gt = read_ground_truth(tour)
    assert gt is not None and gt.questions
    server = serve(tmp_path / "data", DEFAULT_WEIGHTS_DIR, threshold=None)
    with server as api, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(str(api.base_url))
        page.set_input_files("#file", str(tour))
        page.wait_for_selector("#tours li", timeout=60_000)
        page.screenshot(path=shots / "web-1-uploaded.png")
        page.wait_for_function("document.body.dataset.tourStatus === 'ready'", timeout=180_000)
        page.wait_for_function("document.getElementById('map').naturalWidth > 0")
        page.screenshot(path=shots / "web-2-memory.png")

        # the question whose answer the API draws largest, so that there is something to see
        tid = api.get("/tours").json()["tours"][0]["id"]
        best = None
        for q in gt.questions:
            a = api.post(f"/tours/{tid}/ask", json={"question": q["question"],
                                                    "output": "egocentric"}).json()  # fmt: skip
            area = sum(r["area_m2"] for r in a["instances"])
            if a["egocentric"] and (best is None or area > best[0]):
                best = (area, q["question"], a)
        assert best is not None, "no ground-truth question has an answer in view"
        _, question, expect = best

        page.fill("#question", question)
        page.click("#ask-button")
        page.wait_for_selector("#answer:not([hidden])", timeout=60_000)
        page.wait_for_function("document.getElementById('thumbs').dataset.count !== undefined")
        cells = int(page.get_attribute("#answer", "data-cells"))
        assert cells > 0
        assert page.locator("#instances tbody tr").count() == len(expect["instances"])
        assert page.locator("#thumbs figure").count() == len(expect["egocentric"])
        painted = page.evaluate("""() => {
            const c = document.getElementById('overlay');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n; }""")
        assert painted == cells
        ov = page.locator("#overlay").bounding_box()
        assert ov is not None and ov["width"] > 50
        page.screenshot(path=shots / "web-3-answer.png", full_page=True)  # map, table, thumbnails
        page.click("#thumbs figure >> nth=0")
        page.wait_for_selector("#lightbox:not([hidden])")
        page.screenshot(path=shots / "web-4-frame.png")
        page.click("#lightbox")

        # the export downloads an MCAP file (the key, if any, goes with it)
        with page.expect_download(timeout=60_000) as dl:
            page.click("#export")
        saved = tmp_path / "export.mcap"
        dl.value.save_as(saved)
        assert saved.read_bytes()[:8] == b"\x89MCAP0\r\n"

        # a zipped TUM RGB-D sequence (made from the tour's first frames) through the page
        seq = tmp_path / "tum"
        write_tum(list(read_frames(tour))[:40], seq)
        archive = tmp_path / "sequence.zip"
        with zipfile.ZipFile(archive, "w") as zf:
            for f in sorted(seq.rglob("*")):
                if f.is_file():
                    zf.write(f, f"seq/{f.relative_to(seq)}")
        page.set_input_files("#file", str(archive))
        page.wait_for_function("document.querySelectorAll('#tours li').length === 2",
                               timeout=60_000)  # fmt: skip
        page.wait_for_function("document.body.dataset.tourStatus === 'ready'", timeout=120_000)
        assert "imported 4 frames" in page.inner_text("#upload-status")  # every 10th of 40

        # an API error is shown as the API words it
        page.fill("#question", "where did you see the spaceship?")
        page.click("#ask-button")
        page.wait_for_selector("#error:not([hidden])")
        assert "spaceship" in page.inner_text("#error")
        browser.close()
    assert not errors, errors
