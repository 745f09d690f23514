"""The pictures of ``docs/real.md`` (``emqa eval real --pictures DIR``), for each sequence:

- ``real-SEQ-frame.png``: a labelled frame with the answer to "where did you see the X?" drawn
  on it (red) and the check set's polygons of X (green outline);
- ``real-SEQ-maps.png``: the orthophoto with the check set's polygons (outlines in the
  category's colour) and that answer (red), beside the memory's predicted semantic map on the
  same cells with the same polygons and its legend.

The frames are TUM RGB-D's (Sturm et al. 2012, CC BY 4.0): every picture says so.
"""

from __future__ import annotations

import base64
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from lab._ortho import Orthophoto, build_orthophoto
from lab.metrics import to_grid
from lab.real import CheckSequence, tour_frames
from service.render import PALETTE, semantic_map_png
from storage.conventions import CATEGORIES, category_id

__all__ = ["PICTURE_QUESTION", "Pictures", "write_small_png"]

# the question each sequence's pictures show, and the labelled frame (its index) they use
PICTURE_QUESTION = {"tum_fr1_rpy_every3": ("table", 24), "fr3_cabinet": ("drawers", 20)}
CREDIT = "TUM RGB-D (Sturm et al. 2012), CC BY 4.0"
_RED = np.array((230, 30, 30))


def _credit(img: np.ndarray) -> np.ndarray:
    h = img.shape[0]
    cv2.rectangle(img, (0, h - 13), (img.shape[1], h), (0, 0, 0), -1)
    cv2.putText(img, CREDIT, (3, h - 3), cv2.FONT_HERSHEY_SIMPLEX, 0.3, (255, 255, 255), 1,
                cv2.LINE_AA)  # fmt: skip
    return img


def _decode(png_b64: str) -> np.ndarray:
    buf = np.frombuffer(base64.b64decode(png_b64), np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError("an answer's mask is not a PNG")
    return img


def _outline(img: np.ndarray, seq: CheckSequence, o: Orthophoto, top: int = 0) -> None:
    """The polygons on a north-up image of ``o``'s cells (rows from ``top``)."""
    g = o.geom
    for ins in seq.instances:
        p = ins.polygon_xy
        pix = np.c_[(p[:, 0] - g.origin_x) / g.cell_m - 0.5,
                    top + g.rows - 0.5 - (p[:, 1] - g.origin_y) / g.cell_m]  # fmt: skip
        colour = tuple(int(c) for c in PALETTE[category_id(ins.category)])
        cv2.polylines(img, [np.round(pix).astype(np.int32)], True, (255, 255, 255), 3)
        cv2.polylines(img, [np.round(pix).astype(np.int32)], True, colour, 1)


def _bbox(mask: np.ndarray, margin: int) -> tuple[int, int, int, int]:
    """(r0, r1, c0, c1): the rows and columns of ``mask``'s true cells, ``margin`` wider."""
    rows, cols = np.flatnonzero(mask.any(1)), np.flatnonzero(mask.any(0))
    if not len(rows):
        return 0, mask.shape[0], 0, mask.shape[1]
    r0, r1, c0, c1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
    return (max(0, r0 - margin), min(mask.shape[0], r1 + margin),
            max(0, c0 - margin), min(mask.shape[1], c1 + margin))  # fmt: skip


def _legend(img: np.ndarray, classes: np.ndarray, seq: CheckSequence) -> np.ndarray:
    """``img`` with a legend on its right: the classes predicted (cells) and labelled."""
    ids = sorted(set(np.unique(classes).tolist()) - {0}
                 | {category_id(i.category) for i in seq.instances})  # fmt: skip
    row = 14
    h = max(img.shape[0], row * len(ids) + 4)
    out = np.full((h, img.shape[1] + 90, 3), 255, np.uint8)
    out[: img.shape[0], : img.shape[1]] = img
    for k, c in enumerate(ids):
        y, x = 3 + k * row, img.shape[1] + 4
        cv2.rectangle(out, (x, y), (x + 10, y + 10), tuple(int(v) for v in PALETTE[c]), -1)
        cv2.putText(out, CATEGORIES[c - 1], (x + 14, y + 9), cv2.FONT_HERSHEY_SIMPLEX, 0.35,
                    (0, 0, 0), 1, cv2.LINE_AA)  # fmt: skip
    return out


@dataclass
class Pictures:
    out_dir: Path
    real_dir: Path
    _images: dict[str, np.ndarray] = field(default_factory=dict)

    def on_answer(self, seq: CheckSequence, ctx, tour_id: str, q, resp) -> None:
        """`evaluate_real`'s hook: draws the pictures from the answer to the sequence's
        picture question."""
        cat, frame_index = PICTURE_QUESTION.get(seq.name, (None, None))
        if q.kind != "spatial" or q.category != cat:
            return
        snap = ctx.complete_snapshot(tour_id)
        state = snap.state
        frames = list(tour_frames(ctx, tour_id))
        ortho = build_orthophoto(frames)
        # the frame
        label = next(lab for lab in seq.frames if lab.index == frame_index)
        f = next(f for f in frames if f.stamp_ns == label.stamp_ns)
        ego = next(e for e in resp.egocentric if e.frame.index == f.index)
        mask = _decode(ego.png_base64) > 0
        img = f.rgb.copy()
        img[mask] = (0.45 * img[mask] + 0.55 * _RED).astype(np.uint8)
        for i in q.instances:
            for p in label.polygons.get(i, []):
                cv2.polylines(img, [np.round(p).astype(np.int32)], True, (40, 255, 40), 2)
        img = cv2.resize(img, (320, 240), interpolation=cv2.INTER_AREA)
        cv2.putText(img, q.text, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (255, 255, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
        self._images[f"real-{seq.name}-frame.png"] = _credit(img)
        # the maps, on the orthophoto's cells
        g = ortho.geom
        top = (_decode(resp.topdown.png_base64) > 0).astype(np.uint8)
        answer = to_grid(top, state.geom, g).astype(bool)
        observed = to_grid(state.observed_map().numpy().astype(np.uint8), state.geom, g)
        left = ortho.rgb.copy()
        left[answer] = (0.4 * left[answer] + 0.6 * _RED).astype(np.uint8)
        left = np.ascontiguousarray(left[::-1])
        _outline(left, seq, ortho)
        classes = to_grid(ctx.engine.semantic_map(state), state.geom, g)
        png = semantic_map_png(classes, observed.astype(bool), legend=False)
        right = _decode(base64.b64encode(png).decode())[..., ::-1].copy()  # BGR -> RGB
        _outline(right, seq, ortho)
        seen = observed.astype(bool)
        r0, r1, c0, c1 = _bbox(seen[::-1] | answer[::-1], margin=10)  # north up, as the images
        left = left[r0:r1, c0:c1]
        right = _legend(right[r0:r1, c0:c1], classes[seen], seq)
        h = max(left.shape[0], right.shape[0])
        canvas = np.full((h + 13, left.shape[1] + 4 + right.shape[1], 3), 255, np.uint8)
        canvas[: left.shape[0], : left.shape[1]] = left
        canvas[: right.shape[0], left.shape[1] + 4 :] = right
        self._images[f"real-{seq.name}-maps.png"] = _credit(canvas)

    def write(self) -> None:
        self.out_dir.mkdir(parents=True, exist_ok=True)
        for name, img in self._images.items():
            write_small_png(self.out_dir / name, img)


def write_small_png(path: Path, rgb: np.ndarray, colours: int = 64) -> None:
    """``rgb`` (H, W, 3) as a PNG of at most ``colours`` colours (k-means), for the docs."""
    z = rgb.reshape(-1, 3).astype(np.float32)
    crit = (cv2.TERM_CRITERIA_MAX_ITER, 10, 1.0)
    cv2.setRNGSeed(0)
    _, labels, centres = cv2.kmeans(z, colours, None, crit, 1, cv2.KMEANS_PP_CENTERS)
    q = centres.round().astype(np.uint8)[np.asarray(labels, np.intp)[:, 0]].reshape(rgb.shape)
    cv2.imwrite(str(path), q[..., ::-1], [cv2.IMWRITE_PNG_COMPRESSION, 9])
