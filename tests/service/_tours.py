"""Tour files for the service tests: a small generated tour cut into parts, and broken copies."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.writer import Writer

from sim.house import HouseConfig
from sim.world import WorldConfig, write_tour
from storage import iter_records
from storage.conventions import MapGeometry
from storage.tourfile import Encoding, TourWriter, read_frames, read_ground_truth

SMALL = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=4, max_area_m2=60.0))
SEED = 5


def make_parts(out_dir: Path, frames: int, parts: int) -> tuple[Path, list[Path]]:
    """A generated tour of ``frames`` frames and the same frames cut into ``parts`` MCAP files
    (JSON-encoded, so tests can edit messages); the ground truth goes with the last part."""
    whole = out_dir / "whole.mcap"
    write_tour(SEED, whole, "train", SMALL, max_frames=frames)
    gt = read_ground_truth(whole)
    all_frames = list(read_frames(whole))
    bounds = np.linspace(0, len(all_frames), parts + 1).astype(int)
    paths = []
    for k in range(parts):
        path = out_dir / f"part{k + 1}.mcap"
        with TourWriter(path, encoding=Encoding.JSON) as w:
            for f in all_frames[bounds[k] : bounds[k + 1]]:
                w.write_frame(f)
            if k == parts - 1 and gt is not None:
                w.write_ground_truth(gt)
        paths.append(path)
    return whole, paths


def rewrite(
    src: Path, dst: Path, *, drop_topics: tuple[str, ...] = (),
    edit: Callable[[str, dict], dict] | None = None,
) -> Path:  # fmt: skip
    """Copy a JSON-encoded tour file, dropping topics and editing decoded messages."""
    topics: dict[int, str] = {}
    schema_map: dict[int, int] = {}
    channel_map: dict[int, int] = {}
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        for r in iter_records(src):
            if isinstance(r, Schema):
                schema_map[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel):
                topics[r.id] = r.topic
                if r.topic not in drop_topics:
                    channel_map[r.id] = w.register_channel(
                        r.topic, r.message_encoding, schema_map.get(r.schema_id, 0)
                    )
            elif isinstance(r, Message) and r.channel_id in channel_map:
                data = r.data
                if edit is not None:
                    data = json.dumps(edit(topics[r.channel_id], json.loads(data))).encode()
                w.add_message(channel_map[r.channel_id], r.log_time, data, r.publish_time,
                              r.sequence)  # fmt: skip
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, r.metadata)
            elif isinstance(r, Attachment):
                w.add_attachment(r.create_time, r.log_time, r.name, r.media_type, r.data)
        w.finish()
    return dst


def iou_on_grid(
    pred: np.ndarray, pred_geom: MapGeometry, truth: np.ndarray, truth_geom: MapGeometry
) -> float:
    """IoU of a predicted (rows, cols) mask and a true one on another grid of the same cell
    size, the prediction carried to the true grid by world position."""
    rows, cols = np.nonzero(pred)
    x, y = pred_geom.cell_centre(rows, cols)
    r, c = truth_geom.cells_of(x, y)
    inside = truth_geom.inside(r, c)
    carried = np.zeros_like(truth, dtype=bool)
    carried[r[inside], c[inside]] = True
    union = np.logical_or(carried, truth).sum() + (~inside).sum()
    return float(np.logical_and(carried, truth).sum() / union) if union else 1.0
