"""API keys and tenants: 401 without a valid key, another tenant's tour is a 404 everywhere,
quotas (403) and rate limits (429), and a random two-tenant sequence that never leaks."""

from __future__ import annotations

import json
import random
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import add_key
from tests.service._helpers import MCAP, make_settings, wait_ready


@pytest.fixture
def keyed(tmp_path: Path):
    """A service with tenants alice and bob (and a quota- and rate-limited carol)."""
    keys = tmp_path / "keys.json"
    k = {"alice": add_key(keys, "alice"), "bob": add_key(keys, "bob"),
         "carol": add_key(keys, "carol", max_tours=1, requests_per_s=0.5, burst=3)}  # fmt: skip
    settings = make_settings(tmp_path / "data", keys_file=keys)
    with TestClient(create_app(settings)) as c:
        yield c, {n: {"authorization": f"Bearer {v}"} for n, v in k.items()}, keys, k


def test_keys_are_required_and_stored_only_as_digests(keyed) -> None:
    client, h, keys, raw = keyed
    r = client.get("/tours")
    assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
    r = client.get("/tours", headers={"authorization": "Bearer emqa_not-a-key"})
    assert r.status_code == 401 and "not-a-key" not in r.text
    assert client.get("/tours", headers={"authorization": raw["alice"]}).status_code == 401
    assert client.get("/tours", headers=h["alice"]).status_code == 200
    assert client.get("/health").status_code == 200  # liveness needs no key
    text = keys.read_text()
    assert all(v not in text for v in raw.values())
    assert len(json.loads(text)["tenants"]) == 3


def test_another_tenants_tour_is_not_found_anywhere(keyed, tour) -> None:
    client, h, _, _ = keyed
    tid = client.post("/tours", json={"name": "mine"}, headers=h["alice"]).json()["id"]
    r = client.post(f"/tours/{tid}/frames?part=1", content=tour.parts[0].read_bytes(),
                    headers={**MCAP, **h["alice"]})  # fmt: skip
    assert r.status_code == 201
    assert wait_ready(_Authed(client, h["alice"]), tid)["frames_in_memory"]
    ask = {"question": "where did you see the chair?"}
    bob = h["bob"]
    for method, url, kw in [
        ("GET", f"/tours/{tid}", {}),
        ("POST", f"/tours/{tid}/ask", {"json": ask}),
        ("GET", f"/tours/{tid}/map.png", {}),
        ("GET", f"/tours/{tid}/trajectory.png", {}),
        ("GET", f"/tours/{tid}/frames/0.jpg", {}),
        ("GET", f"/tours/{tid}/tour.mcap", {}),
        ("GET", f"/tours/{tid}/export.mcap", {}),
        ("GET", f"/tours/{tid}/uploads/2", {}),
        ("PATCH", f"/tours/{tid}/uploads/2",
         {"content": b"x", "headers": {"upload-offset": "0", "upload-length": "1", **MCAP}}),
        ("POST", f"/tours/{tid}/frames?part=2", {"content": b"x", "headers": MCAP}),
        ("DELETE", f"/tours/{tid}", {}),
    ]:  # fmt: skip
        headers = {**bob, **kw.pop("headers", {})}
        r = client.request(method, url, headers=headers, **kw)
        assert r.status_code == 404, (method, url, r.status_code, r.text)
        assert r.json()["error"] == "TourNotFound"
    assert client.get("/tours", headers=bob).json()["total"] == 0
    assert client.get(f"/tours/{tid}", headers=h["alice"]).status_code == 200  # still there
    assert client.post(f"/tours/{tid}/ask", json=ask, headers=h["alice"]).status_code == 200


class _Authed:
    """A client that adds one tenant's key (for the shared helpers)."""

    def __init__(self, client: TestClient, headers: dict[str, str]) -> None:
        self.client, self.headers = client, headers

    def get(self, url: str):
        return self.client.get(url, headers=self.headers)


def test_quota_and_rate_limit(keyed) -> None:
    client, h, _, _ = keyed
    carol = h["carol"]
    assert client.post("/tours", json={}, headers=carol).status_code == 201
    r = client.post("/tours", json={}, headers=carol)
    assert r.status_code == 403 and "quota" in r.json()["message"]
    assert client.get("/tours", headers=carol).status_code == 200  # the third of the burst
    r = client.get("/tours", headers=carol)  # the burst of 3 is spent
    assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
    assert client.get("/tours", headers=h["alice"]).status_code == 200  # others unaffected


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_two_tenant_sequences_never_leak(keyed, seed: int) -> None:
    client, h, _, _ = keyed
    rng = random.Random(seed)
    owner: dict[str, str] = {}  # tour id -> tenant
    deleted: set[str] = set()
    for _ in range(40):
        who = rng.choice(["alice", "bob"])
        op = rng.choice(["create", "get", "list", "delete", "map", "upload"])
        ids = sorted(owner) + sorted(deleted)
        tid = rng.choice(ids) if ids else "0123456789abcdef"
        mine = owner.get(tid) == who
        if op == "create":
            r = client.post("/tours", json={"name": f"{who}-{len(owner)}"}, headers=h[who])
            assert r.status_code == 201
            owner[r.json()["id"]] = who
        elif op == "list":
            got = {t["id"] for t in client.get("/tours?limit=100", headers=h[who]).json()["tours"]}
            assert got == {t for t, o in owner.items() if o == who}
        elif op == "get":
            r = client.get(f"/tours/{tid}", headers=h[who])
            assert r.status_code == (200 if mine else 404)
        elif op == "map":
            r = client.get(f"/tours/{tid}/map.png", headers=h[who])
            assert r.status_code == (409 if mine else 404)  # own tours are empty here
        elif op == "upload":
            r = client.get(f"/tours/{tid}/uploads/1", headers=h[who])
            assert r.status_code == (200 if mine else 404)
        else:
            r = client.delete(f"/tours/{tid}", headers=h[who])
            assert r.status_code == (204 if mine else 404)
            if mine:
                del owner[tid]
                deleted.add(tid)
