"""Encode and decode the Foxglove schemas of a tour, in protobuf or JSON.

Messages travel between this module and ``tourfile`` as plain dicts in the JSON shape of the
schema, except that ``timestamp`` is replaced by ``stamp_ns`` (int) and bytes fields hold
``bytes``. Pose-like messages decode to the FrameTransform shape (``parent_frame_id``,
``child_frame_id``, ``translation`` [x, y, z], ``rotation`` [x, y, z, w]): a PoseInFrame has an
empty child (the camera's frame, filled in by the reader), a FrameTransforms message decodes to
``{"stamp_ns", "transforms": [...]}``. Protobuf uses the compiled classes of
``foxglove_schemas_protobuf``; JSON follows Foxglove's JSON schemas (bytes as base64 strings,
times as ``{"sec", "nsec"}``).
"""

from __future__ import annotations

import base64
import binascii
import json
from typing import Any

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.descriptor_pb2 import FileDescriptorSet
from google.protobuf.message import DecodeError

from storage.topics import (
    SCHEMA_CALIBRATION,
    SCHEMA_COMPRESSED_IMAGE,
    SCHEMA_FRAME_TRANSFORM,
    SCHEMA_FRAME_TRANSFORMS,
    SCHEMA_POSE_IN_FRAME,
    SCHEMA_RAW_IMAGE,
)

__all__ = ["MessageDecodeError", "decode", "encode", "file_descriptor_set", "schema_record"]

_PROTO_CLASSES: dict[str, Any] = {
    SCHEMA_COMPRESSED_IMAGE: CompressedImage,
    SCHEMA_RAW_IMAGE: RawImage,
    SCHEMA_CALIBRATION: CameraCalibration,
    SCHEMA_FRAME_TRANSFORM: FrameTransform,
    SCHEMA_FRAME_TRANSFORMS: FrameTransforms,
    SCHEMA_POSE_IN_FRAME: PoseInFrame,
}


class MessageDecodeError(ValueError):
    """A message that does not decode under its schema."""


# ---------------------------------------------------------------------------------------------
# schemas


def file_descriptor_set(message_class: Any) -> bytes:
    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        for dep in fd.dependencies:
            if dep.name not in seen:
                seen.add(dep.name)
                add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


def _num(desc: str) -> dict:
    return {"type": "number", "description": desc}


def _int(desc: str) -> dict:
    return {"type": "integer", "minimum": 0, "description": desc}


def _str(desc: str) -> dict:
    return {"type": "string", "description": desc}


def _array(n: int | None, desc: str) -> dict:
    out: dict[str, Any] = {"type": "array", "items": {"type": "number"}, "description": desc}
    if n is not None:
        out.update(minItems=n, maxItems=n)
    return out


def _obj(title: str, props: dict[str, dict], desc: str) -> dict:
    return {"type": "object", "title": title, "properties": props, "description": desc}


_TIME = _obj(
    "time",
    {
        "sec": {"type": "integer", "minimum": 0},
        "nsec": {"type": "integer", "minimum": 0, "maximum": 999_999_999},
    },
    "Timestamp of the message",
)
_BYTES = {"type": "string", "contentEncoding": "base64"}
_OPTICAL = "Frame of reference; +x right, +y down, +z into the image (optical frame)"

_JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    SCHEMA_COMPRESSED_IMAGE: {
        "timestamp": _TIME,
        "frame_id": _str(_OPTICAL),
        "data": {**_BYTES, "description": "Compressed image data"},
        "format": _str("Image format (webp, jpeg, png)"),
    },
    SCHEMA_RAW_IMAGE: {
        "timestamp": _TIME,
        "frame_id": _str(_OPTICAL),
        "width": _int("Image width"),
        "height": _int("Image height"),
        "encoding": _str("Encoding of the raw image data (rgb8, 16UC1, 32FC1, ...)"),
        "step": _int("Byte length of a single row"),
        "data": {**_BYTES, "description": "Raw image data"},
    },
    SCHEMA_CALIBRATION: {
        "timestamp": _TIME,
        "frame_id": _str(_OPTICAL),
        "width": _int("Image width"),
        "height": _int("Image height"),
        "distortion_model": _str("Name of distortion model"),
        "D": _array(None, "Distortion parameters"),
        "K": _array(9, "Intrinsic camera matrix (3x3 row-major matrix)"),
        "R": _array(9, "Rectification matrix (3x3 row-major matrix)"),
        "P": _array(12, "Projection/camera matrix (3x4 row-major matrix)"),
    },
    SCHEMA_FRAME_TRANSFORM: {
        "timestamp": _TIME,
        "parent_frame_id": _str("Name of the parent frame"),
        "child_frame_id": _str("Name of the child frame"),
        "translation": _obj(
            "foxglove.Vector3", {k: _num(k) for k in "xyz"}, "Translation component"
        ),
        "rotation": _obj("foxglove.Quaternion", {k: _num(k) for k in "xyzw"}, "Rotation component"),
    },
}
_JSON_SCHEMAS[SCHEMA_FRAME_TRANSFORMS] = {
    "transforms": {
        "type": "array",
        "items": _obj(SCHEMA_FRAME_TRANSFORM, _JSON_SCHEMAS[SCHEMA_FRAME_TRANSFORM], "A transform"),
        "description": "Array of transforms",
    }
}
_JSON_SCHEMAS[SCHEMA_POSE_IN_FRAME] = {
    "timestamp": _TIME,
    "frame_id": _str("Frame of reference for pose position and orientation"),
    "pose": _obj(
        "foxglove.Pose",
        {
            "position": _obj("foxglove.Vector3", {k: _num(k) for k in "xyz"}, "Position"),
            "orientation": _obj("foxglove.Quaternion", {k: _num(k) for k in "xyzw"}, "Orientation"),
        },
        "Pose in 3D space",
    ),
}


def schema_record(name: str, json_encoding: bool) -> tuple[str, bytes]:
    """(schema encoding, schema data) to register ``name`` in an MCAP file."""
    if json_encoding:
        schema = {
            "title": name,
            "$comment": "after https://github.com/foxglove/schemas",
            "type": "object",
            "properties": _JSON_SCHEMAS[name],
        }
        return "jsonschema", json.dumps(schema, indent=1).encode()
    return "protobuf", file_descriptor_set(_PROTO_CLASSES[name])


# ---------------------------------------------------------------------------------------------
# encode


def encode(name: str, fields: dict[str, Any], json_encoding: bool) -> bytes:
    """Serialise one message of schema ``name`` (fields as described in the module docstring)."""
    stamp_ns = int(fields["stamp_ns"])
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    if json_encoding:
        out: dict[str, Any] = {"timestamp": {"sec": sec, "nsec": nsec}}
        for key, value in fields.items():
            if key == "stamp_ns":
                continue
            if isinstance(value, (bytes, bytearray, memoryview)):
                out[key] = base64.b64encode(value).decode("ascii")
            else:
                out[key] = value
        return json.dumps(out, separators=(",", ":")).encode()
    msg = _PROTO_CLASSES[name]()
    msg.timestamp.seconds = sec
    msg.timestamp.nanos = nsec
    for key, value in fields.items():
        if key == "stamp_ns":
            continue
        if isinstance(value, dict):
            sub = getattr(msg, key)
            for k, v in value.items():
                setattr(sub, k, v)
        elif isinstance(value, list):
            getattr(msg, key).extend(value)
        else:
            setattr(msg, key, value)
    return msg.SerializeToString()


# ---------------------------------------------------------------------------------------------
# decode


def _b64(value: Any, key: str) -> bytes:
    if not isinstance(value, str):
        raise MessageDecodeError(f"field {key!r} is {type(value).__name__}, expected base64 str")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError) as e:
        raise MessageDecodeError(f"field {key!r} is not valid base64: {e}") from None


def _json_stamp(obj: dict[str, Any]) -> int:
    ts = obj.get("timestamp") or {}
    if not isinstance(ts, dict):
        raise MessageDecodeError(f"timestamp is {ts!r}, expected {{'sec', 'nsec'}}")
    return int(ts.get("sec", 0)) * 1_000_000_000 + int(ts.get("nsec", 0))


def _decode_json(name: str, data: bytes) -> dict[str, Any]:
    return _decode_json_obj(name, json.loads(data))


def _decode_json_obj(name: str, obj: Any) -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise MessageDecodeError(
            f"a {name} JSON message must be an object, got {type(obj).__name__}"
        )
    out: dict[str, Any] = {"stamp_ns": _json_stamp(obj)}
    if name in (SCHEMA_COMPRESSED_IMAGE, SCHEMA_RAW_IMAGE, SCHEMA_CALIBRATION):
        out["frame_id"] = str(obj.get("frame_id", ""))
    if name == SCHEMA_COMPRESSED_IMAGE:
        out.update(data=_b64(obj.get("data", ""), "data"), format=str(obj.get("format", "")))
    elif name == SCHEMA_RAW_IMAGE:
        out.update(
            width=int(obj.get("width", 0)),
            height=int(obj.get("height", 0)),
            encoding=str(obj.get("encoding", "")),
            step=int(obj.get("step", 0)),
            data=_b64(obj.get("data", ""), "data"),
        )
    elif name == SCHEMA_CALIBRATION:
        out.update(
            width=int(obj.get("width", 0)),
            height=int(obj.get("height", 0)),
            K=[float(v) for v in obj.get("K", [])],
        )
    elif name == SCHEMA_FRAME_TRANSFORM:
        out.update(_json_transform(obj, "translation", "rotation"))
        out["parent_frame_id"] = str(obj.get("parent_frame_id", ""))
        out["child_frame_id"] = str(obj.get("child_frame_id", ""))
    elif name == SCHEMA_FRAME_TRANSFORMS:
        items = obj.get("transforms") or []
        if not isinstance(items, list) or not all(isinstance(t, dict) for t in items):
            raise MessageDecodeError("transforms must be a list of FrameTransform objects")
        out["transforms"] = [_decode_json_obj(SCHEMA_FRAME_TRANSFORM, t) for t in items]
    elif name == SCHEMA_POSE_IN_FRAME:
        pose = obj.get("pose") or {}
        if not isinstance(pose, dict):
            raise MessageDecodeError(f"pose is {pose!r}, expected an object")
        out.update(_json_transform(pose, "position", "orientation"))
        out["parent_frame_id"] = str(obj.get("frame_id", ""))
        out["child_frame_id"] = ""
    return out


def _json_transform(obj: dict[str, Any], tkey: str, rkey: str) -> dict[str, Any]:
    tr = obj.get(tkey) or {}
    rot = obj.get(rkey)
    rot = {"w": 1.0} if rot is None else rot
    if not isinstance(tr, dict) or not isinstance(rot, dict):
        raise MessageDecodeError(f"{tkey} and {rkey} must be objects")
    return {
        "translation": [float(tr.get(k, 0.0)) for k in "xyz"],
        "rotation": [float(rot.get(k, 0.0)) for k in "xyzw"],
    }


def _decode_protobuf(name: str, data: bytes) -> dict[str, Any]:
    msg = _PROTO_CLASSES[name]()
    msg.ParseFromString(data)
    if name == SCHEMA_FRAME_TRANSFORMS:  # no timestamp of its own
        return {"stamp_ns": 0, "transforms": [_proto_transform(t) for t in msg.transforms]}
    out: dict[str, Any] = {"stamp_ns": msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos}
    if name in (SCHEMA_COMPRESSED_IMAGE, SCHEMA_RAW_IMAGE, SCHEMA_CALIBRATION):
        out["frame_id"] = msg.frame_id
    if name == SCHEMA_COMPRESSED_IMAGE:
        out.update(data=msg.data, format=msg.format)
    elif name == SCHEMA_RAW_IMAGE:
        out.update(
            width=msg.width,
            height=msg.height,
            encoding=msg.encoding,
            step=msg.step,
            data=msg.data,
        )
    elif name == SCHEMA_CALIBRATION:
        out.update(width=msg.width, height=msg.height, K=list(msg.K))
    elif name == SCHEMA_FRAME_TRANSFORM:
        out.update(_proto_transform(msg))
    elif name == SCHEMA_POSE_IN_FRAME:
        p, r = msg.pose.position, msg.pose.orientation
        out.update(parent_frame_id=msg.frame_id, child_frame_id="",
                   translation=[p.x, p.y, p.z], rotation=[r.x, r.y, r.z, r.w])  # fmt: skip
    return out


def _proto_transform(msg: Any) -> dict[str, Any]:
    t, r = msg.translation, msg.rotation
    return {
        "stamp_ns": msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos,
        "parent_frame_id": msg.parent_frame_id,
        "child_frame_id": msg.child_frame_id,
        "translation": [t.x, t.y, t.z],
        "rotation": [r.x, r.y, r.z, r.w],
    }


def decode(name: str, message_encoding: str, data: bytes) -> dict[str, Any]:
    """Decode one message of schema ``name``; raises MessageDecodeError on any malformation."""
    if name not in _PROTO_CLASSES:
        raise MessageDecodeError(f"unsupported schema {name!r}")
    try:
        if message_encoding == "json":
            return _decode_json(name, data)
        if message_encoding == "protobuf":
            return _decode_protobuf(name, data)
    except MessageDecodeError:
        raise
    except (DecodeError, ValueError, TypeError, AttributeError, OverflowError) as e:
        raise MessageDecodeError(f"{type(e).__name__}: {e}") from None
    raise MessageDecodeError(f"unsupported message encoding {message_encoding!r}")
