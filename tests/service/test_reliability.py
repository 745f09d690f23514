"""The reliability suite's parts at CI sizes (the full run: ``emqa reliability``, figures in
docs/reliability.md). Each starts the real server in a subprocess or reads real files."""

from __future__ import annotations

import os
import shutil

import pytest

from service.reliability._tour import Parts, make_parts
from service.settings import DEFAULT_WEIGHTS_DIR
from storage import CRASH_ENV, crash_point


@pytest.fixture(scope="module")
def parts(tmp_path_factory: pytest.TempPathFactory) -> Parts:
    return make_parts(tmp_path_factory.mktemp("reliability-tour"), 24, 3)


def test_crash_points_fire_only_when_the_environment_names_them(monkeypatch):
    """test that a crash point is inert unless EMQA_CRASH_AT names that step (and count)."""
    monkeypatch.delenv(CRASH_ENV, raising=False)
    crash_point("part:fsynced")
    monkeypatch.setenv(CRASH_ENV, "part:renamed")
    crash_point("part:fsynced")
    monkeypatch.setenv(CRASH_ENV, "part:fsynced@1000000")
    crash_point("part:fsynced")  # the first of a million hits: still alive


@pytest.mark.slow
def test_kill_9_during_ingest_loses_no_acknowledged_frame(tmp_path, parts):
    """test that after a SIGKILL at write steps (after the index commit, mid upload chunk,
    after the last memory's save) and at a random time, every acknowledged part is there byte
    for byte, no temporary file is left and resuming gives the memory of an uninterrupted
    ingest."""
    from service.reliability.crash import run_crash

    r = run_crash(tmp_path, parts, quick=True, random_kills=1, say=lambda m: None)
    rows = r["results"]
    assert r["kill_points"] == len(rows) == 4
    assert all(row["killed"] for row in rows), rows
    assert r["lost_frames"] == 0 and r["leftover_temporaries"] == 0, rows
    assert r["memories_equal"] == 4, rows
    assert r["acknowledged_frames"] > 0
    assert all(row["resumed_frames"] == sum(parts.frames) for row in rows)


@pytest.mark.slow
def test_cut_flipped_and_bomb_parts(tmp_path, parts):
    """test that a part cut at every record boundary reads back exactly the messages of its
    complete chunks, that bit flips in chunks never change messages silently, and that
    decompression bombs are refused without inflating."""
    from service.reliability.files import bit_flips, bombs, truncations

    data = parts.paths[0].read_bytes()
    t = truncations(data, random_cuts=20)
    assert t["chunks"] >= 3 and t["mismatches"] == 0
    assert t["recovered_messages"] == t["messages_in_complete_chunks"] > 0
    f = bit_flips(data, 50)
    assert f["silently_changed"] == 0 and f["rejected"] + f["harmless"] == 50
    assert f["rejected"] >= 45
    for name, row in bombs(data, tmp_path, stock_contrast=False).items():
        assert row["outcome"] == "refused", (name, row)
        assert row["peak_rss_growth_mib"] < 64, (name, row)


@pytest.mark.slow
def test_schemathesis_authenticated_finds_no_server_error(tmp_path, parts):
    """test that schemathesis with a tenant's bearer key, drawing ids of real tours, finds no
    5xx and no response off the OpenAPI document, and reaches the ask handler."""
    if shutil.which("schemathesis") is None:
        if os.environ.get("CI"):
            pytest.fail("schemathesis missing: it is in the dev extra")
        pytest.skip("schemathesis not installed")
    from service.reliability.api import run_api

    r = run_api(tmp_path, parts.paths[0], max_examples=int(
        os.environ.get("EMQA_SCHEMATHESIS_EXAMPLES", "8")), tours=6)  # fmt: skip
    assert r["exit_code"] == 0, r["tail"]
    assert r["failures"] == 0 and r["server_errors_in_log"] == 0, r["tail"]
    assert r["cases"] > 100 and r["asks_answered_200"] > 0, r
    assert "401" not in r["server_statuses"], r["server_statuses"]


@pytest.mark.skipif(not (DEFAULT_WEIGHTS_DIR / "pipeline.json").is_file(),
                    reason="no shipped weights")  # fmt: skip
@pytest.mark.slow
def test_32_clients_asking_and_uploading_get_no_errors(tmp_path):
    """test that 32 concurrent clients mixing asks and part uploads against the server with
    the shipped weights get only expected answers (503s honoured through Retry-After)."""
    from service.reliability.load import run_load
    from sim.world import WorldConfig, write_tour

    ask_tour = tmp_path / "ask.mcap"
    write_tour(1001, ask_tour, "test", WorldConfig(), max_frames=16)
    uploads = make_parts(tmp_path / "up", 12, 3, seed=7, config=WorldConfig())
    r = run_load(tmp_path, ask_tour, uploads, clients=32, duration_s=3)
    assert r["errors"] == 0, r["error_samples"]
    assert r["retry_after_missing"] == 0
    assert r["ask"]["n"] > 0 and r["upload"]["n"] > 0, r


@pytest.mark.slow
def test_slow_clients_are_cut_at_the_header_timeout(tmp_path):
    """test that connections sending headers a byte at a time, or nothing, are closed (408)
    at the header timeout while others are served, and that a request whose headers arrive in
    pieces, a kept-alive second request and a slow body after complete headers are handled
    as they should."""
    from service.reliability.slow import run_slow

    r = run_slow(tmp_path, connections=20, timeout_s=1.0)
    assert r["closed"] == r["got_408"] == 20, r
    assert r["closed_after_s_min"] >= 0.9 and r["closed_after_s_max"] < 3.0, r
    assert 0.9 <= r["silent_closed_after_s"] < 3.0, r
    assert r["healthy_request_during_attack_ok"] and r["pieces_served"], r
    assert r["keepalive_slow_second_request_408"], r
    assert r["slow_body_answered"] == "HTTP/1.1 201 Created", r
