"""A defensive, streaming walk over the records of an MCAP file.

Built on ``mcap.stream_reader.StreamReader`` (reads forward only, so a pipe or an HTTP upload
works) with ``emit_chunks=True``: each Chunk record's declared uncompressed size is checked
against a limit *before* it is decompressed here, by us, with the output bounded. CRCs of chunks,
attachments and the data section are validated. Every parser exception becomes ``InvalidTour``.
"""

from __future__ import annotations

import io
import logging
import struct
import zlib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any, BinaryIO

import lz4.frame
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError, RecordLengthLimitExceeded
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, Chunk, McapRecord, Message, Metadata, Schema
from mcap.stream_reader import CRCValidationError, StreamReader

from storage.exceptions import InvalidTour

__all__ = ["DEFAULT_MAX_CHUNK_BYTES", "Census", "Source", "iter_records"]

log = logging.getLogger(__name__)

Source = str | Path | BinaryIO
DEFAULT_MAX_CHUNK_BYTES = 256 * 2**20  # 256 MiB, for a chunk uncompressed and any one record

# what the mcap parser raises on mutated input (see shared/NOTES.md)
PARSE_ERRORS: tuple[type[BaseException], ...] = (
    McapError,
    CRCValidationError,
    struct.error,
    zstandard.ZstdError,
    RuntimeError,
    UnicodeDecodeError,
    KeyError,
    OverflowError,
    ValueError,
    MemoryError,
)


class _ExactReader:
    """Forward-only reader that returns full reads and remembers whether it hit the end.

    Deliberately not an ``io.RawIOBase`` (StreamReader would wrap that in a BufferedReader).
    """

    def __init__(self, raw: IO[bytes]) -> None:
        self._raw = raw
        self.at_eof = False
        self.offset = 0

    def read(self, size: int | None = -1) -> bytes:
        if size is None or size < 0:
            data = self._raw.read()
            self.at_eof = True
            self.offset += len(data)
            return data
        parts: list[bytes] = []
        left = size
        while left > 0:
            part = self._raw.read(left)
            if not part:
                self.at_eof = True
                break
            parts.append(part)
            left -= len(part)
        data = b"".join(parts)
        self.offset += len(data)
        return data


class _StreamReader(StreamReader):
    """StreamReader that validates attachment CRCs (the stock one skips them)."""

    def _read_record(self, opcode: int, length: int) -> McapRecord | None:
        if opcode != Opcode.ATTACHMENT:
            return super()._read_record(opcode, length)
        s: ReadDataStream = self._stream
        head = s.read(16)
        name_b = s.read(s.read4())
        media_b = s.read(s.read4())
        data_len = s.read8()
        data = s.read(data_len)
        crc = s.read4()
        log_time, create_time = struct.unpack("<QQ", head)
        if self._validate_crcs and crc != 0:
            calc = zlib.crc32(head)
            for b in (name_b, media_b):
                calc = zlib.crc32(struct.pack("<I", len(b)) + b, calc)
            calc = zlib.crc32(data, zlib.crc32(struct.pack("<Q", data_len), calc))
            if calc != crc:
                raise InvalidTour(
                    f"CRC mismatch in attachment {name_b.decode(errors='replace')!r}: "
                    f"stored {crc:#010x}, computed {calc:#010x}"
                )
        return Attachment(
            create_time=create_time,
            log_time=log_time,
            name=name_b.decode(),
            media_type=media_b.decode(),
            data=data,
        )


@contextmanager
def _open(src: Source) -> Iterator[IO[bytes]]:
    if isinstance(src, (str, Path)):
        try:
            f = open(src, "rb")  # noqa: SIM115 - closed below
        except OSError as e:
            raise InvalidTour(f"cannot open tour file {str(src)!r}: {e}") from None
        with f:
            yield f
    else:
        yield src


def _decompress(chunk: Chunk, max_bytes: int, validate_crcs: bool) -> bytes:
    size = chunk.uncompressed_size
    where = f"chunk of messages at {chunk.message_start_time}..{chunk.message_end_time} ns"
    if size > max_bytes:
        raise InvalidTour(
            f"{where} declares {size} bytes uncompressed, over the limit of {max_bytes}; "
            "refused before decompressing"
        )
    if chunk.compression == "zstd":
        content = zstandard.frame_content_size(chunk.data)
        if content not in (-1, size):  # -1: the frame does not say
            raise InvalidTour(f"{where}: zstd frame says {content} bytes, chunk says {size}")
        data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
    elif chunk.compression == "lz4":
        dec = lz4.frame.LZ4FrameDecompressor()
        data = dec.decompress(chunk.data, max_length=size)
        if not dec.eof:
            raise InvalidTour(f"{where}: lz4 data longer than the declared {size} bytes")
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise InvalidTour(f"{where}: unsupported compression {chunk.compression!r}")
    if len(data) != size:
        raise InvalidTour(f"{where}: decompressed to {len(data)} bytes, declared {size}")
    if validate_crcs and chunk.uncompressed_crc != 0:
        calc = zlib.crc32(data)
        if calc != chunk.uncompressed_crc:
            raise InvalidTour(
                f"CRC mismatch in {where}: stored {chunk.uncompressed_crc:#010x}, "
                f"computed {calc:#010x}"
            )
    return data


def _chunk_records(chunk: Chunk, max_bytes: int, validate_crcs: bool) -> list[McapRecord]:
    data = _decompress(chunk, max_bytes, validate_crcs)
    stream = ReadDataStream(io.BytesIO(data))
    records: list[McapRecord] = []
    while stream.count < len(data):
        opcode = stream.read1()
        length = stream.read8()
        start = stream.count
        if opcode == Opcode.MESSAGE:
            records.append(Message.read(stream, length))
        elif opcode == Opcode.CHANNEL:
            records.append(Channel.read(stream))
        elif opcode == Opcode.SCHEMA:
            records.append(Schema.read(stream))
        else:
            stream.read(length)
        if stream.count - start != length:
            raise InvalidTour(f"record of opcode {opcode:#x} in a chunk overruns its length")
    return records


def iter_records(
    src: Source,
    *,
    validate_crcs: bool = True,
    allow_truncated: bool = False,
    max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
    decode_chunks: bool = True,
    state: dict[str, Any] | None = None,
) -> Iterator[McapRecord]:
    """Every record of an MCAP file in order, the records inside chunks in place of the chunks.

    With ``decode_chunks=False`` the Chunk records themselves are yielded, undecompressed.
    A file that ends inside a record (cut short, or a corrupt length) raises InvalidTour, or with
    ``allow_truncated`` logs a warning and ends after the last complete record; then
    ``state["truncated"]`` is set to the byte offset where it stopped.
    """
    with _open(src) as raw:
        reader = _ExactReader(raw)
        stream = _StreamReader(
            reader,  # type: ignore[arg-type]  # duck-typed: only read() is used
            emit_chunks=True,
            validate_crcs=validate_crcs,
            record_size_limit=max_chunk_bytes,
        )
        records = stream.records
        while True:
            try:
                record = next(records)
                if isinstance(record, Chunk) and decode_chunks:
                    inner = _chunk_records(record, max_chunk_bytes, validate_crcs)
                else:
                    inner = [record]
            except StopIteration:
                return
            except InvalidTour:
                raise
            except RecordLengthLimitExceeded as e:
                raise InvalidTour(f"refused near byte {reader.offset}: {e}") from e
            except PARSE_ERRORS as e:
                detail = f"{type(e).__name__}: {e}" if str(e) else type(e).__name__
                if not reader.at_eof:
                    raise InvalidTour(f"corrupt MCAP near byte {reader.offset}: {detail}") from e
                if reader.offset == 0:
                    raise InvalidTour("empty file: not an MCAP tour") from e
                reason = (
                    f"file ends inside a record after {reader.offset} bytes and has no footer "
                    f"(truncated, or a corrupt record length): {detail}"
                )
                if not allow_truncated:
                    raise InvalidTour(reason) from e
                log.warning("%s; keeping the records before it", reason)
                if state is not None:
                    state["truncated"] = reader.offset
                return
            yield from inner


class Census:
    """What a walk over a file saw: channels, schemas, counts, metadata, attachments."""

    def __init__(self) -> None:
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.counts: dict[int, int] = {}
        self.metadata: list[str] = []
        self.attachments: list[str] = []

    def add(self, record: Any) -> None:
        if isinstance(record, Message):
            self.counts[record.channel_id] = self.counts.get(record.channel_id, 0) + 1
        elif isinstance(record, Channel):
            self.channels[record.id] = record
        elif isinstance(record, Schema):
            self.schemas[record.id] = record
        elif isinstance(record, Metadata):
            self.metadata.append(record.name)
        elif isinstance(record, Attachment):
            self.attachments.append(record.name)

    def topics(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for cid, ch in self.channels.items():
            schema = self.schemas.get(ch.schema_id)
            entry = out.setdefault(ch.topic, {"messages": 0})
            entry["messages"] += self.counts.get(cid, 0)
            entry.update(
                schema=schema.name if schema else "",
                message_encoding=ch.message_encoding,
                schema_encoding=schema.encoding if schema else "",
            )
        return out

    def describe(self) -> str:
        topics = self.topics()
        if not topics:
            return "no topics"
        return ", ".join(
            f"{t} ({v['schema'] or 'no schema'}, {v['message_encoding']}, {v['messages']} messages)"
            for t, v in sorted(topics.items())
        )
