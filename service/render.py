"""The coloured top-down semantic map with a legend, as PNG."""

from __future__ import annotations

import cv2
import numpy as np

from storage.conventions import PAPER_NUM_CLASSES, categories_for, map_to_image

__all__ = ["PALETTE", "jpeg", "semantic_map_png"]

# RGB per class id: 0 = observed but void, then CATEGORIES order.
PALETTE = np.array(
    [
        (200, 200, 200), (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40),
        (148, 103, 189), (140, 86, 75), (227, 119, 194), (127, 127, 127), (188, 189, 34),
        (23, 190, 207), (174, 199, 232), (255, 187, 120),
        # the 18 categories after the paper's 12 (lamp ... clock)
        (255, 215, 0), (0, 0, 139), (176, 224, 230), (188, 143, 143), (0, 206, 209),
        (245, 245, 220), (70, 130, 180), (0, 128, 128), (25, 25, 25), (192, 192, 255),
        (255, 99, 71), (128, 0, 0), (210, 105, 30), (0, 255, 127), (160, 82, 45),
        (135, 206, 250), (85, 107, 47), (255, 0, 255),
    ],
    np.uint8,
)  # fmt: skip
UNSEEN = np.array((40, 40, 40), np.uint8)
_ROW_PX, _LEGEND_W = 18, 130


def semantic_map_png(
    classes: np.ndarray, observed: np.ndarray, path_cells: np.ndarray | None = None,
    legend: bool = True, num_classes: int | None = None,
) -> bytes:  # fmt: skip
    """classes, observed: (rows, cols); world +y up in the image, legend on the right unless
    ``legend`` is False (then pixel (x, y) is map cell (rows - 1 - y, x)). ``path_cells``:
    (N, 2) float (row, col) of the camera path, drawn as a line with its start and end.
    The legend lists void and the categories of a ``num_classes`` model (default: the
    paper's 12, or all 30 when ``classes`` holds one of the others)."""
    if num_classes is None:
        paper = classes.max(initial=0) < PAPER_NUM_CLASSES
        num_classes = PAPER_NUM_CLASSES if paper else len(PALETTE)
    known = categories_for(num_classes)
    rgb = PALETTE[classes]  # (rows, cols, 3)
    rgb[~observed] = UNSEEN
    img = np.ascontiguousarray(map_to_image(rgb))  # north up
    if path_cells is not None and len(path_cells):
        rc = path_cells[np.isfinite(path_cells).all(1)]
        pts = np.stack([rc[:, 1], img.shape[0] - 1 - rc[:, 0]], 1).round().astype(np.int32)
        thick = max(1, round(min(img.shape[:2]) / 250))
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, (255, 255, 255), thick, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in pts[0]), 3 * thick, (0, 200, 0), -1)
        cv2.circle(img, tuple(int(v) for v in pts[-1]), 3 * thick, (220, 0, 0), -1)
    if not legend:
        return _png(img)
    h = max(img.shape[0], _ROW_PX * (len(known) + 2))
    canvas = np.full((h, img.shape[1] + _LEGEND_W, 3), 255, np.uint8)
    canvas[: img.shape[0], : img.shape[1]] = img
    x0 = img.shape[1] + 6
    entries = [("unseen", UNSEEN), ("void", PALETTE[0])]
    entries += [(name, PALETTE[i + 1]) for i, name in enumerate(known)]
    for k, (name, colour) in enumerate(entries):
        y = 4 + k * _ROW_PX
        cv2.rectangle(canvas, (x0, y), (x0 + 12, y + 12), tuple(int(c) for c in colour), -1)
        cv2.putText(canvas, name, (x0 + 18, y + 11), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1,
                    cv2.LINE_AA)  # fmt: skip
    return _png(canvas)


def _png(rgb: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("cannot encode the map as PNG")
    return buf.tobytes()


def jpeg(rgb: np.ndarray, quality: int = 90) -> bytes:
    """(H, W, 3) uint8 RGB as JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])  # fmt: skip
    if not ok:
        raise ValueError("cannot encode the frame as JPEG")
    return buf.tobytes()
