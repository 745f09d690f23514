"""Part 2: damaged MCAP parts. A part cut at every record boundary and at random offsets must
read back every message of its complete chunks (``allow_truncated``) and nothing invented;
single-bit flips inside chunks must be refused (CRCs) or leave the messages unchanged; chunks
built to inflate hugely (decompression bombs) must be refused with little memory, measured in
a fresh subprocess (peak RSS growth, and tracemalloc's peak of Python allocations)."""

from __future__ import annotations

import io
import json
import logging
import random
import struct
import subprocess
import sys
import tracemalloc
from collections.abc import Iterator
from pathlib import Path

import lz4.frame
import zstandard
from mcap.opcode import Opcode
from mcap.records import Message

from service._local_server import repo_env
from storage import iter_records
from storage.exceptions import InvalidTour

__all__ = ["bit_flips", "bombs", "run_files", "truncations"]

MAGIC_LEN = 8
GIB = 1 << 30


def _records(data: bytes) -> list[tuple[int, int, int]]:
    """(opcode, start, end) of each top-level record."""
    out, pos = [], MAGIC_LEN
    while pos + 9 <= len(data) - MAGIC_LEN:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((opcode, pos, pos + 9 + length))
        pos += 9 + length
    return out


def _messages(data: bytes, **kw) -> list[tuple[int, int, bytes]]:
    return [(r.channel_id, r.log_time, r.data) for r in iter_records(io.BytesIO(data), **kw)
            if isinstance(r, Message)]  # fmt: skip


def truncations(data: bytes, random_cuts: int, seed: int = 0) -> dict:
    """Cut at every record boundary and at random offsets; compare what reads back with the
    messages of the chunks that end before the cut."""
    quiet = logging.getLogger("storage._mcapstream")
    level = quiet.level
    quiet.setLevel(logging.ERROR)  # one warning a cut otherwise
    try:
        return _truncations(data, random_cuts, seed)
    finally:
        quiet.setLevel(level)


def _truncations(data: bytes, random_cuts: int, seed: int) -> dict:
    recs = _records(data)
    full = _messages(data)
    per_chunk = []  # (end offset, messages so far)
    seen = 0
    for opcode, start, end in recs:
        if opcode == Opcode.CHUNK:
            seen += len(_messages(data[:MAGIC_LEN] + data[start:end], allow_truncated=True))
            per_chunk.append((end, seen))
    rng = random.Random(seed)
    cuts = sorted({s for _, s, _ in recs} | {e for _, _, e in recs}
                  | {rng.randrange(1, len(data)) for _ in range(random_cuts)})  # fmt: skip
    wrong = 0
    recovered = expected_total = 0
    for cut in cuts:
        expected = max([n for end, n in per_chunk if end <= cut], default=0)
        try:
            got = _messages(data[:cut], allow_truncated=True)
        except InvalidTour:
            got = []  # a cut inside the magic or the header: nothing to read
        wrong += got != full[: len(got)] or len(got) != expected
        recovered += len(got)
        expected_total += expected
    return {"cases": len(cuts), "boundaries": len(recs) + 1, "random_offsets": random_cuts,
            "chunks": len(per_chunk), "messages": len(full),
            "recovered_messages": recovered, "messages_in_complete_chunks": expected_total,
            "mismatches": wrong}  # fmt: skip


def bit_flips(data: bytes, flips: int, seed: int = 0) -> dict:
    """Flip one random bit inside a chunk record, ``flips`` times."""
    chunks = [(s, e) for op, s, e in _records(data) if op == Opcode.CHUNK]
    full = _messages(data)
    rng = random.Random(seed)
    rejected = harmless = silent = 0
    for _ in range(flips):
        s, e = rng.choice(chunks)
        pos = rng.randrange(s, e)
        bad = bytearray(data)
        bad[pos] ^= 1 << rng.randrange(8)
        try:
            got = _messages(bytes(bad))
        except InvalidTour:
            rejected += 1
            continue
        if got == full:
            harmless += 1  # e.g. a chunk's start/end time, which no CRC covers
        else:
            silent += 1
    return {"flips": flips, "rejected": rejected, "harmless": harmless,
            "silently_changed": silent}  # fmt: skip


# -- decompression bombs -------------------------------------------------------------------


def _zeros(total: int, block: int = 16 << 20) -> Iterator[bytes]:
    z = bytes(block)
    while total > 0:
        yield z[: min(block, total)]
        total -= block


def _message_stream(payload: int) -> Iterator[bytes]:
    """The uncompressed records of a chunk: one Message of ``payload`` zero bytes."""
    yield struct.pack("<BQHIQQ", Opcode.MESSAGE, 2 + 4 + 8 + 8 + payload, 1, 0, 0, 0)
    yield from _zeros(payload)


def _zstd(payload: int, with_size: bool) -> bytes:
    size = 9 + 22 + payload
    cctx = zstandard.ZstdCompressor(level=3, write_content_size=with_size)
    out = io.BytesIO()
    with cctx.stream_writer(out, size=size if with_size else -1, closefd=False) as w:
        for block in _message_stream(payload):
            w.write(block)
    return out.getvalue()


def _lz4(payload: int) -> bytes:
    c = lz4.frame.LZ4FrameCompressor()
    parts = [c.begin()] + [c.compress(b) for b in _message_stream(payload)] + [c.flush()]
    return b"".join(parts)


def _chunk_record(compression: str, data: bytes, declared: int) -> bytes:
    body = struct.pack("<QQQI", 0, 0, declared, 0)
    body += struct.pack("<I", len(compression)) + compression.encode()
    body += struct.pack("<Q", len(data)) + data
    return struct.pack("<BQ", Opcode.CHUNK, len(body)) + body


def _with_first_chunk(part: bytes, chunk: bytes) -> bytes:
    """``part`` with its first chunk replaced by ``chunk``."""
    s, e = next((s, e) for op, s, e in _records(part) if op == Opcode.CHUNK)
    return part[:s] + chunk + part[e:]


def bomb_files(part: bytes, out_dir: Path) -> dict[str, Path]:
    """The bombs, each a real part whose first chunk is replaced."""
    tiny = zstandard.ZstdCompressor().compress(b"\0" * 64)
    cases = {
        "declares 1 TiB, holds 64 bytes (zstd)": _chunk_record("zstd", tiny, 1 << 40),
        "zstd, 1 GiB of zeros, declared honestly": _chunk_record("zstd", _zstd(GIB, True),
                                                                 9 + 22 + GIB),
        "zstd frame says 1 GiB, chunk says 1 MiB": _chunk_record("zstd", _zstd(GIB, True),
                                                                 1 << 20),
        "zstd frame without size inflating to 1 GiB, chunk says 1 MiB":
            _chunk_record("zstd", _zstd(GIB, False), 1 << 20),
        "lz4 inflating to 1 GiB, chunk says 1 MiB": _chunk_record("lz4", _lz4(GIB), 1 << 20),
    }  # fmt: skip
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = {}
    for k, (name, chunk) in enumerate(cases.items()):
        paths[name] = out_dir / f"bomb{k}.mcap"
        paths[name].write_bytes(_with_first_chunk(part, chunk))
    return paths


def _status_kib(field: str) -> int:
    """A field of /proc/self/status in KiB. VmHWM is this process image's peak RSS (reset by
    exec, unlike getrusage's ru_maxrss, which keeps the forking parent's peak)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1])
    raise RuntimeError(f"no {field} in /proc/self/status")


def measure(path: Path, stock: bool = False) -> dict:
    """Read ``path`` (ours, or mcap's own StreamReader with ``stock``) and report the outcome
    and the peak memory growth. Run in a fresh process (``_measure_in_subprocess``)."""
    from mcap.stream_reader import StreamReader

    base = _status_kib("VmHWM")
    tracemalloc.start()
    outcome, error = "read", None
    try:
        if stock:
            with open(path, "rb") as f:
                for _ in StreamReader(f, validate_crcs=True).records:
                    pass
        else:
            for _ in iter_records(path):
                pass
    except Exception as e:  # what happened is the figure
        outcome, error = "refused", f"{type(e).__name__}: {str(e)[:200]}"
    _, peak = tracemalloc.get_traced_memory()
    top = _status_kib("VmHWM")
    return {"outcome": outcome, "error": error, "peak_rss_mib": round(top / 1024, 1),
            "peak_rss_growth_mib": round((top - base) / 1024, 1),
            "tracemalloc_peak_mib": round(peak / 2**20, 1)}  # fmt: skip


def _measure_in_subprocess(path: Path, stock: bool = False) -> dict:
    cmd = [sys.executable, "-m", "service.reliability.files", str(path)]
    run = subprocess.run(cmd + (["--stock"] if stock else []), capture_output=True, text=True,
                         timeout=600, env=repo_env())  # fmt: skip
    if run.returncode != 0:
        return {"outcome": f"process exited {run.returncode}", "error": run.stderr[-300:]}
    return json.loads(run.stdout)


def bombs(part: bytes, out_dir: Path, stock_contrast: bool) -> dict:
    """Each bomb read in a fresh process; with ``stock_contrast`` the honest 1 GiB one also
    with mcap's own reader (which has no limit)."""
    rows = {}
    for name, path in bomb_files(part, out_dir).items():
        row = {"file_bytes": path.stat().st_size, **_measure_in_subprocess(path)}
        if stock_contrast and "honestly" in name:  # mcap's reader inflates it
            row["stock_reader"] = _measure_in_subprocess(path, stock=True)
        rows[name] = row
    return rows


def run_files(part: Path, work: Path, quick: bool) -> dict:
    data = part.read_bytes()
    return {
        "part_bytes": len(data),
        "truncation": truncations(data, 20 if quick else 500),
        "bit_flips": bit_flips(data, 50 if quick else 2000),
        "bombs": bombs(data, work / "bombs", stock_contrast=not quick),
    }


if __name__ == "__main__":
    print(json.dumps(measure(Path(sys.argv[1]), stock="--stock" in sys.argv)))
