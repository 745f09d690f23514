"""Recordings as they come: which topic is the colour, depth, calibration and pose of a tour.

Our own tours use fixed topics (``storage.topics``). Another recording (Foxglove schemas in
protobuf or JSON, or ROS 2 in CDR) is read by role: ``discover`` looks at its channels and the
first message of each image channel and picks, per role, the one topic of a fitting schema, or
takes the topic named in ``SourceOptions`` when there are several (or to override). The result,
``Roles``, is what the reader needs and what a tour keeps so that its later parts and a restart
read the same way. See docs/tour-format.md ("Bringing your own recording").
"""

from __future__ import annotations

import enum
import json
from dataclasses import asdict, dataclass, replace
from typing import Any

import cv2
import numpy as np
from mcap.records import Channel, Message, Schema

from storage import _foxglove
from storage._mcapstream import Source, iter_records
from storage._ros2 import ROS_SCHEMAS, Ros2Decoder
from storage.exceptions import InvalidTour
from storage.topics import (
    CALIBRATION_TOPIC,
    CAMERA_FRAME,
    COLOR_TOPIC,
    DEPTH_TOPIC,
    GT_INSTANCES_TOPIC,
    POSE_TOPIC,
    SCHEMA_CALIBRATION,
    SCHEMA_COMPRESSED_IMAGE,
    SCHEMA_FRAME_TRANSFORM,
    SCHEMA_FRAME_TRANSFORMS,
    SCHEMA_POSE_IN_FRAME,
    SCHEMA_RAW_IMAGE,
    WORLD_FRAME,
)

__all__ = [
    "OWN_ROLES",
    "SOURCE_PARAMETERS",
    "Roles",
    "SourceOptions",
    "Up",
    "discover",
    "kind_of",
]

SOURCE_PARAMETERS = (
    "color_topic", "depth_topic", "calibration_topic", "pose_topic", "camera_frame", "up",
)  # fmt: skip

_IMAGE_KINDS = (SCHEMA_COMPRESSED_IMAGE, SCHEMA_RAW_IMAGE)
_TRANSFORM_KINDS = (SCHEMA_FRAME_TRANSFORM, SCHEMA_FRAME_TRANSFORMS)
_DEPTH_ENCODINGS = ("16UC1", "mono16", "32FC1")
_IDENTITY = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


class Up(enum.StrEnum):
    """The recording's world up axis: +z (REP 103), +y, -y, or estimated (``auto``)."""

    Z = "z"
    Y = "y"
    NEG_Y = "-y"
    AUTO = "auto"


@dataclass(frozen=True)
class SourceOptions:
    """What a client may say about a recording (the ingest endpoints' query parameters)."""

    color_topic: str | None = None
    depth_topic: str | None = None
    calibration_topic: str | None = None
    pose_topic: str | None = None
    camera_frame: str | None = None
    up: Up = Up.Z

    def to_dict(self) -> dict[str, str]:
        return {k: str(v) for k, v in asdict(self).items() if v is not None}

    @classmethod
    def from_query(cls, query: Any) -> SourceOptions:
        """From a mapping of query parameters; InvalidTour naming a bad value."""
        up = query.get("up", "z")
        try:
            up_axis = Up(up)
        except ValueError:
            raise InvalidTour(
                f"up={up!r}: expected one of {', '.join(u.value for u in Up)}"
            ) from None
        vals = {n: query.get(n) or None for n in SOURCE_PARAMETERS if n != "up"}
        return cls(**vals, up=up_axis)


@dataclass(frozen=True)
class Roles:
    """The resolved reading of a recording: topics per role, the camera's frame, the frame
    its chain of transforms ends at (None: the root of the tree), the transforms accepted on the
    pose topics (None: all), the world rotation that makes +z up (row-major 3x3), and the static
    transforms seen in the first part."""

    color: str
    depth: str
    calibration: str
    poses: tuple[str, ...]
    static: tuple[str, ...] = ()
    instances: str | None = None
    camera_frame: str | None = None
    world_frame: str | None = None
    only_edge: tuple[str, str] | None = None
    up: Up = Up.Z
    up_rotation: tuple[float, ...] = _IDENTITY
    # (parent, child, translation xyz, rotation xyzw) of the static transforms the first part
    # had (/tf_static is often recorded once: later parts may lack it)
    static_transforms: tuple[tuple[str, str, tuple[float, ...], tuple[float, ...]], ...] = ()

    @property
    def rotation(self) -> np.ndarray:
        """(3, 3) float64 world rotation applied to every pose."""
        return np.asarray(self.up_rotation, np.float64).reshape(3, 3)

    def with_rotation(self, rot: np.ndarray) -> Roles:
        return replace(self, up_rotation=tuple(float(v) for v in np.asarray(rot).ravel()))

    def role_of(self, topic: str) -> str | None:
        if topic == self.color:
            return "color"
        if topic == self.depth:
            return "depth"
        if topic == self.calibration:
            return "calibration"
        if topic in self.poses or topic in self.static:
            return "pose"
        if self.instances is not None and topic == self.instances:
            return "instances"
        return None

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> Roles:
        d = json.loads(text)
        d["poses"], d["static"] = tuple(d["poses"]), tuple(d["static"])
        d["up_rotation"] = tuple(d["up_rotation"])
        d["up"] = Up(d["up"])
        if d.get("only_edge") is not None:
            d["only_edge"] = tuple(d["only_edge"])
        d["static_transforms"] = tuple(
            (p, c, tuple(t), tuple(q)) for p, c, t, q in d.get("static_transforms", ())
        )
        return cls(**d)


OWN_ROLES = Roles(
    color=COLOR_TOPIC, depth=DEPTH_TOPIC, calibration=CALIBRATION_TOPIC, poses=(POSE_TOPIC,),
    instances=GT_INSTANCES_TOPIC, camera_frame=CAMERA_FRAME, world_frame=WORLD_FRAME,
    only_edge=(WORLD_FRAME, CAMERA_FRAME),
)  # fmt: skip


def kind_of(schema: Schema | None, message_encoding: str) -> str | None:
    """The Foxglove schema a channel's messages decode to (ROS 2 types mapped), or None."""
    if schema is None:
        return None
    if message_encoding == "cdr":
        return ROS_SCHEMAS.get(schema.name)
    if message_encoding in ("protobuf", "json") and schema.name in (
        *_IMAGE_KINDS, SCHEMA_CALIBRATION, *_TRANSFORM_KINDS, SCHEMA_POSE_IN_FRAME,
    ):  # fmt: skip
        return schema.name
    return None


@dataclass
class _Channel:
    topic: str
    schema: str
    encoding: str
    kind: str | None
    messages: int = 0
    first: dict[str, Any] | None = None  # the first message decoded (images, calibration)

    def describe(self) -> str:
        return f"{self.topic} ({self.schema or 'no schema'}, {self.encoding}, {self.messages})"

    @property
    def image_role(self) -> str | None:
        """'color' or 'depth' from the first image's encoding or format."""
        m = self.first
        if self.kind not in _IMAGE_KINDS or m is None:
            return None
        if self.kind == SCHEMA_RAW_IMAGE:
            return "depth" if m.get("encoding") in _DEPTH_ENCODINGS else "color"
        fmt = str(m.get("format", "")).lower()
        if "compresseddepth" in fmt or "16uc1" in fmt or "32fc1" in fmt:
            return "depth"
        img = cv2.imdecode(np.frombuffer(m.get("data", b""), np.uint8), cv2.IMREAD_UNCHANGED)
        if img is not None and img.ndim == 2 and img.dtype == np.uint16:
            return "depth"
        return "color"


def _decode_first(ch: _Channel, schema: Schema, data: bytes, ros: Ros2Decoder) -> None:
    try:
        if ch.encoding == "cdr":
            ch.first = ros.decode(schema, data)
        else:
            ch.first = _foxglove.decode(schema.name, ch.encoding, data)
    except _foxglove.MessageDecodeError as e:
        raise InvalidTour(
            f"the first message on {ch.topic} does not decode as {schema.name} ({ch.encoding}): {e}"
        ) from None


def _census(src: Source, **read_kw: Any) -> dict[str, _Channel]:
    schemas: dict[int, Schema] = {}
    by_id: dict[int, tuple[_Channel, Schema | None]] = {}
    ros = Ros2Decoder()
    for r in iter_records(src, **read_kw):
        if isinstance(r, Schema):
            schemas.setdefault(r.id, r)
        elif isinstance(r, Channel) and r.id not in by_id:  # (the summary repeats them)
            s = schemas.get(r.schema_id)
            ch = _Channel(r.topic, s.name if s else "", r.message_encoding,
                          kind_of(s, r.message_encoding))  # fmt: skip
            by_id[r.id] = (ch, s)
        elif isinstance(r, Message) and r.channel_id in by_id:
            ch, s = by_id[r.channel_id]
            ch.messages += 1
            if (
                ch.first is None
                and s is not None
                and ch.kind in (*_IMAGE_KINDS, SCHEMA_CALIBRATION)
            ):
                _decode_first(ch, s, r.data, ros)
    out: dict[str, _Channel] = {}
    for c, _ in by_id.values():  # one per topic: the one with messages
        if c.topic not in out or c.messages > out[c.topic].messages:
            out[c.topic] = c
    return out


def _is_tf(ch: _Channel) -> bool:
    """A channel of transforms between named frames (FrameTransform(s), TFMessage)."""
    return ch.kind == SCHEMA_FRAME_TRANSFORMS or (
        ch.kind == SCHEMA_FRAME_TRANSFORM and ch.encoding != "cdr"
    )


def _is_pose(ch: _Channel) -> bool:
    """A channel of poses (PoseInFrame, PoseStamped, Odometry)."""
    return ch.kind == SCHEMA_POSE_IN_FRAME or (
        ch.kind == SCHEMA_FRAME_TRANSFORM and ch.encoding == "cdr"
    )


def _pick(role: str, asked: str | None, fits: list[_Channel], channels: dict[str, _Channel],
          param: str, want: str) -> _Channel:  # fmt: skip
    found = "; ".join(c.describe() for c in channels.values()) or "no topics"
    if asked is not None:
        ch = channels.get(asked)
        if ch is None:
            raise InvalidTour(f"{param}={asked!r}: no such topic; topics found: {found}")
        if ch not in fits:
            raise InvalidTour(f"{param}={asked!r} has {ch.schema} ({ch.encoding}), not {want}")
        return ch
    if len(fits) == 1:
        return fits[0]
    if not fits:
        raise InvalidTour(f"no {role} topic: no channel with {want}; topics found: {found}")
    raise InvalidTour(
        f"several {role} topics ({', '.join(c.topic for c in fits)}); choose one with {param}=TOPIC"
    )


def discover(src: Source, opts: SourceOptions | None = None, **read_kw: Any) -> Roles:
    """The roles of a recording's topics (see the module docstring); InvalidTour saying what
    was found and what is missing or ambiguous."""
    opts = opts or SourceOptions()
    channels = _census(src, **read_kw)
    asked_topics = (opts.color_topic, opts.depth_topic, opts.calibration_topic, opts.pose_topic)
    own = [channels[t] for t in (COLOR_TOPIC, DEPTH_TOPIC, CALIBRATION_TOPIC, POSE_TOPIC)
           if t in channels and channels[t].encoding != "cdr"]  # fmt: skip
    if all(a is None for a in asked_topics) and own:  # our own format (perhaps broken)
        roles = OWN_ROLES
        if opts.camera_frame is not None:
            roles = replace(roles, camera_frame=opts.camera_frame,
                            only_edge=(WORLD_FRAME, opts.camera_frame))  # fmt: skip
        return replace(roles, up=opts.up)
    images = [c for c in channels.values() if c.kind in _IMAGE_KINDS]
    colors = [c for c in images if c.image_role == "color" and c.topic != GT_INSTANCES_TOPIC]
    depths = [c for c in images if c.image_role == "depth" and c.topic != GT_INSTANCES_TOPIC]
    color = _pick(
        "colour",
        opts.color_topic,
        images if opts.color_topic else colors,
        channels,
        "color_topic",
        "an image schema with a colour encoding",
    )
    depth = _pick(
        "depth",
        opts.depth_topic,
        images if opts.depth_topic else depths,
        channels,
        "depth_topic",
        "an image schema with 16UC1, mono16 or 32FC1 depth",
    )
    calibs = [c for c in channels.values() if c.kind == SCHEMA_CALIBRATION]
    color_frame = str((color.first or {}).get("frame_id", ""))
    if opts.calibration_topic is None and len(calibs) > 1:  # the one of the colour camera
        same = [c for c in calibs if (c.first or {}).get("frame_id") == color_frame]
        calibs = same if len(same) == 1 else calibs
    calib = _pick(
        "calibration",
        opts.calibration_topic,
        calibs,
        channels,
        "calibration_topic",
        "foxglove.CameraCalibration or sensor_msgs/msg/CameraInfo",
    )
    tfs = [c for c in channels.values() if _is_tf(c)]
    static = tuple(c.topic for c in tfs if c.topic.rstrip("/").endswith("tf_static"))
    if opts.pose_topic is not None:
        p = _pick(
            "pose",
            opts.pose_topic,
            [c for c in channels.values() if _is_tf(c) or _is_pose(c)],
            channels,
            "pose_topic",
            "a transform or pose schema",
        )
        dynamic: tuple[str, ...] = () if p.topic in static else (p.topic,)
    else:
        dynamic = tuple(c.topic for c in tfs if c.topic not in static)
        if not dynamic:  # static transforms alone do not move a camera: a pose topic does
            p = _pick("pose", None, [c for c in channels.values() if _is_pose(c)], channels,
                      "pose_topic", "foxglove.FrameTransform(s), foxglove.PoseInFrame, "
                      "tf2_msgs/msg/TFMessage, geometry_msgs/msg/PoseStamped or "
                      "nav_msgs/msg/Odometry")  # fmt: skip
            dynamic = (p.topic,)
    camera = opts.camera_frame or color_frame or None
    return Roles(color=color.topic, depth=depth.topic, calibration=calib.topic,
                 poses=dynamic, static=static, camera_frame=camera, up=opts.up)  # fmt: skip
