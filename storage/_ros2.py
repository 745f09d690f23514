"""ROS 2 messages (profile ``ros2``, schema encoding ``ros2msg``, message encoding ``cdr``) in
the dict shapes of ``storage._foxglove``, decoded with ``mcap_ros2``.

sensor_msgs/msg/Image -> RawImage, sensor_msgs/msg/CompressedImage -> CompressedImage,
sensor_msgs/msg/CameraInfo -> CameraCalibration, tf2_msgs/msg/TFMessage -> FrameTransforms,
geometry_msgs/msg/PoseStamped -> a transform from ``header.frame_id`` to the camera (empty child),
nav_msgs/msg/Odometry -> a transform from ``header.frame_id`` to ``child_frame_id``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mcap.records import Schema
from mcap_ros2.decoder import DecoderFactory

from storage._foxglove import MessageDecodeError
from storage.topics import (
    ROS_CAMERA_INFO,
    ROS_COMPRESSED_IMAGE,
    ROS_IMAGE,
    ROS_ODOMETRY,
    ROS_POSE_STAMPED,
    ROS_TF,
    SCHEMA_CALIBRATION,
    SCHEMA_COMPRESSED_IMAGE,
    SCHEMA_FRAME_TRANSFORM,
    SCHEMA_FRAME_TRANSFORMS,
    SCHEMA_RAW_IMAGE,
)

__all__ = ["ROS_SCHEMAS", "Ros2Decoder"]

# ROS 2 type -> the Foxglove schema whose dict shape it decodes to
ROS_SCHEMAS = {
    ROS_IMAGE: SCHEMA_RAW_IMAGE,
    ROS_COMPRESSED_IMAGE: SCHEMA_COMPRESSED_IMAGE,
    ROS_CAMERA_INFO: SCHEMA_CALIBRATION,
    ROS_TF: SCHEMA_FRAME_TRANSFORMS,
    ROS_POSE_STAMPED: SCHEMA_FRAME_TRANSFORM,
    ROS_ODOMETRY: SCHEMA_FRAME_TRANSFORM,
}


def _stamp(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _pose(parent: str, child: str, stamp: int, position: Any, rotation: Any) -> dict[str, Any]:
    return {
        "stamp_ns": stamp,
        "parent_frame_id": str(parent),
        "child_frame_id": str(child),
        "translation": [float(position.x), float(position.y), float(position.z)],
        "rotation": [float(rotation.x), float(rotation.y), float(rotation.z), float(rotation.w)],
    }


def _image(m: Any) -> dict[str, Any]:
    return {
        "stamp_ns": _stamp(m.header), "frame_id": str(m.header.frame_id), "width": int(m.width),
        "height": int(m.height), "encoding": str(m.encoding), "step": int(m.step),
        "data": bytes(m.data), "is_bigendian": bool(m.is_bigendian),
    }  # fmt: skip


def _compressed(m: Any) -> dict[str, Any]:
    data, fmt = bytes(m.data), str(m.format)
    if "compresseddepth" in fmt.lower():  # image_transport's depth plugin: a header, then png
        start = data.find(b"\x89PNG")
        if start < 0 or "16uc1" not in fmt.lower():
            raise MessageDecodeError(f"compressedDepth image {fmt!r}: only 16UC1 png is read")
        data = data[start:]
    return {"stamp_ns": _stamp(m.header), "frame_id": str(m.header.frame_id), "data": data,
            "format": fmt}  # fmt: skip


def _camera_info(m: Any) -> dict[str, Any]:
    return {"stamp_ns": _stamp(m.header), "frame_id": str(m.header.frame_id),
            "width": int(m.width), "height": int(m.height),
            "K": [float(v) for v in m.k]}  # fmt: skip


def _tf(m: Any) -> dict[str, Any]:
    out = [
        _pose(t.header.frame_id, t.child_frame_id, _stamp(t.header), t.transform.translation,
              t.transform.rotation)
        for t in m.transforms
    ]  # fmt: skip
    return {"stamp_ns": max((t["stamp_ns"] for t in out), default=0), "transforms": out}


def _pose_stamped(m: Any) -> dict[str, Any]:
    return _pose(m.header.frame_id, "", _stamp(m.header), m.pose.position, m.pose.orientation)


def _odometry(m: Any) -> dict[str, Any]:
    p = m.pose.pose
    return _pose(m.header.frame_id, m.child_frame_id, _stamp(m.header), p.position,
                 p.orientation)  # fmt: skip


_NORMALISE: dict[str, Callable[[Any], dict[str, Any]]] = {
    ROS_IMAGE: _image,
    ROS_COMPRESSED_IMAGE: _compressed,
    ROS_CAMERA_INFO: _camera_info,
    ROS_TF: _tf,
    ROS_POSE_STAMPED: _pose_stamped,
    ROS_ODOMETRY: _odometry,
}


class Ros2Decoder:
    """CDR messages of the types above to dicts; one generated decoder per schema."""

    def __init__(self) -> None:
        self._factory = DecoderFactory()
        self._decoders: dict[int, Callable[[bytes], Any]] = {}

    def decode(self, schema: Schema, data: bytes) -> dict[str, Any]:
        """The message as a dict (see the module docstring); MessageDecodeError on failure."""
        if schema.name not in _NORMALISE:
            raise MessageDecodeError(f"unsupported ROS 2 type {schema.name!r}")
        try:
            fn = self._decoders.get(schema.id)
            if fn is None:
                fn = self._factory.decoder_for("cdr", schema)
                if fn is None:
                    raise MessageDecodeError(
                        f"schema {schema.name!r} has encoding {schema.encoding!r}, not ros2msg"
                    )
                self._decoders[schema.id] = fn
            return _NORMALISE[schema.name](fn(data))
        except MessageDecodeError:
            raise
        except Exception as e:  # the CDR reader raises many kinds on malformed input
            raise MessageDecodeError(f"{type(e).__name__}: {e}") from None
