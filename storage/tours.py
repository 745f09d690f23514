"""The tour store: MCAP parts under a data directory and a small SQLite index.

Layout::

    data_dir/index.sqlite3                    tours, parts, frame stamps (WAL, synchronous=FULL)
    data_dir/tours/<id>/parts/000001.mcap     each acknowledged part, as received
    data_dir/tours/<id>/memory-*.safetensors  the memory (``storage.memories``)

A part is written to a temporary file beside its final name, validated, fsynced, renamed and its
directory fsynced before its row is committed; only then is it acknowledged. Parts are numbered
from 1 without gaps; sending a stored part again with the same bytes changes nothing.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import re
import secrets
import shutil
import sqlite3
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path

import numpy as np

from storage._checks import ConventionCheck
from storage._durable import commit, fsync_dir
from storage._faults import crash_point
from storage._up import DepthEvidence, up_rotation
from storage.exceptions import (
    InvalidTour,
    PartConflict,
    PartOutOfOrder,
    SourceConflict,
    TourNotFound,
)
from storage.sources import OWN_ROLES, Roles, SourceOptions, Up, discover
from storage.tourfile import TourFrame, read_frames

__all__ = [
    "TOUR_ID_PATTERN",
    "PartRecord",
    "PartScan",
    "TourRecord",
    "TourStatus",
    "TourStore",
    "scan_part",
    "sha256_file",
]

TOUR_ID_PATTERN = r"^[0-9a-f]{16}$"
_TOUR_ID = re.compile(TOUR_ID_PATTERN)

_SCHEMA = """
CREATE TABLE IF NOT EXISTS tours (
    id TEXT PRIMARY KEY,
    name TEXT,
    created_ns INTEGER NOT NULL,
    parts INTEGER NOT NULL DEFAULT 0,
    frames INTEGER NOT NULL DEFAULT 0,
    last_stamp_ns INTEGER,
    parts_in_memory INTEGER NOT NULL DEFAULT 0,
    frames_in_memory INTEGER NOT NULL DEFAULT 0,
    last_error TEXT,
    tenant TEXT NOT NULL DEFAULT 'local',
    source TEXT,
    damaged TEXT
);
CREATE TABLE IF NOT EXISTS parts (
    tour_id TEXT NOT NULL REFERENCES tours(id) ON DELETE CASCADE,
    part INTEGER NOT NULL,
    sha256 TEXT NOT NULL,
    bytes INTEGER NOT NULL,
    frames INTEGER NOT NULL,
    first_frame INTEGER NOT NULL,
    first_stamp_ns INTEGER NOT NULL,
    last_stamp_ns INTEGER NOT NULL,
    PRIMARY KEY (tour_id, part)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS frames (
    tour_id TEXT NOT NULL REFERENCES tours(id) ON DELETE CASCADE,
    idx INTEGER NOT NULL,
    stamp_ns INTEGER NOT NULL,
    x REAL, y REAL, z REAL,
    PRIMARY KEY (tour_id, idx)
) WITHOUT ROWID;
CREATE TABLE IF NOT EXISTS questions (
    tour_id TEXT NOT NULL REFERENCES tours(id) ON DELETE CASCADE,
    question TEXT NOT NULL,
    asked_ns INTEGER NOT NULL,
    PRIMARY KEY (tour_id, question)
) WITHOUT ROWID;
"""


class TourStatus(StrEnum):
    EMPTY = "empty"  # no part yet
    INGESTING = "ingesting"  # parts stored that the memory does not hold yet
    READY = "ready"  # the memory holds every stored part
    FAILED = "failed"  # ingesting a stored part failed (see last_error)
    DAMAGED = "damaged"  # a stored part is missing or changed on disk (found at start-up)


LOCAL_TENANT = "local"  # the embedded single-user mode's tenant


@dataclass(frozen=True)
class TourRecord:
    id: str
    name: str | None
    created_ns: int
    parts: int
    frames: int
    last_stamp_ns: int | None
    parts_in_memory: int
    frames_in_memory: int
    last_error: str | None
    tenant: str = LOCAL_TENANT
    damaged: str | None = None  # why, when start-up found a stored part missing or changed

    @property
    def status(self) -> TourStatus:
        if self.damaged:
            return TourStatus.DAMAGED
        if self.parts == 0:
            return TourStatus.EMPTY
        if self.parts_in_memory >= self.parts:
            return TourStatus.READY
        return TourStatus.FAILED if self.last_error else TourStatus.INGESTING


@dataclass(frozen=True)
class PartRecord:
    tour_id: str
    part: int
    sha256: str
    bytes: int
    frames: int
    first_frame: int  # tour-wide index of the part's first frame
    first_stamp_ns: int
    last_stamp_ns: int


@dataclass(frozen=True)
class PartScan:
    """What validating a part found: the stamps of its frames and their camera positions
    (world x, y, z in metres), in order."""

    stamps_ns: list[int]
    positions: list[tuple[float, float, float]] | None = None
    roles: Roles | None = None  # how the part was read (with the up rotation found)


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(1 << 20):
            h.update(block)
    return h.hexdigest()


def scan_part(
    path: Path, *, tolerance_s: float = 0.02, max_pose_gap_s: float = 0.1,
    max_pixels: int = 4096 * 4096, max_frames: int = 1 << 30,
    source: SourceOptions | Roles | None = None,
) -> PartScan:  # fmt: skip
    """Read every frame of a part strictly (CRCs checked, any unusable frame refused, images
    decoded, at most ``max_pixels`` an image and ``max_frames`` in all) and check its
    conventions (``storage._checks``); InvalidTour names the first problem.

    ``source``: how to read it: the ``Roles`` a tour keeps, or options to ``discover`` them
    (then the up rotation is found here, from these frames, and returned in ``roles``).
    """
    roles = source if isinstance(source, Roles) else discover(path, source)
    fixed = isinstance(source, Roles)
    read_as = roles.with_rotation(np.eye(3))  # the rotation applies to the positions below
    stamps: list[int] = []
    positions: list[tuple[float, float, float]] = []
    check = ConventionCheck()
    c2ws: list[np.ndarray] = []
    depth = DepthEvidence()  # a sample of the frames' depth, for up=auto
    static: dict[tuple[str, str], dict] = {}
    for frame in read_frames(
        path, strict=True, tolerance_s=tolerance_s, max_pose_gap_s=max_pose_gap_s, roles=read_as,
        static_out=static,
    ):  # fmt: skip
        if frame.intr.width * frame.intr.height > max_pixels:
            raise InvalidTour(f"frame {len(stamps)} is {frame.intr.width}x{frame.intr.height}: "
                              f"more than the {max_pixels} pixels allowed")  # fmt: skip
        if len(stamps) >= max_frames:
            raise InvalidTour(f"the part holds more than the {max_frames} frames allowed")
        if stamps and frame.stamp_ns <= stamps[-1]:
            raise InvalidTour(f"two colour frames at {frame.stamp_ns} ns; stamps must increase")
        stamps.append(frame.stamp_ns)
        check.add(frame.rgb, frame.depth_m, frame.intr, frame.c2w)
        c2ws.append(frame.c2w)
        if roles.up is Up.AUTO and not fixed:
            depth.offer(frame.depth_m, frame.intr, frame.c2w)
    problems = check.problems()
    if problems:
        raise InvalidTour("; ".join(problems))
    if not fixed:
        roles = roles.with_rotation(up_rotation(roles.up, c2ws, depth))
        kept = tuple(
            (
                p,
                c,
                tuple(float(v) for v in m["translation"]),
                tuple(float(v) for v in m["rotation"]),
            )
            for (p, c), m in sorted(static.items())
        )
        roles = dataclasses.replace(roles, static_transforms=kept)
    rot = roles.rotation
    for c2w in c2ws:
        x, y, z = (float(v) for v in rot @ c2w[:3, 3])
        positions.append((x, y, z))
    return PartScan(stamps, positions, roles)


def _source_json(opts: SourceOptions | None, roles: Roles | None) -> str:
    o = None if opts is None else opts.to_dict()
    r = None if roles is None else json.loads(roles.to_json())
    return json.dumps({"options": o, "roles": r})


def _record(row: sqlite3.Row) -> TourRecord:
    return TourRecord(
        row["id"], row["name"], row["created_ns"], row["parts"], row["frames"],
        row["last_stamp_ns"], row["parts_in_memory"], row["frames_in_memory"], row["last_error"],
        row["tenant"], row["damaged"],
    )  # fmt: skip


def _part(row: sqlite3.Row) -> PartRecord:
    return PartRecord(
        row["tour_id"], row["part"], row["sha256"], row["bytes"], row["frames"],
        row["first_frame"], row["first_stamp_ns"], row["last_stamp_ns"],
    )  # fmt: skip


class TourStore:
    """Tours and their parts under ``data_dir`` (see the module docstring). Thread-safe."""

    def __init__(self, data_dir: Path) -> None:
        self.root = Path(data_dir)
        self.tours_dir = self.root / "tours"
        self.tours_dir.mkdir(parents=True, exist_ok=True)
        self._db = sqlite3.connect(
            self.root / "index.sqlite3", check_same_thread=False, isolation_level=None
        )
        self._db.row_factory = sqlite3.Row
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=FULL")
        self._db.execute("PRAGMA foreign_keys=ON")
        self._db.executescript(_SCHEMA)
        cols = {r["name"] for r in self._db.execute("PRAGMA table_info(frames)")}
        for c in ("x", "y", "z"):  # an index made before camera positions were kept
            if c not in cols:
                self._db.execute(f"ALTER TABLE frames ADD COLUMN {c} REAL")
        tour_cols = {r["name"] for r in self._db.execute("PRAGMA table_info(tours)")}
        if "tenant" not in tour_cols:  # an index made before tenants
            self._db.execute(
                f"ALTER TABLE tours ADD COLUMN tenant TEXT NOT NULL DEFAULT '{LOCAL_TENANT}'"
            )
        if "source" not in tour_cols:  # an index made before foreign recordings
            self._db.execute("ALTER TABLE tours ADD COLUMN source TEXT")
        if "damaged" not in tour_cols:  # an index made before start-up checks
            self._db.execute("ALTER TABLE tours ADD COLUMN damaged TEXT")
        self._lock = threading.RLock()
        self._append_locks: dict[str, threading.Lock] = {}

    def close(self) -> None:
        with self._lock:
            self._db.close()

    @contextlib.contextmanager
    def _tx(self) -> Iterator[sqlite3.Connection]:
        with self._lock:
            self._db.execute("BEGIN IMMEDIATE")
            try:
                yield self._db
            except BaseException:
                self._db.execute("ROLLBACK")
                raise
            self._db.execute("COMMIT")

    def _query(self, sql: str, args: tuple = ()) -> list[sqlite3.Row]:
        with self._lock:
            return self._db.execute(sql, args).fetchall()

    # -- tours ----------------------------------------------------------------------------
    def tour_dir(self, tour_id: str) -> Path:
        if not _TOUR_ID.match(tour_id):  # never build a path from an unchecked id
            raise TourNotFound(tour_id)
        return self.tours_dir / tour_id

    def create(self, name: str | None = None, tenant: str = LOCAL_TENANT) -> TourRecord:
        tour_id = secrets.token_hex(8)
        parts = self.tour_dir(tour_id) / "parts"
        parts.mkdir(parents=True)
        fsync_dir(parts.parent)
        fsync_dir(self.tours_dir)
        with self._tx() as db:
            db.execute(
                "INSERT INTO tours (id, name, created_ns, tenant) VALUES (?, ?, ?, ?)",
                (tour_id, name, time.time_ns(), tenant),
            )
        return self.get(tour_id)

    def get(self, tour_id: str) -> TourRecord:
        rows = self._query("SELECT * FROM tours WHERE id = ?", (tour_id,))
        if not rows:
            raise TourNotFound(tour_id)
        return _record(rows[0])

    def owned(self, tour_id: str, tenant: str) -> TourRecord:
        """The tour if it belongs to ``tenant``; TourNotFound otherwise (another tenant's tour
        is indistinguishable from none)."""
        rec = self.get(tour_id)
        if rec.tenant != tenant:
            raise TourNotFound(tour_id)
        return rec

    def page(
        self, offset: int = 0, limit: int = 50, tenant: str | None = None
    ) -> tuple[list[TourRecord], int]:
        """A page of tours (of ``tenant``, or all), oldest first, and their number."""
        where, args = ("WHERE tenant = ?", (tenant,)) if tenant is not None else ("", ())
        rows = self._query(
            f"SELECT * FROM tours {where} ORDER BY created_ns, id LIMIT ? OFFSET ?",
            (*args, limit, offset),
        )
        total = self._query(f"SELECT COUNT(*) AS n FROM tours {where}", args)[0]["n"]
        return [_record(r) for r in rows], int(total)

    def usage(self, tenant: str) -> tuple[int, int]:
        """(tours, stored part bytes) of a tenant, for quotas."""
        row = self._query(
            "SELECT COUNT(DISTINCT t.id) AS n, COALESCE(SUM(p.bytes), 0) AS b FROM tours t "
            "LEFT JOIN parts p ON p.tour_id = t.id WHERE t.tenant = ?", (tenant,),
        )[0]  # fmt: skip
        return int(row["n"]), int(row["b"])

    def ids_behind(self) -> list[str]:
        """Tours whose memory lacks stored parts and has no error (to ingest on start)."""
        rows = self._query("SELECT id FROM tours WHERE parts_in_memory < parts "
                           "AND damaged IS NULL ORDER BY created_ns")  # fmt: skip
        return [r["id"] for r in rows]

    def all_ids(self) -> list[str]:
        return [r["id"] for r in self._query("SELECT id FROM tours ORDER BY created_ns")]

    def set_damaged(self, tour_id: str, reason: str | None) -> None:
        with self._tx() as db:
            db.execute("UPDATE tours SET damaged = ? WHERE id = ?", (reason, tour_id))

    def delete(self, tour_id: str) -> None:
        d = self.tour_dir(tour_id)
        with self._tx() as db:
            if db.execute("DELETE FROM tours WHERE id = ?", (tour_id,)).rowcount == 0:
                raise TourNotFound(tour_id)
        trash = self.tours_dir / f".deleted-{tour_id}-{secrets.token_hex(4)}"
        with contextlib.suppress(FileNotFoundError):
            d.rename(trash)
            shutil.rmtree(trash, ignore_errors=True)

    # -- parts ----------------------------------------------------------------------------
    def part_path(self, tour_id: str, part: int) -> Path:
        return self.tour_dir(tour_id) / "parts" / f"{part:06d}.mcap"

    def incoming_path(self, tour_id: str) -> Path:
        """A fresh temporary file name for a part being received (exists check included)."""
        self.get(tour_id)
        return self.tour_dir(tour_id) / "parts" / f".incoming-{secrets.token_hex(6)}.tmp"

    def parts(self, tour_id: str) -> list[PartRecord]:
        rows = self._query("SELECT * FROM parts WHERE tour_id = ? ORDER BY part", (tour_id,))
        return [_part(r) for r in rows]

    def stored_part(self, tour_id: str, part: int) -> PartRecord | None:
        rows = self._query("SELECT * FROM parts WHERE tour_id = ? AND part = ?", (tour_id, part))
        return _part(rows[0]) if rows else None

    def check_next(self, tour_id: str, part: int) -> None:
        """Raise PartOutOfOrder when ``part`` is neither stored nor the next one."""
        rec = self.get(tour_id)
        if part > rec.parts + 1 or part < 1:
            raise PartOutOfOrder(
                tour_id, part, f"the tour has {rec.parts} parts; the next is {rec.parts + 1}"
            )

    def add_part(
        self, tour_id: str, part: int, tmp: Path, scan: PartScan,
        options: SourceOptions | None = None,
    ) -> tuple[PartRecord, bool]:  # fmt: skip
        """Store the validated part file ``tmp`` as part ``part``; (record, True) when stored
        now, (the stored record, False) when the same bytes were stored before. ``tmp`` is
        consumed either way. The first part stored keeps how it was read (``scan.roles``, and
        the ``options`` asked) for the tour's later parts."""
        try:
            sha, size = sha256_file(tmp), tmp.stat().st_size
            with self._append_lock(tour_id):
                stored = self.stored_part(tour_id, part)
                if stored is not None:
                    if stored.sha256 != sha:
                        raise PartConflict(tour_id, part, stored.sha256, sha)
                    return stored, False
                self.check_next(tour_id, part)
                rec = self.get(tour_id)
                if rec.last_stamp_ns is not None and scan.stamps_ns[0] <= rec.last_stamp_ns:
                    raise PartOutOfOrder(
                        tour_id, part,
                        f"its first frame is at {scan.stamps_ns[0]} ns, not after the tour's "
                        f"last frame at {rec.last_stamp_ns} ns",
                    )  # fmt: skip
                commit(tmp, self.part_path(tour_id, part), "part")
                crash_point("part:dir-fsynced")
                new = PartRecord(tour_id, part, sha, size, len(scan.stamps_ns), rec.frames,
                                 scan.stamps_ns[0], scan.stamps_ns[-1])  # fmt: skip
                with self._tx() as db:
                    db.execute(
                        "INSERT INTO parts VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
                        (tour_id, part, sha, size, new.frames, new.first_frame,
                         new.first_stamp_ns, new.last_stamp_ns),
                    )  # fmt: skip
                    pos: list = scan.positions or [(None, None, None)] * len(scan.stamps_ns)
                    db.executemany(
                        "INSERT INTO frames (tour_id, idx, stamp_ns, x, y, z) "
                        "VALUES (?, ?, ?, ?, ?, ?)",
                        [(tour_id, rec.frames + i, s, *xyz)
                         for i, (s, xyz) in enumerate(zip(scan.stamps_ns, pos, strict=True))],
                    )  # fmt: skip
                    db.execute(
                        "UPDATE tours SET parts = ?, frames = frames + ?, last_stamp_ns = ? "
                        "WHERE id = ?",
                        (part, new.frames, new.last_stamp_ns, tour_id),
                    )
                    if scan.roles is not None and self.roles(tour_id) is None:
                        opts = self.source(tour_id)[0] or options
                        db.execute("UPDATE tours SET source = ? WHERE id = ?",
                                   (_source_json(opts, scan.roles), tour_id))  # fmt: skip
                crash_point("part:indexed")
                return new, True
        finally:
            tmp.unlink(missing_ok=True)

    def _append_lock(self, tour_id: str) -> threading.Lock:
        with self._lock:
            return self._append_locks.setdefault(tour_id, threading.Lock())

    # -- how a tour's recording is read ---------------------------------------------------
    def source(self, tour_id: str) -> tuple[SourceOptions | None, Roles | None]:
        """The options a tour was started with and the roles its first part resolved (None
        for either when not set: a tour of our own format made before they were kept)."""
        rows = self._query("SELECT source FROM tours WHERE id = ?", (tour_id,))
        if not rows:
            raise TourNotFound(tour_id)
        if rows[0]["source"] is None:
            return None, None
        d = json.loads(rows[0]["source"])
        opts = SourceOptions.from_query(d["options"]) if d.get("options") is not None else None
        roles = Roles.from_json(json.dumps(d["roles"])) if d.get("roles") is not None else None
        return opts, roles

    def roles(self, tour_id: str) -> Roles | None:
        return self.source(tour_id)[1]

    def set_options(self, tour_id: str, opts: SourceOptions) -> None:
        """Keep the options a tour's recording is read with (before its first part)."""
        with self._tx() as db:
            db.execute("UPDATE tours SET source = ? WHERE id = ?",
                       (_source_json(opts, None), tour_id))  # fmt: skip

    def read_source(self, tour_id: str, asked: SourceOptions | None) -> SourceOptions | Roles:
        """How to read a new part: the tour's roles once its first part set them (options
        sent again must be the same: SourceConflict otherwise), else the options."""
        opts, roles = self.source(tour_id)
        if asked is not None and opts is not None and asked != opts:
            raise SourceConflict(tour_id, opts.to_dict(), asked.to_dict())
        if asked is not None and opts is None and roles is not None and asked != SourceOptions():
            raise SourceConflict(tour_id, SourceOptions().to_dict(), asked.to_dict())
        if roles is not None:
            return roles
        return opts or asked or SourceOptions()

    def _read(self, tour_id: str, part: int) -> Iterator[TourFrame]:
        return read_frames(self.part_path(tour_id, part), roles=self.roles(tour_id) or OWN_ROLES)

    # -- frames ---------------------------------------------------------------------------
    def frame_stamps(self, tour_id: str, indices: list[int]) -> dict[int, int]:
        """Stamp (ns) of each tour-wide frame index that exists."""
        if not indices:
            return {}
        marks = ",".join("?" * len(indices))
        rows = self._query(
            f"SELECT idx, stamp_ns FROM frames WHERE tour_id = ? AND idx IN ({marks})",
            (tour_id, *indices),
        )
        return {r["idx"]: r["stamp_ns"] for r in rows}

    def record_question(self, tour_id: str, question: str) -> None:
        """Remember a question asked of the tour (once per distinct text), for the export.
        A question already remembered costs a read, not a commit (and its fsync)."""
        if self._query("SELECT 1 FROM questions WHERE tour_id = ? AND question = ?",
                       (tour_id, question)):  # fmt: skip
            return
        with self._tx() as db:
            db.execute("INSERT OR IGNORE INTO questions VALUES (?, ?, ?)",
                       (tour_id, question, time.time_ns()))  # fmt: skip

    def questions(self, tour_id: str) -> list[str]:
        """The distinct questions asked of the tour, oldest first."""
        rows = self._query(
            "SELECT question FROM questions WHERE tour_id = ? ORDER BY asked_ns, question",
            (tour_id,),
        )
        return [r["question"] for r in rows]

    def camera_path(self, tour_id: str) -> np.ndarray:
        """(frames, 3) camera positions in the world, in frame order (NaN where unknown)."""
        self.get(tour_id)
        rows = self._query("SELECT x, y, z FROM frames WHERE tour_id = ? ORDER BY idx", (tour_id,))
        nan = float("nan")
        xyz = [[nan if r[c] is None else r[c] for c in ("x", "y", "z")] for r in rows]
        return np.array(xyz, np.float64).reshape(-1, 3)

    def read_frames_at(self, tour_id: str, indices: list[int]) -> dict[int, TourFrame]:
        """The stored frames of the given tour-wide indices (reading only the parts holding
        them); TourFrame.index is set to the tour-wide index."""
        want = set(indices)
        out: dict[int, TourFrame] = {}
        for p in self.parts(tour_id):
            hit = {i for i in want if p.first_frame <= i < p.first_frame + p.frames}
            if not hit:
                continue
            for k, frame in enumerate(self._read(tour_id, p.part)):
                if p.first_frame + k in hit:
                    frame.index = p.first_frame + k
                    out[frame.index] = frame
                if len(out) == len(want) or p.first_frame + k >= max(hit):
                    break
        return out

    def iter_part_frames(self, tour_id: str, part: int) -> Iterator[TourFrame]:
        """The frames of one stored part with tour-wide indices."""
        rec = self.stored_part(tour_id, part)
        if rec is None:
            raise TourNotFound(tour_id)
        for k, frame in enumerate(self._read(tour_id, part)):
            frame.index = rec.first_frame + k
            yield frame

    # -- memory progress ------------------------------------------------------------------
    def set_memory_progress(self, tour_id: str, parts: int, frames: int) -> None:
        with self._tx() as db:
            db.execute(
                "UPDATE tours SET parts_in_memory = ?, frames_in_memory = ?, last_error = NULL "
                "WHERE id = ?",
                (parts, frames, tour_id),
            )

    def set_error(self, tour_id: str, message: str | None) -> None:
        with self._tx() as db:
            db.execute("UPDATE tours SET last_error = ? WHERE id = ?", (message, tour_id))
