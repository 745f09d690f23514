"""Assemble tour frames from a stream of colour, depth, pose and calibration messages.

Messages are decoded (protobuf/JSON) as they arrive and held for a window of
``max(tolerance, max_pose_gap)`` behind the newest stamp seen; images are decoded only when a
frame is emitted. Memory is bounded by the window, not by the file.
"""

from __future__ import annotations

import bisect
import logging
import math
from collections import Counter
from collections.abc import Iterator
from typing import Any

import cv2
import numpy as np
from mcap.records import Message, Schema

from storage import _foxglove
from storage._geometry import interpolate_pose, pose_matrix
from storage._ros2 import Ros2Decoder
from storage.conventions import Intrinsics
from storage.exceptions import InvalidTour
from storage.sources import OWN_ROLES, Roles, kind_of
from storage.topics import (
    SCHEMA_CALIBRATION,
    SCHEMA_COMPRESSED_IMAGE,
    SCHEMA_FRAME_TRANSFORM,
    SCHEMA_FRAME_TRANSFORMS,
    SCHEMA_POSE_IN_FRAME,
    SCHEMA_RAW_IMAGE,
)

__all__ = ["FrameAssembler", "decode_image_gray16"]

log = logging.getLogger(__name__)

_IMAGES = (SCHEMA_COMPRESSED_IMAGE, SCHEMA_RAW_IMAGE)
_ACCEPTED = {  # role -> the (Foxglove-shaped) kinds it takes
    "color": _IMAGES,
    "depth": _IMAGES,
    "calibration": (SCHEMA_CALIBRATION,),
    "pose": (SCHEMA_FRAME_TRANSFORM, SCHEMA_FRAME_TRANSFORMS, SCHEMA_POSE_IN_FRAME),
    "instances": _IMAGES,
}
_MAX_CHAIN = 64
_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3}
_MAX_LOGGED_SKIPS = 10
_MAX_QUATERNION_NORM_ERROR = 0.01


def decode_image_gray16(data: bytes, what: str) -> np.ndarray:
    """A png/jpeg single-channel image as stored (uint8 or uint16); InvalidTour if it fails."""
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None or img.ndim != 2:
        raise InvalidTour(f"{what}: not a single-channel png/jpeg image")
    return img


def _raw_pixels(msg: dict[str, Any], dtype: str, channels: int, what: str) -> np.ndarray:
    """(H, W, C) view of a RawImage's rows, honouring ``step``."""
    h, w = msg["height"], msg["width"]
    item = np.dtype(dtype).itemsize * channels
    step = msg["step"] or w * item
    data = msg["data"]
    if h <= 0 or w <= 0 or step < w * item or len(data) < step * (h - 1) + w * item:
        raise InvalidTour(
            f"{what}: {msg['encoding']} image {w}x{h} step {step} "
            f"does not fit its {len(data)} bytes"
        )
    rows = np.frombuffer(data, np.uint8)[: step * h]
    if rows.size < step * h:  # the last row may lack its padding
        rows = np.concatenate([rows, np.zeros(step * h - rows.size, np.uint8)])
    rows = rows.reshape(h, step)[:, : w * item]  # (H, W*item) bytes without padding
    dt = np.dtype(dtype)
    if msg.get("is_bigendian") and dt.itemsize > 1:  # ROS 2 Image may say so
        dt = dt.newbyteorder(">")
    return np.ascontiguousarray(rows).view(dt).reshape(h, w, channels)


def _decode_color(schema: str, msg: dict[str, Any], what: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    if schema == SCHEMA_COMPRESSED_IMAGE:
        bgr = cv2.imdecode(np.frombuffer(msg["data"], np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise InvalidTour(f"{what}: {msg['format']!r} data does not decode as an image")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    enc = msg["encoding"]
    if enc not in _CHANNELS:
        raise InvalidTour(f"{what}: unsupported colour encoding {enc!r}")
    px = _raw_pixels(msg, "u1", _CHANNELS[enc], what)
    if _CHANNELS[enc] == 1:
        return np.repeat(px, 3, axis=2)
    rgb = px[..., :3]
    return np.ascontiguousarray(rgb[..., ::-1] if enc.startswith("bgr") else rgb)


def _decode_depth(schema: str, msg: dict[str, Any], what: str) -> np.ndarray:
    """(H, W) float32 metres, 0 = invalid."""
    if schema == SCHEMA_COMPRESSED_IMAGE:  # 16-bit png millimetres
        mm = decode_image_gray16(msg["data"], what)
        return mm.astype(np.float32) / np.float32(1000.0)
    enc = msg["encoding"]
    if enc in ("16UC1", "mono16"):
        return _raw_pixels(msg, "<u2", 1, what)[..., 0].astype(np.float32) / np.float32(1000.0)
    if enc == "32FC1":
        d = _raw_pixels(msg, "<f4", 1, what)[..., 0].astype(np.float32)
        return np.where(np.isfinite(d) & (d > 0), d, np.float32(0.0))
    raise InvalidTour(f"{what}: unsupported depth encoding {enc!r}")


def _decode_instances(schema: str, msg: dict[str, Any], what: str) -> np.ndarray:
    if schema == SCHEMA_COMPRESSED_IMAGE:
        return decode_image_gray16(msg["data"], what).astype(np.uint16)
    if msg["encoding"] not in ("16UC1", "mono16"):
        raise InvalidTour(f"{what}: instance ids must be 16UC1, not {msg['encoding']!r}")
    return _raw_pixels(msg, "<u2", 1, what)[..., 0].astype(np.uint16)


def _bad_pose(msg: dict[str, Any]) -> str | None:
    """Why a FrameTransform is no rigid pose (non-finite values, a quaternion far from unit
    norm), or None when it is one."""
    t = np.asarray(msg["translation"], np.float64)  # (3,) x, y, z
    q = np.asarray(msg["rotation"], np.float64)  # (4,) x, y, z, w
    if not (np.isfinite(t).all() and np.isfinite(q).all()):
        return f"non-finite pose: translation {t.tolist()}, rotation {q.tolist()}"
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > _MAX_QUATERNION_NORM_ERROR:
        return f"rotation {q.tolist()} has norm {norm:.4g}, not a unit quaternion"
    return None


class _Track:
    """Messages of one topic sorted by stamp: (stamp_ns, seq, schema, decoded)."""

    def __init__(self) -> None:
        self.stamps: list[int] = []
        self.items: list[tuple[int, int, str, dict[str, Any]]] = []

    def add(self, item: tuple[int, int, str, dict[str, Any]]) -> None:
        i = bisect.bisect_right(self.stamps, item[0])
        self.stamps.insert(i, item[0])
        self.items.insert(i, item)

    def nearest(self, t: int, tol: int) -> tuple[int, int, str, dict[str, Any]] | None:
        i = bisect.bisect_left(self.stamps, t)
        near = [j for j in (i - 1, i) if 0 <= j < len(self.stamps)]
        if not near:
            return None
        best = min(near, key=lambda j: abs(self.stamps[j] - t))
        return self.items[best] if abs(self.stamps[best] - t) <= tol else None

    def before(self, t: int, inclusive: bool) -> tuple[int, int, str, dict[str, Any]] | None:
        i = (bisect.bisect_right if inclusive else bisect.bisect_left)(self.stamps, t)
        return self.items[i - 1] if i > 0 else None

    def after(self, t: int) -> tuple[int, int, str, dict[str, Any]] | None:
        i = bisect.bisect_right(self.stamps, t)
        return self.items[i] if i < len(self.items) else None

    def drop_before(self, t: int, keep_one: bool) -> None:
        i = bisect.bisect_left(self.stamps, t)
        if keep_one:
            i = max(i - 1, 0)
        del self.stamps[:i], self.items[:i]


def _edge(parent: str, child: str) -> str:
    return f"{parent!r}->{child!r}"


class FrameAssembler:
    """Feed messages with ``add``; frames come out once the window has passed them.

    ``roles`` says which topic is which (``storage.sources``). Pose messages are transforms
    between named frames (a parent and a child); the camera's pose at a frame's stamp is the
    chain of transforms from ``roles.camera_frame`` up to ``roles.world_frame`` (or the root of
    the tree), each taken at that stamp (or interpolated between its neighbours), static ones
    (``roles.static`` topics) at any time.
    """

    def __init__(
        self, tolerance_ns: int, max_pose_gap_ns: int, strict: bool = False,
        roles: Roles = OWN_ROLES,
    ) -> None:  # fmt: skip
        self.tol = tolerance_ns
        self.strict = strict
        self.gap = max_pose_gap_ns
        self.roles = roles
        self.window = max(tolerance_ns, max_pose_gap_ns)
        self.tracks = {r: _Track() for r in ("color", "depth", "calibration", "instances")}
        self.edges: dict[tuple[str, str], _Track] = {}  # (parent, child) -> dynamic transforms
        self.static: dict[tuple[str, str], dict[str, Any]] = {}
        self.parent_of: dict[str, str] = {}
        self.watermark: int | None = None
        self.seen: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()
        self.emitted = 0
        self._last_index = -1
        self._ros = Ros2Decoder()
        self._camera = roles.camera_frame
        for parent, child, t, q in roles.static_transforms:  # kept from the tour's first part
            self.static[(parent, child)] = {"translation": list(t), "rotation": list(q)}
            self.parent_of[child] = parent

    def _decode(self, topic: str, schema: Schema | None, encoding: str, message: Message):
        name = schema.name if schema is not None else ""
        try:
            if encoding == "cdr" and schema is not None:
                return self._ros.decode(schema, message.data)
            return _foxglove.decode(name, encoding, message.data)
        except _foxglove.MessageDecodeError as e:
            raise InvalidTour(
                f"message on {topic} at log_time {message.log_time} does not decode "
                f"as {name} ({encoding}): {e}"
            ) from None

    def add(
        self, topic: str, schema: Schema | None, encoding: str, message: Message
    ) -> Iterator[tuple]:
        role = self.roles.role_of(topic)
        if role is None:
            return
        kind = kind_of(schema, encoding)
        if kind not in _ACCEPTED[role]:
            name = schema.name if schema is not None else ""
            self.ignored[f"{topic} has schema {name!r}"] += 1
            return
        msg = self._decode(topic, schema, encoding, message)
        if role == "pose":
            stamp = self._add_transforms(topic, kind, msg, message)
            if stamp is None:
                return
        else:
            stamp = msg["stamp_ns"] or message.log_time
            if role == "color" and self._camera is None:
                self._camera = msg.get("frame_id") or None
            self.tracks[role].add((stamp, message.sequence, kind, msg))
        self.seen[topic] += 1
        if self.watermark is None or stamp > self.watermark:
            self.watermark = stamp
            yield from self._flush(self.watermark - self.window)

    def _add_transforms(
        self, topic: str, kind: str, msg: dict[str, Any], message: Message
    ) -> int | None:
        """File the transforms of one pose message; the newest stamp, None if none is kept."""
        items = msg["transforms"] if kind == SCHEMA_FRAME_TRANSFORMS else [msg]
        static = topic in self.roles.static
        newest: int | None = None
        for t in items:
            parent, child = t["parent_frame_id"], t["child_frame_id"]
            if not child:  # a pose of the camera (PoseInFrame, PoseStamped)
                child = self._camera or ""
            only = self.roles.only_edge
            if only is not None and (parent, child) != only:
                self.ignored[f"{topic} {parent!r}->{child!r} (want {only[0]!r}->{only[1]!r})"] += 1
                continue
            stamp = t["stamp_ns"] or message.log_time
            if (why := _bad_pose(t)) is not None:
                if self.strict:
                    raise InvalidTour(f"{topic} at {stamp} ns: {why}")
                self.ignored[f"{topic} {why}"] += 1
                continue
            if parent == child:
                continue
            self.parent_of[child] = parent
            if static:
                self.static[(parent, child)] = t
            else:
                self.edges.setdefault((parent, child), _Track()).add(
                    (stamp, message.sequence, kind, t)
                )
            newest = stamp if newest is None else max(newest, stamp)
        return newest

    def finish(self) -> Iterator[tuple]:
        if self.watermark is not None:
            yield from self._flush(None)

    def _skip(self, why: str, stamp: int) -> tuple | None:
        """Count (or, when strict, raise) a skipped frame; None, for `return self._skip(...)`."""
        if self.strict:
            raise InvalidTour(f"the colour frame at {stamp} ns is unusable: {why}")
        self.skipped[why] += 1
        if sum(self.skipped.values()) <= _MAX_LOGGED_SKIPS:
            log.warning("skipping the colour frame at %d ns: %s", stamp, why)
        return None

    def _flush(self, upto: int | None) -> Iterator[tuple]:
        colors = self.tracks["color"]
        while colors.items and (upto is None or colors.stamps[0] < upto):
            del colors.stamps[0]
            frame = self._frame(colors.items.pop(0))
            if frame is not None:
                self.emitted += 1
                yield frame
        cutoff = (colors.stamps[0] if colors.stamps else (upto or 0)) - self.window
        for role, track in self.tracks.items():
            if role != "color":
                track.drop_before(cutoff, keep_one=role == "calibration")
        for track in self.edges.values():
            track.drop_before(cutoff, keep_one=True)

    def _edge_at(self, parent: str, child: str, t: int) -> np.ndarray | None:
        """(4, 4) transform parent <- child at ``t`` (static, exact, or interpolated)."""
        if (parent, child) in self.static:
            m = self.static[(parent, child)]
            return pose_matrix(m["translation"], m["rotation"])
        poses = self.edges.get((parent, child))
        if poses is None:
            return None
        p0 = poses.before(t, inclusive=True)
        if p0 is not None and p0[0] == t:
            return pose_matrix(p0[3]["translation"], p0[3]["rotation"])
        p1 = poses.after(t)
        if p0 is None or p1 is None or p1[0] - p0[0] > self.gap:
            return None
        a = (t - p0[0]) / (p1[0] - p0[0])
        m0, m1 = p0[3], p1[3]
        return interpolate_pose(
            m0["translation"], m0["rotation"], m1["translation"], m1["rotation"], a
        )

    def known_frames(self) -> str:
        names = sorted(set(self.parent_of) | set(self.parent_of.values()))
        topics = [*self.roles.poses, *self.roles.static]
        verb = "has" if len(topics) == 1 else "have"
        found = ", ".join(names) or "no transforms"
        return f"{', '.join(topics) or 'the pose topics'} {verb}: {found}"

    def _pose(self, t: int) -> tuple[np.ndarray | None, str]:
        """The camera's c2w at ``t``, or None and why not."""
        frame = self._camera
        if frame is None:
            return None, "the colour images name no frame_id; give camera_frame"
        if frame not in self.parent_of and self.roles.only_edge is None:
            return None, f"no pose for camera frame {frame!r}; {self.known_frames()}"
        c2w = np.eye(4)
        for _ in range(_MAX_CHAIN):
            if frame == self.roles.world_frame:
                return c2w, ""
            parent = self.parent_of.get(frame)
            if parent is None:
                if self.roles.world_frame is None:  # the root of the tree
                    return c2w, ""
                parent = self.roles.world_frame
            m = self._edge_at(parent, frame, t)
            if m is None:
                what = "pose" if self.roles.only_edge else f"transform {_edge(parent, frame)}"
                return None, (
                    f"no {what} ({', '.join(self.roles.poses)}) at that stamp nor "
                    f"neighbours within {self.gap / 1e6:g} ms"
                )
            c2w = m @ c2w
            frame = parent
        return None, f"the transforms above {self._camera!r} loop; {self.known_frames()}"

    def _frame(self, color: tuple[int, int, str, dict[str, Any]]) -> tuple | None:
        """(index, stamp_ns, rgb, depth_m, intr, c2w, instances) or None (skipped)."""
        t, seq, schema, msg = color
        r = self.roles
        index = seq if seq > self._last_index else self._last_index + 1
        self._last_index = index
        depth = self.tracks["depth"].nearest(t, self.tol)
        if depth is None:
            return self._skip(f"no depth ({r.depth}) within {self.tol / 1e6:g} ms", t)
        try:
            c2w, why = self._pose(t)
        except ValueError as e:
            return self._skip(f"bad pose: {e}", t)
        if c2w is None:
            return self._skip(why, t)
        calib = self.tracks["calibration"].before(t + self.tol, inclusive=True)
        calib = calib or self.tracks["calibration"].after(t)
        if calib is None:
            return self._skip(f"no calibration ({r.calibration})", t)
        where = f"frame at {t} ns"
        rgb = _decode_color(schema, msg, f"{r.color} {where}")
        depth_m = _decode_depth(depth[2], depth[3], f"{r.depth} {where}")
        h, w = rgb.shape[:2]
        c = calib[3]
        foreign = self.roles.only_edge is None
        hint = (
            " (the depth must be registered to the colour image: an aligned_depth_to_color "
            "topic, see depth_topic)"
            if foreign
            else ""
        )
        if depth_m.shape != (h, w) or (c["width"], c["height"]) != (w, h) or len(c["K"]) != 9:
            return self._skip(
                f"sizes disagree: colour {w}x{h}, depth {depth_m.shape[::-1]}, "
                f"calibration {c['width']}x{c['height']} with {len(c['K'])} K{hint}",
                t,
            )
        depth_frame, color_frame = depth[3].get("frame_id"), msg.get("frame_id")
        if foreign and depth_frame and color_frame and depth_frame != color_frame:
            return self._skip(
                f"the depth is in frame {depth_frame!r}, the colour in {color_frame!r}{hint}", t
            )
        k = c["K"]
        fx, fy, cx, cy = (float(k[i]) for i in (0, 4, 2, 5))
        if not all(math.isfinite(v) for v in (fx, fy, cx, cy)) or fx <= 0 or fy <= 0:
            return self._skip(
                f"calibration ({r.calibration}) K = {list(k)} has no focal length "
                "(an uncalibrated camera?)",
                t,
            )
        intr = Intrinsics(fx, fy, cx, cy, w, h)
        inst_msg = self.tracks["instances"].nearest(t, self.tol)
        instances = None
        if inst_msg is not None:
            instances = _decode_instances(inst_msg[2], inst_msg[3], f"{r.instances} {where}")
            if instances.shape != (h, w):
                raise InvalidTour(f"{r.instances} {where} is {instances.shape}, colour is {(h, w)}")
        return (index, t, rgb, depth_m.astype(np.float32), intr, c2w, instances)

    def skip_summary(self) -> str:
        parts = [f"{n} colour frames skipped ({why})" for why, n in self.skipped.items()]
        parts += [f"{n} messages ignored ({why})" for why, n in self.ignored.items()]
        return "; ".join(parts) or "nothing skipped"

    def log_skips(self) -> None:
        if self.skipped or self.ignored:
            log.warning("tour read with %d frames; %s", self.emitted, self.skip_summary())
