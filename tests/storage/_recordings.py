"""Converters for the tests: the frames of one generated tour written as other people's
recordings, with the public writers (mcap's Writer, mcap_ros2's Writer, foxglove_schemas_protobuf).

Each writes colour, depth, calibration and poses on topics of its own naming; the poses are
either the camera's directly or a tf chain map -> odom -> base_link -> camera_link ->
camera_color_optical_frame whose last two links are static, composed to give the same camera.
"""

from __future__ import annotations

import base64
import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.writer import Writer
from mcap_ros2.writer import Writer as Ros2Writer

from storage._foxglove import file_descriptor_set, schema_record
from storage._geometry import matrix_to_quaternion
from storage.tourfile import TourFrame

OPTICAL = "camera_color_optical_frame"
CHAIN = ("map", "odom", "base_link", "camera_link", OPTICAL)
STATIC_LINKS = (("base_link", "camera_link"), ("camera_link", OPTICAL))


def _rt(rot: np.ndarray, t: Sequence[float]) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = rot, t
    return m


def _rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


# camera_link (x forward, y left, z up) -> optical (x right, y down, z forward), REP 103
LINK_TO_OPTICAL = _rt(np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0.0]]), (0, 0, 0))
BASE_TO_LINK = _rt(_rz(0.1), (0.12, -0.03, 1.05))


def map_odom_at(t_ns: int) -> np.ndarray:
    """A drifting odometry frame: turning and moving at constant rates (so that lerp + slerp
    between any two of its stamps is exact)."""
    s = t_ns / 1e9
    return _rt(_rz(0.3 + 0.1 * s), (0.5 + 0.2 * s, -0.2, 0.0))


def chain_transforms(c2w: np.ndarray, t_ns: int) -> dict[tuple[str, str], np.ndarray]:
    """parent <- child transforms at ``t_ns`` whose chain map -> ... -> optical is ``c2w``."""
    map_odom = map_odom_at(t_ns)
    odom_base = np.linalg.inv(map_odom) @ c2w @ np.linalg.inv(BASE_TO_LINK @ LINK_TO_OPTICAL)
    return {
        ("map", "odom"): map_odom,
        ("odom", "base_link"): odom_base,
        STATIC_LINKS[0]: BASE_TO_LINK,
        STATIC_LINKS[1]: LINK_TO_OPTICAL,
    }


def _tq(m: np.ndarray, order: str = "xyzw") -> tuple[list[float], list[float]]:
    q = matrix_to_quaternion(m[:3, :3])  # x, y, z, w
    if order == "wxyz":  # the mistake: (w, x, y, z) written where (x, y, z, w) is meant
        q = np.array([q[3], q[0], q[1], q[2]])
    return [float(v) for v in m[:3, 3]], [float(v) for v in q]


def color_bytes(rgb: np.ndarray, encoding: str) -> tuple[bytes, int]:
    """Raw colour pixels and row step in ``encoding`` (rgb8, bgr8)."""
    px = rgb if encoding == "rgb8" else rgb[..., ::-1]
    return np.ascontiguousarray(px).tobytes(), 3 * rgb.shape[1]


def depth_bytes(depth_m: np.ndarray, encoding: str, scale: float = 1.0) -> tuple[bytes, int]:
    """Raw depth and row step: 16UC1/mono16 millimetres or 32FC1 metres (times ``scale``)."""
    w = depth_m.shape[1]
    if encoding == "32FC1":
        return (depth_m.astype("<f4") * np.float32(scale)).tobytes(), 4 * w
    mm = np.clip(np.rint(depth_m.astype(np.float64) * 1000 * scale), 0, 65535)
    return mm.astype("<u2").tobytes(), 2 * w


def _png(rgb: np.ndarray) -> bytes:
    return cv2.imencode(".png", rgb[..., ::-1])[1].tobytes()


# ---------------------------------------------------------------------------------------------
# Foxglove schemas, protobuf or JSON


class _Fox:
    def __init__(self, path: Path, json_encoding: bool) -> None:
        self.f = open(path, "wb")  # noqa: SIM115
        self.w = Writer(self.f)
        self.w.start(profile="", library="test-recorder")
        self.json = json_encoding
        self.channels: dict[str, int] = {}

    def put(self, topic: str, schema: str, msg: Any, t: int, fields: dict) -> None:
        if topic not in self.channels:
            if self.json:
                enc, data = schema_record(schema, True)
            else:
                enc, data = "protobuf", file_descriptor_set(type(msg))
            sid = self.w.register_schema(schema, enc, data)
            self.channels[topic] = self.w.register_channel(
                topic, "json" if self.json else "protobuf", sid
            )
        data = json.dumps(fields).encode() if self.json else msg.SerializeToString()
        self.w.add_message(self.channels[topic], log_time=t, data=data, publish_time=t)

    def close(self) -> None:
        self.w.finish()
        self.f.close()


def _stamp_json(t: int) -> dict[str, int]:
    return {"sec": t // 10**9, "nsec": t % 10**9}


def _b64(b: bytes) -> str:
    return base64.b64encode(b).decode()


def write_foxglove(
    frames: list[TourFrame],
    path: Path,
    *,
    json_encoding: bool = False,
    color: str = "png",
    depth: str = "16UC1",
    pose: str = "transform",
    edit_pose: Callable[[np.ndarray], np.ndarray] | None = None,
    quat_order: str = "xyzw",
    depth_scale: float = 1.0,
    calibration: bool = True,
) -> Path:
    """The frames in Foxglove schemas on /cam/* topics; ``color`` png, jpeg, rgb8 or bgr8;
    ``pose`` 'transform' (FrameTransform world->cam), 'pose_in_frame', or 'chain'
    (FrameTransforms on /tf and /tf_static)."""
    out = _Fox(path, json_encoding)
    frame_id = OPTICAL if pose == "chain" else "cam"
    for i, f in enumerate(frames):
        t, h, w = f.stamp_ns, f.intr.height, f.intr.width
        sec, nsec = divmod(t, 10**9)

        def ts(msg: Any, sec: int = sec, nsec: int = nsec) -> Any:
            msg.timestamp.seconds, msg.timestamp.nanos = sec, nsec
            return msg

        def raw(topic: str, encoding: str, data: bytes, step: int, t: int = t, w: int = w,
                h: int = h) -> None:  # fmt: skip
            m = ts(RawImage(frame_id=frame_id, width=w, height=h, encoding=encoding, step=step,
                            data=data))  # fmt: skip
            fields = dict(timestamp=_stamp_json(t), frame_id=frame_id, width=w, height=h,
                          encoding=encoding, step=step, data=_b64(data))  # fmt: skip
            out.put(topic, "foxglove.RawImage", m, t, fields)

        if i == 0 and calibration:
            k = [float(v) for v in f.intr.K.ravel()]
            m = ts(CameraCalibration(frame_id=frame_id, width=w, height=h, K=k))
            out.put(
                "/cam/info",
                "foxglove.CameraCalibration",
                m,
                t,
                dict(timestamp=_stamp_json(t), frame_id=frame_id, width=w, height=h, K=k),
            )
        if color in ("png", "jpeg"):
            data = _png(f.rgb) if color == "png" else cv2.imencode(".jpg", f.rgb[..., ::-1])[1]
            data = bytes(data)
            m = ts(CompressedImage(frame_id=frame_id, format=color, data=data))
            fields = dict(
                timestamp=_stamp_json(t), frame_id=frame_id, format=color, data=_b64(data)
            )
            out.put("/cam/image", "foxglove.CompressedImage", m, t, fields)
        else:
            raw("/cam/image", color, *color_bytes(f.rgb, color))
        raw("/cam/depth", depth, *depth_bytes(f.depth_m, depth, depth_scale))
        c2w = f.c2w if edit_pose is None else edit_pose(f.c2w)
        if pose == "chain":
            links = chain_transforms(c2w, f.stamp_ns)
            for topic, keys in (
                ("/tf_static", STATIC_LINKS),
                ("/tf", (("map", "odom"), ("odom", "base_link"))),
            ):
                if topic == "/tf_static" and i > 0:
                    continue
                msgs, jsons = [], []
                for parent, child in keys:
                    tr, q = _tq(links[(parent, child)], quat_order)
                    ft = ts(FrameTransform(parent_frame_id=parent, child_frame_id=child))
                    ft.translation.x, ft.translation.y, ft.translation.z = tr
                    ft.rotation.x, ft.rotation.y, ft.rotation.z, ft.rotation.w = q
                    msgs.append(ft)
                    jsons.append(
                        dict(
                            timestamp=_stamp_json(t),
                            parent_frame_id=parent,
                            child_frame_id=child,
                            translation=dict(zip("xyz", tr, strict=True)),
                            rotation=dict(zip("xyzw", q, strict=True)),
                        )
                    )
                out.put(
                    topic,
                    "foxglove.FrameTransforms",
                    FrameTransforms(transforms=msgs),
                    t,
                    dict(transforms=jsons),
                )
            continue
        tr, q = _tq(c2w, quat_order)
        if pose == "pose_in_frame":
            m = ts(PoseInFrame(frame_id="world"))
            p, o = m.pose.position, m.pose.orientation
            p.x, p.y, p.z = tr
            o.x, o.y, o.z, o.w = q
            out.put(
                "/cam/pose",
                "foxglove.PoseInFrame",
                m,
                t,
                dict(
                    timestamp=_stamp_json(t),
                    frame_id="world",
                    pose=dict(
                        position=dict(zip("xyz", tr, strict=True)),
                        orientation=dict(zip("xyzw", q, strict=True)),
                    ),
                ),
            )
        else:
            m = ts(FrameTransform(parent_frame_id="world", child_frame_id=frame_id))
            m.translation.x, m.translation.y, m.translation.z = tr
            m.rotation.x, m.rotation.y, m.rotation.z, m.rotation.w = q
            out.put(
                "/cam/pose",
                "foxglove.FrameTransform",
                m,
                t,
                dict(
                    timestamp=_stamp_json(t),
                    parent_frame_id="world",
                    child_frame_id=frame_id,
                    translation=dict(zip("xyz", tr, strict=True)),
                    rotation=dict(zip("xyzw", q, strict=True)),
                ),
            )
    out.close()
    return path


# ---------------------------------------------------------------------------------------------
# ROS 2

_TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
_HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
_VEC = "MSG: geometry_msgs/Vector3\nfloat64 x\nfloat64 y\nfloat64 z\n"
_POINT = "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
_QUAT = "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
_POSE = (
    "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
)
_SEP = "=" * 80 + "\n"


def _def(body: str, *deps: str) -> str:
    return body + "".join(_SEP + d for d in deps)


MSGDEFS = {
    "sensor_msgs/msg/Image": _def(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\n"
        "uint8 is_bigendian\nuint32 step\nuint8[] data\n",
        _HEADER,
        _TIME,
    ),
    "sensor_msgs/msg/CompressedImage": _def(
        "std_msgs/Header header\nstring format\nuint8[] data\n", _HEADER, _TIME
    ),
    "sensor_msgs/msg/CameraInfo": _def(
        "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\n"
        "float64[] d\nfloat64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\n"
        "uint32 binning_y\nsensor_msgs/RegionOfInterest roi\n",
        _HEADER,
        _TIME,
        "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
        "uint32 width\nbool do_rectify\n",
    ),
    "tf2_msgs/msg/TFMessage": _def(
        "geometry_msgs/TransformStamped[] transforms\n",
        "MSG: geometry_msgs/TransformStamped\nstd_msgs/Header header\nstring child_frame_id\n"
        "geometry_msgs/Transform transform\n",
        _HEADER,
        _TIME,
        "MSG: geometry_msgs/Transform\ngeometry_msgs/Vector3 translation\n"
        "geometry_msgs/Quaternion rotation\n",
        _VEC,
        _QUAT,
    ),
    "geometry_msgs/msg/PoseStamped": _def(
        "std_msgs/Header header\ngeometry_msgs/Pose pose\n", _HEADER, _TIME, _POSE, _POINT, _QUAT
    ),
    "nav_msgs/msg/Odometry": _def(
        "std_msgs/Header header\nstring child_frame_id\ngeometry_msgs/PoseWithCovariance pose\n"
        "geometry_msgs/TwistWithCovariance twist\n",
        _HEADER,
        _TIME,
        "MSG: geometry_msgs/PoseWithCovariance\ngeometry_msgs/Pose pose\nfloat64[36] covariance\n",
        _POSE,
        _POINT,
        _QUAT,
        "MSG: geometry_msgs/TwistWithCovariance\ngeometry_msgs/Twist twist\n"
        "float64[36] covariance\n",
        "MSG: geometry_msgs/Twist\ngeometry_msgs/Vector3 linear\ngeometry_msgs/Vector3 angular\n",
        _VEC,
    ),
}


def _header(t: int, frame: str) -> dict:
    return {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": frame}


def _transform(t: int, parent: str, child: str, m: np.ndarray, order: str) -> dict:
    tr, q = _tq(m, order)
    return {
        "header": _header(t, parent),
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", tr, strict=True)),
            "rotation": dict(zip("xyzw", q, strict=True)),
        },
    }


def write_ros2(
    frames: list[TourFrame],
    path: Path,
    *,
    color: str = "rgb8",
    depth: str = "16UC1",
    pose: str = "tf",
    edit_pose: Callable[[np.ndarray], np.ndarray] | None = None,
    quat_order: str = "xyzw",
    depth_scale: float = 1.0,
    calibration: bool = True,
    static: bool = True,
    big_endian: bool = False,
    depth_frame: str = OPTICAL,
    k_scale: float = 1.0,
    odom_between: bool = False,
    odom_offset_ns: int = 15_000_000,
    odom_every: int = 0,
) -> Path:
    """The frames as a ROS 2 bag: /camera/color/image_raw (Image ``color`` or
    CompressedImage png), /camera/depth/image_rect_raw, /camera/color/camera_info; poses
    ``pose``: 'tf' (the chain on /tf and /tf_static), 'pose_stamped' (/camera/pose of the
    optical frame in map) or 'odometry' (/odom map -> base_link, plus the static part);
    ``static=False`` leaves /tf_static out; ``big_endian`` writes depth big-endian;
    ``depth_frame`` names the depth images' frame; ``k_scale`` multiplies the camera matrix;
    ``odom_between`` publishes map -> odom on its own, ``odom_offset_ns`` before and after each
    frame (not at the frames' stamps: the reader must interpolate it), or with ``odom_every``
    k > 0 at the stamps of every k-th frame (and the last) only."""
    with open(path, "wb") as fh:
        w = Ros2Writer(fh)
        sch = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}
        for i, f in enumerate(frames):
            t, h, wd = f.stamp_ns, f.intr.height, f.intr.width
            hdr = _header(t, OPTICAL)
            if i == 0 and calibration:
                k = [float(v) * k_scale for v in f.intr.K.ravel()]
                p = [k[0], 0.0, k[2], 0.0, 0.0, k[4], k[5], 0.0, 0.0, 0.0, 1.0, 0.0]
                w.write_message(
                    "/camera/color/camera_info",
                    sch["sensor_msgs/msg/CameraInfo"],
                    {
                        "header": hdr,
                        "height": h,
                        "width": wd,
                        "distortion_model": "plumb_bob",
                        "d": [0.0] * 5,
                        "k": k,
                        "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0],
                        "p": p,
                        "binning_x": 0,
                        "binning_y": 0,
                        "roi": {
                            "x_offset": 0,
                            "y_offset": 0,
                            "height": 0,
                            "width": 0,
                            "do_rectify": False,
                        },
                    },
                    log_time=t,
                    publish_time=t,
                )
            if color == "png":
                w.write_message(
                    "/camera/color/image_raw",
                    sch["sensor_msgs/msg/CompressedImage"],
                    {"header": hdr, "format": "png", "data": _png(f.rgb)},
                    log_time=t,
                    publish_time=t,
                )
            else:
                data, step = color_bytes(f.rgb, color)
                w.write_message(
                    "/camera/color/image_raw",
                    sch["sensor_msgs/msg/Image"],
                    {
                        "header": hdr,
                        "height": h,
                        "width": wd,
                        "encoding": color,
                        "is_bigendian": 0,
                        "step": step,
                        "data": data,
                    },
                    log_time=t,
                    publish_time=t,
                )
            data, step = depth_bytes(f.depth_m, depth, depth_scale)
            if big_endian:
                dt = "<f4" if depth == "32FC1" else "<u2"
                data = np.frombuffer(data, dt).byteswap().tobytes()
            w.write_message(
                "/camera/depth/image_rect_raw",
                sch["sensor_msgs/msg/Image"],
                {
                    "header": _header(t, depth_frame),
                    "height": h,
                    "width": wd,
                    "encoding": depth,
                    "is_bigendian": int(big_endian),
                    "step": step,
                    "data": data,
                },
                log_time=t,
                publish_time=t,
            )
            c2w = f.c2w if edit_pose is None else edit_pose(f.c2w)
            links = chain_transforms(c2w, f.stamp_ns)
            if i == 0 and pose in ("tf", "odometry") and static:
                w.write_message(
                    "/tf_static",
                    sch["tf2_msgs/msg/TFMessage"],
                    {
                        "transforms": [
                            _transform(t, a, b, links[(a, b)], quat_order) for a, b in STATIC_LINKS
                        ]
                    },
                    log_time=t,
                    publish_time=t,
                )
            if pose == "tf" and odom_between:
                off = odom_offset_ns
                around = (t - off if t >= off else t, t + off)
                if odom_every:
                    around = (t,) if i % odom_every == 0 or i == len(frames) - 1 else ()
                for s_ns in around:
                    msg = {"transforms": [_transform(s_ns, "map", "odom", map_odom_at(s_ns),
                                                     quat_order)]}  # fmt: skip
                    w.write_message("/tf", sch["tf2_msgs/msg/TFMessage"], msg, log_time=s_ns,
                                    publish_time=s_ns)  # fmt: skip
                link = links[("odom", "base_link")]
                msg = {"transforms": [_transform(t, "odom", "base_link", link, quat_order)]}
                w.write_message("/tf", sch["tf2_msgs/msg/TFMessage"], msg, log_time=t,
                                publish_time=t)  # fmt: skip
            elif pose == "tf":
                w.write_message(
                    "/tf",
                    sch["tf2_msgs/msg/TFMessage"],
                    {
                        "transforms": [
                            _transform(t, a, b, links[(a, b)], quat_order)
                            for a, b in (("map", "odom"), ("odom", "base_link"))
                        ]
                    },
                    log_time=t,
                    publish_time=t,
                )
            elif pose == "odometry":
                tr, q = _tq(links[("map", "odom")] @ links[("odom", "base_link")], quat_order)
                w.write_message(
                    "/odom",
                    sch["nav_msgs/msg/Odometry"],
                    {
                        "header": _header(t, "map"),
                        "child_frame_id": "base_link",
                        "pose": {
                            "pose": {
                                "position": dict(zip("xyz", tr, strict=True)),
                                "orientation": dict(zip("xyzw", q, strict=True)),
                            },
                            "covariance": [0.0] * 36,
                        },
                        "twist": {
                            "twist": {
                                "linear": {"x": 0.0, "y": 0.0, "z": 0.0},
                                "angular": {"x": 0.0, "y": 0.0, "z": 0.0},
                            },
                            "covariance": [0.0] * 36,
                        },
                    },
                    log_time=t,
                    publish_time=t,
                )
            else:
                tr, q = _tq(c2w, quat_order)
                w.write_message(
                    "/camera/pose",
                    sch["geometry_msgs/msg/PoseStamped"],
                    {
                        "header": _header(t, "map"),
                        "pose": {
                            "position": dict(zip("xyz", tr, strict=True)),
                            "orientation": dict(zip("xyzw", q, strict=True)),
                        },
                    },
                    log_time=t,
                    publish_time=t,
                )
        w.finish()
    return path
