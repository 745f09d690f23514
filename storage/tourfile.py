"""Tour files: one MCAP file per posed RGB-D tour, readable by ``mcap`` and by Foxglove.

The format is described in ``docs/tour-format.md``; names are in ``storage.topics``, the frame
and unit conventions in ``storage.conventions``. Reading streams forward only (a pipe or an HTTP
upload works) and turns every malformation into ``InvalidTour``.
"""

from __future__ import annotations

import enum
import json
import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, BinaryIO

import cv2
import numpy as np
from mcap.records import Attachment, Message, Metadata
from mcap.writer import CompressionType, Writer

from storage import _foxglove
from storage._frames import FrameAssembler, decode_image_gray16
from storage._geometry import matrix_to_quaternion
from storage._mcapstream import DEFAULT_MAX_CHUNK_BYTES, Census, Source, iter_records
from storage.conventions import Intrinsics, MapGeometry
from storage.exceptions import InvalidTour
from storage.sources import OWN_ROLES, Roles
from storage.topics import (
    CALIBRATION_TOPIC,
    CAMERA_FRAME,
    COLOR_TOPIC,
    DEPTH_TOPIC,
    GT_INSTANCES_TOPIC,
    INSTANCE_MAP_ATTACHMENT,
    INSTANCES_ATTACHMENT,
    MAP_METADATA,
    OBSERVED_MAP_ATTACHMENT,
    POSE_TOPIC,
    QUESTIONS_ATTACHMENT,
    SCHEMA_CALIBRATION,
    SCHEMA_COMPRESSED_IMAGE,
    SCHEMA_FRAME_TRANSFORM,
    SCHEMA_RAW_IMAGE,
    SEMANTIC_MAP_ATTACHMENT,
    TOUR_METADATA,
    WORLD_FRAME,
)

__all__ = [
    "CALIBRATION_TOPIC",
    "COLOR_TOPIC",
    "DEPTH_TOPIC",
    "GT_INSTANCES_TOPIC",
    "POSE_TOPIC",
    "ColorFormat",
    "Encoding",
    "GroundTruth",
    "TourFrame",
    "TourWriter",
    "read_frames",
    "read_ground_truth",
    "read_summary",
]

log = logging.getLogger(__name__)

LIBRARY = "emqa.storage.tourfile 1"
MAX_DEPTH_MM = 65535


class Encoding(enum.Enum):
    """Message encoding written: protobuf (Foxglove's usual) or JSON with JSON schemas."""

    PROTOBUF = "protobuf"
    JSON = "json"


class ColorFormat(enum.Enum):
    """How colour frames are stored: CompressedImage jpeg or png, or RawImage rgb8."""

    JPEG = "jpeg"
    PNG = "png"
    RAW = "rgb8"


@dataclass
class TourFrame:
    """One posed RGB-D frame.

    rgb: (H, W, 3) uint8; depth_m: (H, W) float32 metres, 0 = invalid; c2w: (4, 4) float64
    camera-optical-to-world; instances: (H, W) uint16 ground-truth instance ids or None.
    """

    index: int
    stamp_ns: int
    rgb: np.ndarray
    depth_m: np.ndarray
    intr: Intrinsics
    c2w: np.ndarray
    instances: np.ndarray | None = None


@dataclass
class GroundTruth:
    """Simulator ground truth stored beside the frames (the service must not need it).

    semantic_map: (rows, cols) uint8 class ids (0 = void, CATEGORIES order + 1);
    instance_map: (rows, cols) uint16 instance ids; instances: id -> {category, model, name, ...};
    observed_map: (rows, cols) bool, the cells the tour's depth observed (None when not stored).
    """

    geom: MapGeometry
    semantic_map: np.ndarray
    instance_map: np.ndarray
    instances: dict[int, dict] = field(default_factory=dict)
    questions: list[dict] = field(default_factory=list)
    tour_meta: dict[str, str] = field(default_factory=dict)
    observed_map: np.ndarray | None = None


# ---------------------------------------------------------------------------------------------
# writing


def _encode(ext: str, img: np.ndarray, params: list[int] | None = None) -> bytes:
    ok, buf = cv2.imencode(ext, img, params or [])
    if not ok:
        raise ValueError(f"cannot encode a {img.dtype} {img.shape} image as {ext}")
    return buf.tobytes()


def depth_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """(H, W) uint16 millimetres of (H, W) metres: rounded, invalid (<= 0, non-finite) -> 0,
    clipped at 65.535 m."""
    d = np.nan_to_num(np.asarray(depth_m, np.float64), nan=0.0, posinf=0.0, neginf=0.0)
    return np.clip(np.rint(d * 1000.0), 0, MAX_DEPTH_MM).astype("<u2")


class TourWriter:
    """Writes a tour file frame by frame; a context manager (``close`` finishes the file)."""

    def __init__(
        self,
        out: str | Path | BinaryIO,
        *,
        encoding: Encoding = Encoding.PROTOBUF,
        color_format: ColorFormat = ColorFormat.JPEG,
        depth_encoding: str = "16UC1",
        jpeg_quality: int = 90,
        calibration_every_frame: bool = False,
        chunk_size: int = 1 << 20,
    ) -> None:
        if depth_encoding not in ("16UC1", "32FC1"):
            raise ValueError(f"depth_encoding must be '16UC1' or '32FC1', not {depth_encoding!r}")
        if not 0 <= jpeg_quality <= 100:
            raise ValueError(f"jpeg_quality must be in 0..100, not {jpeg_quality}")
        self._json = encoding is Encoding.JSON
        self._color_format = color_format
        self._depth_encoding = depth_encoding
        self._jpeg_quality = int(jpeg_quality)
        self._calib_every = calibration_every_frame
        self._own = isinstance(out, (str, Path))
        self._file: BinaryIO = open(out, "wb") if self._own else out  # type: ignore[arg-type,assignment]  # noqa: SIM115
        self._writer = Writer(
            self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD, enable_crcs=True
        )
        self._writer.start(profile="", library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._last_stamp: int | None = None
        self._last_intr: Intrinsics | None = None
        self._closed = False

    def __enter__(self) -> TourWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _channel(self, topic: str, schema: str) -> int:
        if topic not in self._channels:
            if schema not in self._schemas:
                enc, data = _foxglove.schema_record(schema, self._json)
                self._schemas[schema] = self._writer.register_schema(schema, enc, data)
            self._channels[topic] = self._writer.register_channel(
                topic, "json" if self._json else "protobuf", self._schemas[schema]
            )
        return self._channels[topic]

    def _put(self, topic: str, schema: str, fields: dict[str, Any], seq: int) -> None:
        stamp = fields["stamp_ns"]
        self._writer.add_message(
            self._channel(topic, schema),
            log_time=stamp,
            data=_foxglove.encode(schema, fields, self._json),
            publish_time=stamp,
            sequence=seq,
        )

    def write_frame(self, frame: TourFrame) -> None:
        """Append one frame; stamps must increase strictly. Raises ValueError on bad arrays."""
        h, w = frame.intr.height, frame.intr.width
        rgb, depth = np.asarray(frame.rgb), np.asarray(frame.depth_m)
        if rgb.shape != (h, w, 3) or rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be ({h}, {w}, 3) uint8, got {rgb.shape} {rgb.dtype}")
        if depth.shape != (h, w):
            raise ValueError(f"depth_m must be ({h}, {w}), got {depth.shape}")
        c2w = np.asarray(frame.c2w, np.float64)
        rot = c2w[:3, :3] if c2w.shape == (4, 4) else None
        if (
            rot is None
            or not np.allclose(rot.T @ rot, np.eye(3), atol=1e-6)
            or np.linalg.det(rot) < 0
        ):
            raise ValueError(f"c2w must be a (4, 4) rigid transform, got {c2w.tolist()}")
        stamp, seq = int(frame.stamp_ns), int(frame.index) & 0xFFFFFFFF
        if stamp < 0 or (self._last_stamp is not None and stamp <= self._last_stamp):
            raise ValueError(f"stamp_ns {stamp} must be >= 0 and after {self._last_stamp}")
        self._last_stamp = stamp
        base = {"stamp_ns": stamp, "frame_id": CAMERA_FRAME}

        if self._calib_every or frame.intr != self._last_intr:
            i = frame.intr
            self._put(CALIBRATION_TOPIC, SCHEMA_CALIBRATION, {
                **base, "width": w, "height": h, "distortion_model": "plumb_bob",
                "D": [0.0] * 5, "K": [float(v) for v in i.K.ravel()],
                "R": [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                "P": [i.fx, 0.0, i.cx, 0.0, 0.0, i.fy, i.cy, 0.0, 0.0, 0.0, 1.0, 0.0],
            }, seq)  # fmt: skip
            self._last_intr = frame.intr

        if self._color_format is ColorFormat.RAW:
            self._put(COLOR_TOPIC, SCHEMA_RAW_IMAGE, {
                **base, "width": w, "height": h, "encoding": "rgb8", "step": 3 * w,
                "data": np.ascontiguousarray(rgb).tobytes()}, seq)  # fmt: skip
        else:
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            if self._color_format is ColorFormat.JPEG:
                quality = [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality]
                data = _encode(".jpg", bgr, quality)
            else:
                data = _encode(".png", bgr)
            self._put(
                COLOR_TOPIC,
                SCHEMA_COMPRESSED_IMAGE,
                {**base, "data": data, "format": self._color_format.value},
                seq,
            )

        if self._depth_encoding == "16UC1":
            ddata, step = depth_to_mm(depth).tobytes(), 2 * w
        else:
            d32 = np.nan_to_num(depth.astype("<f4"), nan=0.0, posinf=0.0, neginf=0.0)
            ddata, step = np.where(d32 > 0, d32, np.float32(0)).astype("<f4").tobytes(), 4 * w
        self._put(DEPTH_TOPIC, SCHEMA_RAW_IMAGE, {
            **base, "width": w, "height": h, "encoding": self._depth_encoding, "step": step,
            "data": ddata}, seq)  # fmt: skip

        q = matrix_to_quaternion(rot)
        t = c2w[:3, 3]
        self._put(POSE_TOPIC, SCHEMA_FRAME_TRANSFORM, {
            "stamp_ns": stamp, "parent_frame_id": WORLD_FRAME, "child_frame_id": CAMERA_FRAME,
            "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            "rotation": {k: float(v) for k, v in zip("xyzw", q, strict=True)}}, seq)  # fmt: skip

        if frame.instances is not None:
            inst = np.asarray(frame.instances)
            if inst.shape != (h, w):
                raise ValueError(f"instances must be ({h}, {w}), got {inst.shape}")
            self._put(GT_INSTANCES_TOPIC, SCHEMA_RAW_IMAGE, {
                **base, "width": w, "height": h, "encoding": "16UC1", "step": 2 * w,
                "data": inst.astype("<u2").tobytes()}, seq)  # fmt: skip

    def write_metadata(self, name: str, data: dict[str, str]) -> None:
        """An MCAP metadata record (string keys and values)."""
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def write_ground_truth(self, gt: GroundTruth) -> None:
        """The ``emqa.map`` (and ``emqa.tour``) metadata and the ``gt/*`` attachments."""
        g = gt.geom
        shape = (g.rows, g.cols)
        if gt.semantic_map.shape != shape or gt.instance_map.shape != shape:
            raise ValueError(
                f"maps must be {shape}, got semantic {gt.semantic_map.shape}, "
                f"instance {gt.instance_map.shape}"
            )
        self.write_metadata(MAP_METADATA, {
            "origin_x": repr(float(g.origin_x)), "origin_y": repr(float(g.origin_y)),
            "cell_m": repr(float(g.cell_m)), "rows": str(g.rows), "cols": str(g.cols),
            "rows_axis": "+y", "cols_axis": "+x", "up": "z"})  # fmt: skip
        if gt.tour_meta:
            self.write_metadata(TOUR_METADATA, gt.tour_meta)
        t = self._last_stamp or 0
        attachments = [
            (
                SEMANTIC_MAP_ATTACHMENT,
                "image/png",
                _encode(".png", gt.semantic_map.astype(np.uint8)),
            ),
            (
                INSTANCE_MAP_ATTACHMENT,
                "image/png",
                _encode(".png", gt.instance_map.astype(np.uint16)),
            ),
            (
                INSTANCES_ATTACHMENT,
                "application/json",
                json.dumps({str(k): v for k, v in sorted(gt.instances.items())}).encode(),
            ),
            (QUESTIONS_ATTACHMENT, "application/json", json.dumps(gt.questions).encode()),
        ]
        if gt.observed_map is not None:
            if gt.observed_map.shape != shape:
                raise ValueError(f"observed_map must be {shape}, got {gt.observed_map.shape}")
            png = _encode(".png", gt.observed_map.astype(np.uint8))
            attachments.append((OBSERVED_MAP_ATTACHMENT, "image/png", png))
        for name, media, data in attachments:
            self._writer.add_attachment(
                create_time=0, log_time=t, name=name, media_type=media, data=data
            )

    def close(self) -> None:
        """Write the summary and footer; closes the file when the writer opened it."""
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        if self._own:
            self._file.close()
        else:
            self._file.flush()


# ---------------------------------------------------------------------------------------------
# reading


def read_frames(
    src: Source,
    *,
    validate_crcs: bool = True,
    allow_truncated: bool = False,
    tolerance_s: float = 0.02,
    max_pose_gap_s: float = 0.5,
    max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
    strict: bool = False,
    roles: Roles = OWN_ROLES,
    static_out: dict[tuple[str, str], dict[str, Any]] | None = None,
) -> Iterator[TourFrame]:
    """The frames of a tour, in stamp order, streaming.

    One frame per colour image: depth (and gt instances) within ``tolerance_s``, the pose of the
    same stamp or slerp/lerp between the neighbours when they are at most ``max_pose_gap_s``
    apart, the latest calibration. Frames lacking depth, pose or calibration are skipped with a
    warning; a file with no usable frame raises InvalidTour naming what it holds. With ``strict``
    (what the service uses: nothing of a part is stored half) any unusable frame or pose message
    raises InvalidTour instead of being skipped.

    ``roles`` (``storage.sources.discover``) reads another recording's topics; its
    ``up_rotation`` turns every pose into a z-up world. ``static_out`` receives the static
    transforms read (parent, child) -> {translation, rotation} once the file is read.
    """
    census = Census()
    asm = FrameAssembler(int(tolerance_s * 1e9), int(max_pose_gap_s * 1e9), strict, roles)
    rot = None
    if roles.up_rotation != OWN_ROLES.up_rotation:
        rot = np.eye(4)
        rot[:3, :3] = roles.rotation
    state: dict[str, Any] = {}
    for record in iter_records(
        src,
        validate_crcs=validate_crcs,
        allow_truncated=allow_truncated,
        max_chunk_bytes=max_chunk_bytes,
        state=state,
    ):
        census.add(record)
        if isinstance(record, Message):
            ch = census.channels.get(record.channel_id)
            if ch is None:
                raise InvalidTour(f"message on unknown channel id {record.channel_id}")
            schema = census.schemas.get(ch.schema_id)
            for fields in asm.add(ch.topic, schema, ch.message_encoding, record):
                yield _frame(fields, rot)
    for fields in asm.finish():
        yield _frame(fields, rot)
    if static_out is not None:
        static_out.update(asm.static)
    asm.log_skips()
    if asm.emitted == 0:
        wanted = (roles.color, roles.depth, *roles.poses, roles.calibration)
        missing = [t for t in wanted if asm.seen.get(t, 0) == 0]
        if roles.static and not asm.seen.get(roles.poses[0] if roles.poses else "", 0):
            missing = [t for t in missing if t not in roles.poses]
        raise InvalidTour(
            f"no usable frames; topics found: {census.describe()}; "
            f"missing or unusable: {', '.join(missing) or 'none'}; {asm.skip_summary()}"
            + ("; file truncated" if "truncated" in state else "")
        )


def _frame(fields: tuple, rot: np.ndarray | None) -> TourFrame:
    frame = TourFrame(*fields)
    if rot is not None:
        frame.c2w = rot @ frame.c2w
    return frame


def _metadata_float(meta: dict[str, str], key: str) -> float:
    try:
        return float(meta[key])
    except (KeyError, ValueError):
        raise InvalidTour(
            f"{MAP_METADATA} has {key}={meta.get(key)!r}, expected a number"
        ) from None


def read_ground_truth(
    src: Source,
    *,
    validate_crcs: bool = True,
    allow_truncated: bool = False,
    max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES,
) -> GroundTruth | None:
    """The simulator ground truth of a tour file, or None when it has no ``emqa.map``."""
    meta: dict[str, dict[str, str]] = {}
    att: dict[str, bytes] = {}
    for record in iter_records(
        src,
        validate_crcs=validate_crcs,
        allow_truncated=allow_truncated,
        max_chunk_bytes=max_chunk_bytes,
        decode_chunks=False,
    ):
        if isinstance(record, Metadata):
            meta.setdefault(record.name, {}).update(record.metadata)
        elif isinstance(record, Attachment):
            att[record.name] = record.data
    if MAP_METADATA not in meta:
        return None
    m = meta[MAP_METADATA]
    axes = (m.get("rows_axis", "+y"), m.get("cols_axis", "+x"), m.get("up", "z"))
    if axes != ("+y", "+x", "z"):
        raise InvalidTour(
            f"{MAP_METADATA} declares rows_axis, cols_axis, up = {axes}; "
            "only ('+y', '+x', 'z') is supported"
        )
    geom = MapGeometry(
        _metadata_float(m, "origin_x"),
        _metadata_float(m, "origin_y"),
        _metadata_float(m, "cell_m"),
        int(_metadata_float(m, "rows")),
        int(_metadata_float(m, "cols")),
    )
    missing = [n for n in (SEMANTIC_MAP_ATTACHMENT, INSTANCE_MAP_ATTACHMENT) if n not in att]
    if missing:
        raise InvalidTour(
            f"{MAP_METADATA} present but attachments {missing} missing; found {sorted(att)}"
        )
    maps = []
    for name, dtype in ((SEMANTIC_MAP_ATTACHMENT, np.uint8), (INSTANCE_MAP_ATTACHMENT, np.uint16)):
        img = decode_image_gray16(att[name], name)
        if img.shape != (geom.rows, geom.cols) or img.dtype != dtype:
            raise InvalidTour(
                f"{name} is {img.shape} {img.dtype}, expected "
                f"({geom.rows}, {geom.cols}) {np.dtype(dtype)}"
            )
        maps.append(img)
    try:
        instances = {int(k): v for k, v in json.loads(att.get(INSTANCES_ATTACHMENT, b"{}")).items()}
        questions = json.loads(att.get(QUESTIONS_ATTACHMENT, b"[]"))
    except (ValueError, AttributeError) as e:
        raise InvalidTour(f"bad ground-truth JSON attachment: {type(e).__name__}: {e}") from None
    if not isinstance(questions, list):
        raise InvalidTour(f"{QUESTIONS_ATTACHMENT} holds a {type(questions).__name__}, not a list")
    observed = None
    if OBSERVED_MAP_ATTACHMENT in att:
        observed = decode_image_gray16(att[OBSERVED_MAP_ATTACHMENT], OBSERVED_MAP_ATTACHMENT)
        if observed.shape != (geom.rows, geom.cols):
            raise InvalidTour(
                f"{OBSERVED_MAP_ATTACHMENT} is {observed.shape}, "
                f"expected ({geom.rows}, {geom.cols})"
            )
        observed = observed > 0
    return GroundTruth(
        geom, maps[0], maps[1], instances, questions, dict(meta.get(TOUR_METADATA, {})), observed
    )


def read_summary(
    src: Source, *, validate_crcs: bool = True, max_chunk_bytes: int = DEFAULT_MAX_CHUNK_BYTES
) -> dict[str, Any]:
    """Topics (message counts, schema names, encodings), metadata and attachment names.

    Tolerant: reads what it can and reports a cut or corrupt file in ``error`` (``complete``
    False) rather than raising; only a file that is not MCAP at all raises InvalidTour.
    """
    census = Census()
    error: str | None = None
    n = 0
    try:
        for record in iter_records(
            src, validate_crcs=validate_crcs, max_chunk_bytes=max_chunk_bytes
        ):
            census.add(record)
            n += 1
    except InvalidTour as e:
        if n == 0:
            raise
        error = e.reason
    return {
        "topics": census.topics(),
        "metadata": census.metadata,
        "attachments": census.attachments,
        "complete": error is None,
        "error": error,
    }
