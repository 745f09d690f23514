"""One MCAP file of a tour's parts: records copied (messages not decoded), schemas and channels
merged by content."""

from __future__ import annotations

from pathlib import Path
from typing import BinaryIO

from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from storage._mcapstream import iter_records

__all__ = ["merge_parts"]


def merge_parts(parts: list[Path], out: BinaryIO) -> None:
    writer = Writer(out, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile="", library="emqa.service.export 1")
    schema_ids: dict[tuple, int] = {}
    channel_ids: dict[tuple, int] = {}
    for path in parts:
        schemas: dict[int, tuple] = {}
        channels: dict[int, int] = {}
        for r in iter_records(path):
            if isinstance(r, Schema):
                key = (r.name, r.encoding, bytes(r.data))
                if key not in schema_ids:
                    schema_ids[key] = writer.register_schema(r.name, r.encoding, r.data)
                schemas[r.id] = key
            elif isinstance(r, Channel):
                skey = schemas.get(r.schema_id)
                sid = schema_ids[skey] if skey else 0
                ckey = (r.topic, r.message_encoding, sid, tuple(sorted(r.metadata.items())))
                if ckey not in channel_ids:
                    channel_ids[ckey] = writer.register_channel(
                        r.topic, r.message_encoding, sid, dict(r.metadata)
                    )
                channels[r.id] = channel_ids[ckey]
            elif isinstance(r, Message):
                writer.add_message(channels[r.channel_id], r.log_time, r.data, r.publish_time,
                                   r.sequence)  # fmt: skip
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
    writer.finish()
