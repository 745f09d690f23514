"""MCAP files made from a tour: its parts as one recording (records copied, messages not
decoded, schemas and channels merged by content), and that recording plus what emqa made of it,
in Foxglove's schemas (``docs/foxglove.md`` lists the topics):

- ``/emqa/semantic_map``: foxglove.Grid, uint8 field ``class``: 0 void, 1-12 the categories in
  ``storage.conventions.CATEGORIES`` order, 255 never observed;
- ``/emqa/observed``: foxglove.Grid, uint8 ``observed`` 0/1;
- ``/emqa/camera_path``: foxglove.PosesInFrame, the camera positions in ``world``;
- per asked question k: ``/emqa/answers/k/topdown`` (foxglove.Grid, uint8 ``answer`` 0/1) and
  ``/emqa/answers/k/mask`` (foxglove.RawImage mono8 0/255 in the camera frame, on the stamps of
  the frames where the answer is in view); the question is the channels' ``question`` metadata.

Grids lie in ``world`` with the map's convention: cell (0, 0)'s outer corner at the pose's
position, rows along +y, columns along +x, so row r of a grid's data is map row r.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO

import numpy as np
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import CompressionType, Writer

from storage import file_descriptor_set, iter_records
from storage.conventions import MapGeometry
from storage.topics import CAMERA_FRAME, WORLD_FRAME

__all__ = ["AnswerProducts", "TourProducts", "merge_parts", "write_export"]

UNSEEN_CLASS = 255


@dataclass
class AnswerProducts:
    """One asked question: its top-down mask and (frame stamp, egocentric mask) pairs."""

    question: str
    topdown: np.ndarray  # (rows, cols) bool
    frames: list[tuple[int, np.ndarray]] = field(default_factory=list)  # (stamp_ns, (H, W) bool)


@dataclass
class TourProducts:
    """What emqa made of a tour, on the memory's grid."""

    geom: MapGeometry
    classes: np.ndarray  # (rows, cols) predicted class ids
    observed: np.ndarray  # (rows, cols) bool
    path_stamps_ns: list[int]
    path_xyz: np.ndarray  # (N, 3) camera positions
    answers: list[AnswerProducts]


def merge_parts(parts: list[Path], out: BinaryIO) -> None:
    writer = _writer(out)
    _copy_parts(writer, parts)
    writer.finish()


def write_export(parts: list[Path], products: TourProducts, out: BinaryIO) -> None:
    """The recording of ``parts`` and the topics of the module docstring, in one MCAP file."""
    writer = _writer(out)
    end_ns = _copy_parts(writer, parts)
    stamp = products.path_stamps_ns[-1] if products.path_stamps_ns else end_ns
    sid = {
        cls.DESCRIPTOR.full_name: writer.register_schema(
            cls.DESCRIPTOR.full_name, "protobuf", file_descriptor_set(cls)
        )
        for cls in (Grid, PosesInFrame, RawImage)
    }

    def channel(topic: str, cls, meta: dict[str, str] | None = None) -> int:
        return writer.register_channel(topic, "protobuf", sid[cls.DESCRIPTOR.full_name], meta or {})

    def put(ch: int, stamp_ns: int, msg) -> None:
        writer.add_message(ch, stamp_ns, msg.SerializeToString(), stamp_ns)

    g = products.geom
    classes = products.classes.astype(np.uint8).copy()
    classes[~products.observed] = UNSEEN_CLASS
    put(channel("/emqa/semantic_map", Grid), stamp, _grid(g, classes, "class", stamp))
    put(channel("/emqa/observed", Grid), stamp,
        _grid(g, products.observed.astype(np.uint8), "observed", stamp))  # fmt: skip
    path = PosesInFrame(timestamp=_stamp(stamp), frame_id=WORLD_FRAME)
    for x, y, z in products.path_xyz:
        if np.isfinite([x, y, z]).all():
            pose = path.poses.add()
            pose.position.x, pose.position.y, pose.position.z = float(x), float(y), float(z)
            pose.orientation.w = 1.0
    put(channel("/emqa/camera_path", PosesInFrame), stamp, path)
    for k, a in enumerate(products.answers):
        meta = {"question": a.question}
        put(channel(f"/emqa/answers/{k}/topdown", Grid, meta), stamp,
            _grid(g, a.topdown.astype(np.uint8), "answer", stamp))  # fmt: skip
        if a.frames:
            ch = channel(f"/emqa/answers/{k}/mask", RawImage, meta)
            for t, m in a.frames:
                img = m.astype(np.uint8) * 255
                put(ch, t, RawImage(timestamp=_stamp(t), frame_id=CAMERA_FRAME,
                                    width=img.shape[1], height=img.shape[0], encoding="mono8",
                                    step=img.shape[1], data=img.tobytes()))  # fmt: skip
    writer.finish()


def _writer(out: BinaryIO) -> Writer:
    writer = Writer(out, compression=CompressionType.ZSTD, enable_crcs=True)
    writer.start(profile="", library="emqa.service.export 1")
    return writer


def _stamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def _grid(g: MapGeometry, values: np.ndarray, name: str, stamp_ns: int) -> Grid:
    """A uint8 (rows, cols) layer on the map's cells, row r = map row r (+y)."""
    pose = Pose()
    pose.position.x, pose.position.y = g.origin_x, g.origin_y
    pose.orientation.w = 1.0
    grid = Grid(timestamp=_stamp(stamp_ns), frame_id=WORLD_FRAME, pose=pose,
                column_count=g.cols, row_stride=g.cols, cell_stride=1,
                data=np.ascontiguousarray(values, np.uint8).tobytes())  # fmt: skip
    grid.cell_size.x = grid.cell_size.y = g.cell_m
    grid.fields.add(name=name, offset=0, type=PackedElementField.UINT8)
    return grid


def _copy_parts(writer: Writer, parts: list[Path]) -> int:
    """Copy every record of the parts; returns the last message log time (ns)."""
    last = 0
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
                last = max(last, r.log_time)
            elif isinstance(r, Metadata):
                writer.add_metadata(r.name, dict(r.metadata))
            elif isinstance(r, Attachment):
                writer.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
    return last
