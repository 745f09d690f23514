"""The web page shows the answer kinds: a count, the times of a sighting, every object's mask,
the rooms (the real server in a subprocess with the tiny untrained models, a headless Chromium)."""

from __future__ import annotations

from pathlib import Path

from tests.service.test_e2e import serve
from tests.service.test_web import CHROMIUM, FLAGS, _need_browser


def test_the_page_shows_counts_times_several_objects_and_rooms(tmp_path: Path, tour) -> None:
    """test that the page writes the count, the sightings and the rooms the API gives (the room
    an object is in, or why there is none), and paints the masks of every object of a
    question about several."""
    sync_playwright = _need_browser()
    server = serve(tmp_path / "data", tmp_path / "no-weights")
    with server as api, sync_playwright() as p:
        browser = p.chromium.launch(executable_path=str(CHROMIUM), args=FLAGS, headless=True)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        page.goto(str(api.base_url))
        page.set_input_files("#file", str(tour.parts[0]))
        page.wait_for_function("document.body.dataset.tourStatus === 'ready'", timeout=120_000)
        tid = api.get("/tours").json()["tours"][0]["id"]

        def ask(question: str, title: str) -> dict:
            page.fill("#question", question)
            page.click("#ask-button")
            page.wait_for_function(
                "t => document.getElementById('answer-title').textContent.startsWith(t)",
                arg=title, timeout=60_000)  # fmt: skip
            return api.post(f"/tours/{tid}/ask", json={"question": question}).json()

        a = ask("how many chairs did you see?", "count (spatial) question about the chair:")
        detail = page.inner_text("#answer-detail")
        assert detail.startswith(f"{a['count']['count']} counted"), detail
        a = ask("when did you last see the sofa?", "when (last) question about the sofa:")
        w = a["when"]
        assert f"last seen at frame {w['answer']['index']}" in page.inner_text("#answer-detail")
        a = ask(
            "where are the table and the chairs?",
            "several (spatial) question about the table and the chair:",
        )
        assert "table:" in page.inner_text("#answer-detail")
        assert "chair:" in page.inner_text("#answer-detail")
        cells = int(page.get_attribute("#answer", "data-cells"))
        painted = page.evaluate("""() => {
            const c = document.getElementById('overlay');
            const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
            let n = 0; for (let i = 3; i < d.length; i += 4) n += d[i] > 0; return n; }""")
        assert painted == cells > 0
        a = ask("which room is the sofa in?", "room_of (spatial) question about the sofa:")
        detail, r = page.inner_text("#answer-detail"), a["rooms"]
        reasons = {"no_rooms": "no room in the map yet", "object_not_found": "not found",
                   "outside_rooms": "in none of the map's rooms"}  # fmt: skip
        if r["reason"] is not None:
            assert reasons[r["reason"]] in detail, (r, detail)
        else:
            assert detail.startswith(f"in {r['rooms'][0]['name']}"), (r, detail)
        browser.close()
    assert not errors, errors
