"""Tenants: API keys (bearer tokens), per-tenant rate limits and quotas.

Without a keys file the service runs in the embedded single-user mode: every request is the
tenant ``local`` (logged at start-up). With one, a request needs ``Authorization: Bearer KEY``
for a key in the file; the file holds only SHA-256 digests of the keys (keys are 256-bit random
tokens, so a fast digest is enough), compared in constant time against every tenant's; keys are
never logged. ``emqa keys add`` makes a key, prints it once and stores its digest.

Keys file (JSON)::

    {"tenants": [{"name": "alice", "key_sha256": "<64 hex>", "max_tours": 100,
                  "max_bytes": 10737418240, "requests_per_s": 20, "burst": 40}]}
"""

from __future__ import annotations

import hashlib
import hmac
import json
import re
import secrets
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from service.errors import RateLimited, Unauthorized
from storage.tours import LOCAL_TENANT

__all__ = ["KeyRing", "RateLimiter", "Tenant", "add_key", "new_key"]

_NAME = re.compile(r"^[a-z0-9][a-z0-9_-]{0,62}$")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


@dataclass(frozen=True)
class Tenant:
    name: str
    key_sha256: str = ""
    max_tours: int = 1000
    max_bytes: int = 100 << 30
    requests_per_s: float = 50.0
    burst: int = 100


def _digest(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8", "surrogateescape")).hexdigest()


def new_key() -> str:
    """A fresh API key: 256 random bits, URL-safe."""
    return "emqa_" + secrets.token_urlsafe(32)


class KeyRing:
    """The tenants of a keys file, or the single local tenant (``path`` None)."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        self.tenants: list[Tenant] = []
        if path is None:
            self.local: Tenant | None = Tenant(LOCAL_TENANT, max_tours=1 << 30, max_bytes=1 << 60,
                                               requests_per_s=1e9, burst=1 << 30)  # fmt: skip
            return
        self.local = None
        try:
            raw = json.loads(Path(path).read_text())
            tenants = [Tenant(**t) for t in raw["tenants"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"keys file {path}: {type(e).__name__}: {e}") from None
        names = [t.name for t in tenants]
        for t in tenants:
            if not _NAME.match(t.name) or t.name == LOCAL_TENANT:
                raise ValueError(f"keys file {path}: bad tenant name {t.name!r}")
            if not _HEX64.match(t.key_sha256):
                raise ValueError(f"keys file {path}: tenant {t.name!r} needs a 64-hex key_sha256")
        if len(set(names)) != len(names):
            raise ValueError(f"keys file {path}: a tenant is listed twice")
        self.tenants = tenants

    @property
    def single_user(self) -> bool:
        return self.local is not None

    def authenticate(self, authorization: str | None) -> Tenant:
        """The tenant of an ``Authorization`` header; Unauthorized (401) otherwise."""
        if self.local is not None:
            return self.local
        if not authorization or not authorization.startswith("Bearer "):
            raise Unauthorized("send 'Authorization: Bearer <API key>'")
        digest = _digest(authorization[len("Bearer ") :].strip())
        found = None
        for t in self.tenants:  # every digest compared, in constant time each
            if hmac.compare_digest(digest, t.key_sha256):
                found = t
        if found is None:
            raise Unauthorized("the API key is not valid")
        return found


class RateLimiter:
    """A token bucket per tenant: ``requests_per_s`` refill, ``burst`` capacity."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._buckets: dict[str, tuple[float, float]] = {}

    def take(self, tenant: Tenant) -> None:
        now = time.monotonic()
        with self._lock:
            tokens, last = self._buckets.get(tenant.name, (float(tenant.burst), now))
            tokens = min(float(tenant.burst), tokens + (now - last) * tenant.requests_per_s)
            if tokens < 1.0:
                wait = (1.0 - tokens) / tenant.requests_per_s
                self._buckets[tenant.name] = (tokens, now)
                raise RateLimited(tenant.name, wait)
            self._buckets[tenant.name] = (tokens - 1.0, now)


def add_key(path: Path, name: str, **limits: float) -> str:
    """Add a tenant with a new key to the keys file (created if missing); returns the key,
    which is stored only as its digest."""
    if not _NAME.match(name) or name == LOCAL_TENANT:
        raise ValueError(f"tenant names are lowercase letters, digits, '-' and '_': {name!r}")
    data = json.loads(path.read_text()) if path.exists() else {"tenants": []}
    if any(t["name"] == name for t in data["tenants"]):
        raise ValueError(f"tenant {name!r} is already in {path}")
    key = new_key()
    data["tenants"].append(asdict(Tenant(name, _digest(key), **limits)))  # type: ignore[arg-type]
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.chmod(0o600)
    tmp.replace(path)
    return key
