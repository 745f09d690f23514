"""The tools the real check set (``lab/realcheck/``) was traced with.

``python3 -m lab._realtrace orthophoto SEQ --out DIR``: the sequence's orthophoto and height
image (north up, scaled 3x, a 0.25 m grid) with the check set's top-down polygons drawn on them,
to trace and check the polygons by eye.

``python3 -m lab._realtrace frames SEQ --out DIR --frames I,J,...``: the frames (tour indices of
the check set's import) with every polygon's prism drawn on them: its outline, and tinted, the
pixels whose depth point lies in it.

``python3 -m lab._realtrace draft SEQ --frames I,J,...``: writes egocentric polygons for those
frames into the sequence's JSON, drafted from the prisms (the pixels of the un-eroded depth in
each prism, closed, holes filled, outlines simplified to 2 px), to be checked and corrected by
eye with ``frames``.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import cv2
import numpy as np

from lab._ortho import Orthophoto, build_orthophoto, height_image, prism_pixels, project_prism
from lab.real import CHECK_DIR, CheckSequence, default_real_dir, import_options, load_sequence
from storage.tourfile import TourFrame, read_frames
from storage.tum import import_tum

COLOURS = {"table": (0, 255, 0), "chair": (255, 0, 255), "shelving": (255, 255, 0),
           "cabinet": (0, 200, 255), "drawers": (255, 140, 0)}  # fmt: skip
_SCALE = 3
FLOOR_CLEARANCE_M = 0.05  # prism pixels start this far above the floor (depth noise)


def _frames(seq: CheckSequence, real_dir: Path, erode: bool) -> list[TourFrame]:
    opts = import_options(seq.camera)
    if not erode:
        opts = replace(opts, erode_px=0)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "tour.mcap"
        import_tum(real_dir / seq.name, path, opts)
        return list(read_frames(path))


def draw_polygons(img: np.ndarray, ortho: Orthophoto, seq: CheckSequence, scale: int) -> np.ndarray:
    """The north-up ``img`` (rows, cols, 3) RGB scaled by ``scale`` with the polygons on it."""
    g = ortho.geom
    out = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    h = out.shape[0]
    for ins in seq.instances:
        p = ins.polygon_xy
        pix = np.c_[(p[:, 0] - g.origin_x) / g.cell_m * scale,
                    h - (p[:, 1] - g.origin_y) / g.cell_m * scale]  # fmt: skip
        colour = COLOURS[ins.category]
        cv2.polylines(out, [np.round(pix).astype(np.int32)], True, colour, scale)
        cv2.putText(out, str(ins.id), tuple(np.round(pix.mean(0)).astype(int)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.2 * scale, colour, 1)  # fmt: skip
    return out


def _grid(img: np.ndarray, ortho: Orthophoto, scale: int) -> np.ndarray:
    g, h = ortho.geom, img.shape[0]
    for x in np.arange(np.ceil(g.origin_x * 4) / 4, g.origin_x + g.cols * g.cell_m, 0.25):
        c = int((x - g.origin_x) / g.cell_m * scale)
        cv2.line(img, (c, 0), (c, h), (90, 90, 90), 1)
        if abs(x - round(x * 2) / 2) < 1e-6:
            cv2.putText(img, f"{x:g}", (c + 2, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 0, 0))
    for y in np.arange(np.ceil(g.origin_y * 4) / 4, g.origin_y + g.rows * g.cell_m, 0.25):
        r = h - int((y - g.origin_y) / g.cell_m * scale)
        cv2.line(img, (0, r), (img.shape[1], r), (90, 90, 90), 1)
        if abs(y - round(y * 2) / 2) < 1e-6:
            cv2.putText(img, f"{y:g}", (2, r - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 0, 0))
    return img


def draw_prisms(frame: TourFrame, seq: CheckSequence, geom) -> np.ndarray:
    """(H, W, 3) RGB: ``frame`` with every prism's outline and, tinted, its depth pixels."""
    img = frame.rgb.copy()
    for ins in seq.instances:
        colour = np.array(COLOURS[ins.category])
        z_lo, z_hi = ins.z_m
        m = prism_pixels(frame, ins.polygon_xy, z_lo + FLOOR_CLEARANCE_M, z_hi + 0.1, geom)
        img[m] = (0.5 * img[m] + 0.5 * colour).astype(np.uint8)
        uv = project_prism(ins.polygon_xy, z_lo, z_hi, frame.c2w, frame.intr.K)
        if uv is not None and len(uv) > 3:
            hull = cv2.convexHull(np.clip(uv, -2000, 2000).astype(np.float32))
            cv2.polylines(img, [hull.astype(np.int32)], True, colour.tolist(), 1)
    return img


def draft_polygons(mask: np.ndarray, min_px: int = 150) -> list[list[list[float]]]:
    """Outlines (u, v) of a pixel mask: closed, holes filled, specks dropped, simplified."""
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (9, 9))
    m = cv2.morphologyEx(mask.astype(np.uint8), cv2.MORPH_CLOSE, k)
    contours, _ = cv2.findContours(m, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    out = []
    for c in contours:
        if cv2.contourArea(c) < min_px:
            continue
        approx = cv2.approxPolyDP(c, 2.0, True)[:, 0]
        out.append([[int(u), int(v)] for u, v in approx])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python3 -m lab._realtrace")
    p.add_argument("what", choices=("orthophoto", "frames", "draft"))
    p.add_argument("sequence")
    p.add_argument("--real-dir", type=Path, default=None)
    p.add_argument("--out", type=Path, default=Path("."))
    p.add_argument("--frames", default="")
    a = p.parse_args(argv)
    real_dir = a.real_dir or default_real_dir()
    seq = load_sequence(a.sequence)
    wanted = [int(i) for i in a.frames.split(",") if i]
    frames = _frames(seq, real_dir, erode=a.what == "orthophoto")
    ortho = build_orthophoto(frames)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.what == "orthophoto":
        for kind, img in (("rgb", ortho.image()), ("height", height_image(ortho, 0.0, 1.6))):
            out = _grid(draw_polygons(img, ortho, seq, _SCALE), ortho, _SCALE)
            cv2.imwrite(str(a.out / f"{seq.name}-{kind}.png"), out[..., ::-1])
        return 0
    picked = [f for f in frames if f.index in wanted]
    if a.what == "frames":
        for f in picked:
            cv2.imwrite(str(a.out / f"{seq.name}-{f.index}.png"),
                        draw_prisms(f, seq, ortho.geom)[..., ::-1])  # fmt: skip
        return 0
    path = CHECK_DIR / f"{seq.name}.json"
    doc = json.loads(path.read_text())
    doc["frames"] = []
    for f in picked:
        masks = []
        for ins in seq.instances:
            z_lo, z_hi = ins.z_m
            m = prism_pixels(f, ins.polygon_xy, z_lo + FLOOR_CLEARANCE_M, z_hi + 0.1,
                             ortho.geom)  # fmt: skip
            polys = draft_polygons(m)
            if polys:
                masks.append({"instance": ins.id, "polygons_uv": polys})
        doc["frames"].append({"index": f.index, "stamp_ns": f.stamp_ns, "masks": masks})
    write_check_set(path, doc)
    return 0


def write_check_set(path: Path, doc: dict) -> None:
    """The JSON of a check set, one instance and one egocentric mask a line."""
    inst = ",\n  ".join(json.dumps(i) for i in doc["instances"])
    frames = []
    for f in doc.get("frames", []):
        masks = ",\n    ".join(json.dumps(m) for m in f["masks"])
        frames.append(f'{{"index": {f["index"]}, "stamp_ns": {f["stamp_ns"]}, "masks": [\n    '
                      f'{masks}]}}')  # fmt: skip
    body = ",\n  ".join(frames)
    path.write_text(f'{{"sequence": {json.dumps(doc["sequence"])}, '
                    f'"camera": {json.dumps(doc["camera"])},\n "instances": [\n  {inst}],\n'
                    f' "frames": [\n  {body}]}}\n')  # fmt: skip


if __name__ == "__main__":
    sys.exit(main())
