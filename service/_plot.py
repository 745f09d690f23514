"""Line charts as PNG with OpenCV (already a dependency): enough for the benchmark's plots."""

from __future__ import annotations

import cv2
import numpy as np

__all__ = ["line_chart"]

_COLOURS = [(31, 119, 180), (214, 39, 40), (44, 160, 44), (148, 103, 189)]  # RGB


def _ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    if hi <= lo:
        hi = lo + 1.0
    raw = (hi - lo) / n
    mag = 10 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 5, 10) if m * mag >= raw)
    first = np.ceil(lo / step) * step
    return [float(v) for v in np.arange(first, hi + step * 0.01, step)]


def _label(v: float) -> str:
    return f"{v:g}" if abs(v) < 1e5 else f"{v:.0e}"


def line_chart(
    series: dict[str, tuple[list[float], list[float]]], title: str, xlabel: str, ylabel: str,
    size: tuple[int, int] = (720, 440),
) -> bytes:  # fmt: skip
    """PNG bytes of one chart: ``series`` maps a name to (xs, ys), drawn with markers."""
    w, h = size
    left, right, top, bottom = 80, 20, 40, 60
    img = np.full((h, w, 3), 255, np.uint8)
    xs = [x for v in series.values() for x in v[0]]
    ys = [y for v in series.values() for y in v[1]]
    x0, x1 = 0.0, max(xs) * 1.05
    y0, y1 = 0.0, max(ys) * 1.1
    xt, yt = _ticks(x0, x1), _ticks(y0, y1)
    x1, y1 = max(x1, xt[-1]), max(y1, yt[-1])

    def px(x: float, y: float) -> tuple[int, int]:
        return (int(left + (x - x0) / (x1 - x0) * (w - left - right)),
                int(h - bottom - (y - y0) / (y1 - y0) * (h - top - bottom)))  # fmt: skip

    font, grey, black = cv2.FONT_HERSHEY_SIMPLEX, (220, 220, 220), (0, 0, 0)
    for v in xt:
        cv2.line(img, px(v, y0), px(v, y1), grey, 1)
        cv2.putText(img, _label(v), (px(v, y0)[0] - 12, h - bottom + 20), font, 0.45, black, 1,
                    cv2.LINE_AA)  # fmt: skip
    for v in yt:
        cv2.line(img, px(x0, v), px(x1, v), grey, 1)
        cv2.putText(img, _label(v), (8, px(x0, v)[1] + 5), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, px(x0, y1), px(x1, y0), black, 1)
    cv2.putText(img, title, (left, 26), font, 0.6, black, 1, cv2.LINE_AA)
    cv2.putText(img, xlabel, (w // 2 - 60, h - 18), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (8, top - 8), font, 0.45, black, 1, cv2.LINE_AA)
    for k, (name, (sx, sy)) in enumerate(series.items()):
        colour = _COLOURS[k % len(_COLOURS)]
        pts = np.array([px(x, y) for x, y in zip(sx, sy, strict=True)], np.int32)
        cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 2, cv2.LINE_AA)
        for p in pts:
            cv2.circle(img, (int(p[0]), int(p[1])), 4, colour, -1, cv2.LINE_AA)
        ly = top + 14 + 20 * k
        cv2.line(img, (left + 14, ly), (left + 40, ly), colour, 3)
        cv2.putText(img, name, (left + 48, ly + 5), font, 0.5, black, 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    if not ok:
        raise ValueError("cannot encode the chart")
    return buf.tobytes()
