"""Tests of the tour file format: real writer, real reader, files in tmp_path."""

from __future__ import annotations

import contextlib
import io
import json
import struct
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap_protobuf.writer import Writer as ProtobufWriter

from storage._geometry import interpolate_pose, matrix_to_quaternion, quaternion_to_matrix
from storage.conventions import CATEGORIES, Intrinsics, MapGeometry
from storage.exceptions import InvalidTour
from storage.tourfile import (
    CALIBRATION_TOPIC,
    COLOR_TOPIC,
    DEPTH_TOPIC,
    GT_INSTANCES_TOPIC,
    POSE_TOPIC,
    ColorFormat,
    Encoding,
    GroundTruth,
    TourFrame,
    TourWriter,
    read_frames,
    read_ground_truth,
    read_summary,
)

W, H = 64, 48
INTR = Intrinsics(51.25, 50.75, 31.7, 23.3, W, H)


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def _frames(n: int, seed: int = 0, instances: bool = True) -> list[TourFrame]:
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    out = []
    for i in range(n):
        # smooth colour so that jpeg errors are small; a little noise keeps png/raw honest
        base = np.stack([u * 4 + 10 * i, v * 5, (u + v) * 2], axis=-1) % 256
        rgb = np.clip(base + rng.integers(0, 3, (H, W, 3)), 0, 255).astype(np.uint8)
        depth = rng.uniform(0.2, 9.0, (H, W)).astype(np.float32)
        depth[0, :5] = 0.0  # invalid stays invalid
        c2w = np.eye(4)
        c2w[:3, :3] = _rotation(rng)
        c2w[:3, 3] = rng.uniform(-5, 5, 3)
        inst = rng.integers(0, 40, (H, W)).astype(np.uint16) if instances else None
        out.append(TourFrame(i, 10**9 + i * 33_333_333, rgb, depth, INTR, c2w, inst))
    return out


def _write(path: Path, frames: list[TourFrame], gt: GroundTruth | None = None, **kw) -> Path:
    with TourWriter(path, **kw) as w:
        for f in frames:
            w.write_frame(f)
        if gt is not None:
            w.write_ground_truth(gt)
    return path


def _ground_truth() -> GroundTruth:
    rng = np.random.default_rng(7)
    geom = MapGeometry(-3.25, 1.5, 0.02, 30, 41)
    return GroundTruth(
        geom=geom,
        semantic_map=rng.integers(0, len(CATEGORIES) + 1, (30, 41)).astype(np.uint8),
        instance_map=rng.integers(0, 1000, (30, 41)).astype(np.uint16),
        instances={3: {"category": "sofa", "model": "sofa_01", "name": "sofa 3"}},
        questions=[{"question": "where is the sofa?", "answer": [[1, 2]]}],
        tour_meta={"generator": "test", "seed": "7", "split": "train"},
    )


class _Pipe:
    """A non-seekable byte stream handing out at most 1000 bytes per read."""

    def __init__(self, data: bytes) -> None:
        self._buf = io.BytesIO(data)

    def read(self, n: int = -1) -> bytes:
        return self._buf.read(1000 if n is None or n < 0 else min(n, 1000))


def _chunk_offsets(path: Path) -> list[int]:
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None
    return [c.chunk_start_offset for c in summary.chunk_indexes]


@pytest.mark.parametrize("encoding", list(Encoding))
@pytest.mark.parametrize("color_format", list(ColorFormat))
def test_round_trip_16uc1(tmp_path: Path, encoding: Encoding, color_format: ColorFormat) -> None:
    """test that frames come back from every encoding and colour format within tolerance."""
    frames = _frames(5)
    path = _write(tmp_path / "t.mcap", frames, encoding=encoding, color_format=color_format)
    back = list(read_frames(path))
    assert [f.index for f in back] == [f.index for f in frames]
    for a, b in zip(frames, back, strict=True):
        assert b.stamp_ns == a.stamp_ns
        assert b.rgb.shape == (H, W, 3) and b.rgb.dtype == np.uint8
        if color_format is ColorFormat.JPEG:
            assert np.abs(b.rgb.astype(int) - a.rgb).mean() < 3.0
        else:
            np.testing.assert_array_equal(b.rgb, a.rgb)
        assert b.depth_m.dtype == np.float32
        assert np.abs(b.depth_m - a.depth_m).max() <= 0.0005 + 1e-6
        assert (b.depth_m[0, :5] == 0).all()
        assert b.intr == a.intr
        assert b.c2w.dtype == np.float64
        np.testing.assert_allclose(b.c2w, a.c2w, atol=1e-9, rtol=0)
        np.testing.assert_array_equal(b.instances, a.instances)


@pytest.mark.parametrize("encoding", list(Encoding))
def test_round_trip_32fc1_exact(tmp_path: Path, encoding: Encoding) -> None:
    """test that 32FC1 depth and intrinsics come back bit-exact, calibration every frame."""
    frames = _frames(3, seed=1, instances=False)
    path = _write(
        tmp_path / "t.mcap",
        frames,
        encoding=encoding,
        depth_encoding="32FC1",
        color_format=ColorFormat.PNG,
        calibration_every_frame=True,
    )
    back = list(read_frames(path))
    assert len(back) == 3
    for a, b in zip(frames, back, strict=True):
        np.testing.assert_array_equal(b.depth_m, a.depth_m)
        assert b.intr == a.intr and b.instances is None
    assert read_summary(path)["topics"][CALIBRATION_TOPIC]["messages"] == 3


def test_depth_16uc1_clips_and_keeps_invalid(tmp_path: Path) -> None:
    """test that 16UC1 depth clips at 65.535 m and maps NaN/negative/zero to 0."""
    f = _frames(1, instances=False)[0]
    f.depth_m[1, :4] = [70.0, np.nan, -1.0, 0.0]
    (back,) = read_frames(_write(tmp_path / "t.mcap", [f]))
    np.testing.assert_allclose(back.depth_m[1, :4], [65.535, 0, 0, 0], atol=1e-6)


@pytest.mark.parametrize("encoding", list(Encoding))
def test_plain_mcap_reader_sees_topics_schemas_metadata_attachments(
    tmp_path: Path, encoding: Encoding
) -> None:
    """test that mcap's own make_reader validates and lists what a tour holds."""
    path = _write(
        tmp_path / "t.mcap",
        _frames(3),
        _ground_truth(),
        encoding=encoding,
        color_format=ColorFormat.JPEG,
    )
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        topics = {
            ch.topic: reader.get_summary().schemas[ch.schema_id]
            for ch in reader.get_summary().channels.values()
        }
        n_messages = sum(1 for _ in reader.iter_messages())
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
        attachments = {a.name for a in reader.iter_attachments()}
    want_schema = "jsonschema" if encoding is Encoding.JSON else "protobuf"
    assert {t: s.name for t, s in topics.items()} == {
        COLOR_TOPIC: "foxglove.CompressedImage",
        DEPTH_TOPIC: "foxglove.RawImage",
        CALIBRATION_TOPIC: "foxglove.CameraCalibration",
        POSE_TOPIC: "foxglove.FrameTransform",
        GT_INSTANCES_TOPIC: "foxglove.RawImage",
    }
    assert {s.encoding for s in topics.values()} == {want_schema}
    assert n_messages == 3 * 4 + 1
    assert metadata["emqa.map"]["rows_axis"] == "+y" and metadata["emqa.map"]["rows"] == "30"
    assert attachments == {
        "gt/semantic_map.png",
        "gt/instance_map.png",
        "gt/instances.json",
        "gt/questions.json",
    }
    if encoding is Encoding.JSON:  # the schema is a JSON schema with base64 bytes
        schema = json.loads(topics[DEPTH_TOPIC].data)
        assert schema["properties"]["data"]["contentEncoding"] == "base64"


def test_ground_truth_round_trip(tmp_path: Path) -> None:
    """test that the map geometry, maps, instances, questions and tour metadata round-trip."""
    gt = _ground_truth()
    back = read_ground_truth(_write(tmp_path / "t.mcap", _frames(2), gt))
    assert back is not None
    assert back.geom == gt.geom
    np.testing.assert_array_equal(back.semantic_map, gt.semantic_map)
    assert back.semantic_map.dtype == np.uint8 and back.instance_map.dtype == np.uint16
    np.testing.assert_array_equal(back.instance_map, gt.instance_map)
    assert back.instances == gt.instances and back.questions == gt.questions
    assert back.tour_meta == gt.tour_meta


def test_ground_truth_absent_is_none(tmp_path: Path) -> None:
    """test that a tour without emqa.map has no ground truth."""
    assert read_ground_truth(_write(tmp_path / "t.mcap", _frames(2))) is None


def test_reads_from_non_seekable_stream(tmp_path: Path) -> None:
    """test that frames, summary and ground truth read from a stream with no seek."""
    frames = _frames(4)
    data = _write(tmp_path / "t.mcap", frames, _ground_truth()).read_bytes()
    assert [f.index for f in read_frames(_Pipe(data))] == [0, 1, 2, 3]  # type: ignore[arg-type]
    assert read_ground_truth(_Pipe(data)) is not None  # type: ignore[arg-type]
    assert read_summary(_Pipe(data))["topics"][COLOR_TOPIC]["messages"] == 4  # type: ignore[arg-type]


def test_truncated_file_yields_prefix_or_raises(tmp_path: Path) -> None:
    """test that a cut file yields the frames of its complete chunks only when allowed."""
    frames = _frames(12)
    path = _write(tmp_path / "t.mcap", frames, color_format=ColorFormat.RAW, chunk_size=20_000)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    back = list(read_frames(cut, allow_truncated=True))
    assert 0 < len(back) < len(frames)
    for a, b in zip(frames, back, strict=False):
        np.testing.assert_array_equal(a.rgb, b.rgb)
    with pytest.raises(InvalidTour, match="no footer"):
        list(read_frames(cut))
    summary = read_summary(cut)
    assert not summary["complete"] and "no footer" in summary["error"]


def test_flipped_byte_in_chunk_raises(tmp_path: Path) -> None:
    """test that a flipped byte in chunk data or its CRC field raises InvalidTour."""
    path = _write(tmp_path / "t.mcap", _frames(3))
    start = _chunk_offsets(path)[0]
    data = bytearray(path.read_bytes())
    # chunk record: opcode(1) length(8) start(8) end(8) uncompressed_size(8) crc(4) ...
    crc_at = start + 1 + 8 + 8 + 8 + 8
    bad_crc = bytearray(data)
    bad_crc[crc_at] ^= 0x01
    (tmp_path / "crc.mcap").write_bytes(bad_crc)
    with pytest.raises(InvalidTour, match="CRC mismatch"):
        list(read_frames(tmp_path / "crc.mcap"))
    bad_data = bytearray(data)
    bad_data[crc_at + 4 + 4 + 4 + 8 + 3000] ^= 0x10  # inside the compressed records
    (tmp_path / "data.mcap").write_bytes(bad_data)
    with pytest.raises(InvalidTour):
        list(read_frames(tmp_path / "data.mcap"))


def test_absurd_chunk_size_refused_before_decompressing(tmp_path: Path) -> None:
    """test that a chunk declaring 1 TiB uncompressed is refused without allocating it."""
    path = _write(tmp_path / "t.mcap", _frames(2))
    start = _chunk_offsets(path)[0]
    data = bytearray(path.read_bytes())
    size_at = start + 1 + 8 + 8 + 8
    data[size_at : size_at + 8] = struct.pack("<Q", 2**40)
    (tmp_path / "big.mcap").write_bytes(data)
    tracemalloc.start()
    try:
        with pytest.raises(InvalidTour, match="refused before decompressing"):
            list(read_frames(tmp_path / "big.mcap"))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 64 * 2**20
    with pytest.raises(InvalidTour, match="exceeds limit 1000"):
        list(read_frames(path, max_chunk_bytes=1000))


def test_not_mcap_raises_invalid_tour(tmp_path: Path) -> None:
    """test that garbage and empty files raise InvalidTour, never a parser exception."""
    (tmp_path / "junk.mcap").write_bytes(b"GIF89a" + bytes(200))
    (tmp_path / "empty.mcap").write_bytes(b"")
    for name in ("junk.mcap", "empty.mcap"):
        with pytest.raises(InvalidTour):
            list(read_frames(tmp_path / name))
    with pytest.raises(InvalidTour, match="cannot open"):
        list(read_frames(tmp_path / "missing.mcap"))


def _stamp(msg, t_ns: int):
    msg.timestamp.seconds, msg.timestamp.nanos = divmod(t_ns, 10**9)
    return msg


def _plain_tour(
    path: Path, color_ns: list[int], depth_ns: list[int], pose: dict[int, float]
) -> None:
    """A tour written with mcap_protobuf only: pose[t] = x translation (identity rotation)."""
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        cal = _stamp(CameraCalibration(frame_id="camera", width=W, height=H), 0)
        cal.K.extend([float(v) for v in INTR.K.ravel()])
        w.write_message(CALIBRATION_TOPIC, cal, log_time=0, publish_time=0)
        events = sorted({*color_ns, *depth_ns, *pose})
        for t in events:
            if t in color_ns:
                img = RawImage(
                    frame_id="camera",
                    width=W,
                    height=H,
                    encoding="rgb8",
                    step=3 * W,
                    data=bytes(W * H * 3),
                )
                w.write_message(COLOR_TOPIC, _stamp(img, t), log_time=t, publish_time=t)
            if t in depth_ns:
                d = RawImage(
                    frame_id="camera",
                    width=W,
                    height=H,
                    encoding="16UC1",
                    step=2 * W,
                    data=np.full((H, W), 1500, "<u2").tobytes(),
                )
                w.write_message(DEPTH_TOPIC, _stamp(d, t), log_time=t, publish_time=t)
            if t in pose:
                tf = FrameTransform(parent_frame_id="world", child_frame_id="camera")
                tf.translation.x = pose[t]
                tf.rotation.w = 1.0
                w.write_message(POSE_TOPIC, _stamp(tf, t), log_time=t, publish_time=t)


def test_pose_interpolated_and_frames_without_depth_skipped(tmp_path: Path) -> None:
    """test that a missing pose is lerped between neighbours and depth is matched within 20 ms."""
    ms = 1_000_000
    color = [0, 100 * ms, 200 * ms, 300 * ms]
    depth = [5 * ms, 100 * ms, 200 * ms, 340 * ms]  # 5 ms off: kept; 40 ms off: frame skipped
    _plain_tour(tmp_path / "p.mcap", color, depth, {0: 0.0, 200 * ms: 2.0, 300 * ms: 3.0})
    back = list(read_frames(tmp_path / "p.mcap"))
    assert [f.stamp_ns for f in back] == color[:3]
    assert [f.c2w[0, 3] for f in back] == pytest.approx([0.0, 1.0, 2.0], abs=1e-12)
    assert back[0].depth_m[0, 0] == pytest.approx(1.5)
    assert back[0].intr == INTR


def test_no_usable_frames_names_topics_and_missing(tmp_path: Path) -> None:
    """test that a tour without depth raises InvalidTour naming what was found and missing."""
    _plain_tour(tmp_path / "p.mcap", [0, 10**8], [], {0: 0.0, 10**8: 1.0})
    with pytest.raises(InvalidTour) as e:
        list(read_frames(tmp_path / "p.mcap"))
    msg = str(e.value)
    assert "/camera/color (foxglove.RawImage, protobuf, 2 messages)" in msg
    assert "missing or unusable: /camera/depth" in msg


def test_compressed_image_color_from_foreign_writer(tmp_path: Path) -> None:
    """test that the summary of a plain mcap_protobuf file counts messages per topic."""
    path = tmp_path / "p.mcap"
    with open(path, "wb") as f, ProtobufWriter(f) as w:
        w.write_message(
            COLOR_TOPIC, _stamp(CompressedImage(format="jpeg"), 5), log_time=5, publish_time=5
        )
        w.add_metadata("emqa.tour", {"generator": "x"})
    s = read_summary(path)
    assert s["topics"][COLOR_TOPIC] == {
        "messages": 1,
        "schema": "foxglove.CompressedImage",
        "message_encoding": "protobuf",
        "schema_encoding": "protobuf",
    }
    assert s["metadata"] == ["emqa.tour"] and s["complete"]


def test_quaternion_round_trip() -> None:
    """test that matrix -> quaternion -> matrix is the identity, including 180° turns."""
    rng = np.random.default_rng(3)
    rots = [_rotation(rng) for _ in range(200)]
    rots += [
        np.diag([1.0, -1.0, -1.0]),
        np.diag([-1.0, 1.0, -1.0]),
        np.diag([-1.0, -1.0, 1.0]),
        np.eye(3),
    ]
    for r in rots:
        q = matrix_to_quaternion(r)
        assert q[3] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
        np.testing.assert_allclose(quaternion_to_matrix(q), r, atol=1e-12)
    # 90° about z: xyzw order as Foxglove
    rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(matrix_to_quaternion(rz), [0, 0, np.sqrt(0.5), np.sqrt(0.5)])
    with pytest.raises(ValueError):
        quaternion_to_matrix(np.zeros(4))


def test_slerp_halfway() -> None:
    """test that halfway between identity and 90° about z is 45° about z, translation halved."""
    q90 = np.array([0.0, 0.0, np.sqrt(0.5), np.sqrt(0.5)])
    m = interpolate_pose(np.zeros(3), np.array([0.0, 0, 0, 1]), np.array([2.0, 0, 0]), q90, 0.5)
    c = np.sqrt(0.5)
    np.testing.assert_allclose(m[:3, :3], [[c, -c, 0], [c, c, 0], [0, 0, 1]], atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], [1.0, 0.0, 0.0])


def test_mutated_files_raise_only_invalid_tour(tmp_path: Path) -> None:
    """test that bit flips and cuts anywhere give InvalidTour or a clean read, nothing else."""
    data = _write(tmp_path / "t.mcap", _frames(2), _ground_truth()).read_bytes()
    rng = np.random.default_rng(5)
    for k in range(60):
        b = bytearray(data)
        i = int(rng.integers(len(b)))
        b[i] ^= 1 << int(rng.integers(8))
        if k % 3 == 0:
            b = b[: int(rng.integers(len(b)))]
        for read in (lambda s: list(read_frames(s)), read_ground_truth, read_summary):
            with contextlib.suppress(InvalidTour):  # any other exception fails the test
                read(io.BytesIO(bytes(b)))
