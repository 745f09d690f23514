"""Procedural stand-ins for the categories the furniture catalog lacks or has too few of.

Each maker takes a seeded ``np.random.Generator`` and returns a ``Mesh`` in the furniture's
local frame (``sim.furniture``'s module doc): metres, z up, footprint centred on the origin, base
at z = 0, front facing -y and back at +y (the side that goes against a wall). Wall pieces
(mirror, picture, wall clock, window) are thin along y and hang with their back on the wall;
the placer lifts them to their height. ``sim.furniture`` lists their seeded variants with keys
like ``"procedural#mirror-02"``.
"""

from __future__ import annotations

import itertools
import math

import cv2
import numpy as np

from sim.mesh import Material, Mesh, MeshPart

__all__ = [
    "DOOR_LEAF_M",
    "KINDS",
    "make_bathtub",
    "make_door_leaf",
    "make_mirror",
    "make_piano",
    "make_picture",
    "make_shower",
    "make_wall_clock",
    "make_window",
]

# (kind, category, number of seeded variants)
KINDS: tuple[tuple[str, str, int], ...] = (
    ("shower", "shower", 6),
    ("bathtub", "bathtub", 4),
    ("piano", "piano", 4),
    ("mirror", "mirror", 6),
    ("picture", "picture", 10),
    ("wallclock", "clock", 5),
    ("door", "door", 6),
    ("window", "window", 6),
)
DOOR_LEAF_M = (0.86, 0.04, 2.08)  # width, thickness, height of a leaf for a 0.9 x 2.1 m opening

_WOODS = ((0.55, 0.38, 0.22), (0.35, 0.22, 0.12), (0.75, 0.60, 0.42), (0.92, 0.92, 0.90))
_GLASS = (0.72, 0.80, 0.84)
_MIRROR = (0.80, 0.84, 0.88)
_SKY = (0.78, 0.86, 0.95)


def _jitter(rgb: tuple[float, ...], rng: np.random.Generator, amount: float) -> tuple:
    c = np.clip(np.asarray(rgb) + rng.uniform(-amount, amount, 3), 0.0, 1.0)
    return (float(c[0]), float(c[1]), float(c[2]))


def _box(lo: tuple[float, float, float], hi: tuple[float, float, float]) -> np.ndarray:
    """(36, 8) the 12 triangles of an axis-aligned box, counter-clockwise seen from outside:
    xyz, normal, uv (the face's own 0..1 square)."""
    lo_a, hi_a = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    rows = []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            a1, a2 = (axis + 1) % 3, (axis + 2) % 3
            if sign < 0:
                a1, a2 = a2, a1
            base = np.where(np.arange(3) == axis, hi_a if sign > 0 else lo_a, lo_a)
            quad = []
            for s1, s2 in ((0, 0), (1, 0), (1, 1), (0, 1)):
                p = base.copy()
                p[a1] = hi_a[a1] if s1 else lo_a[a1]
                p[a2] = hi_a[a2] if s2 else lo_a[a2]
                quad.append((p, (float(s1), float(s2))))
            normal = np.zeros(3)
            normal[axis] = sign
            for k in (0, 1, 2, 0, 2, 3):
                p, uv = quad[k]
                rows.append(np.concatenate([p, normal, uv]))
    return np.asarray(rows)


def _part(boxes: list[tuple[tuple, tuple]], color: tuple, name: str, texture=None) -> MeshPart:
    rows = np.concatenate([_box(lo, hi) for lo, hi in boxes])  # (36 * B, 8)
    return MeshPart(
        rows[:, :3].astype(np.float32),
        rows[:, 3:6].astype(np.float32),
        rows[:, 6:].astype(np.float32),
        Material(color=color, texture=texture, name=name),
    )


def _front_quad(x0: float, x1: float, y: float, z0: float, z1: float, mat: Material) -> MeshPart:
    """A quad facing -y at ``y`` over [x0, x1] x [z0, z1], uv 0..1 (v up)."""
    pos = np.array([[x0, y, z0], [x1, y, z0], [x1, y, z1], [x0, y, z0], [x1, y, z1], [x0, y, z1]])
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 0], [1, 1], [0, 1]], np.float64)
    nrm = np.tile([0.0, -1.0, 0.0], (6, 1))
    return MeshPart(pos.astype(np.float32), nrm.astype(np.float32), uv.astype(np.float32), mat)


def _frame(w: float, h: float, d: float, f: float, y0: float | None = None) -> list[tuple]:
    """Four bars of width ``f`` round a w x h opening, depth d from y0 (default -d/2) to d/2."""
    y0 = -d / 2 if y0 is None else y0
    x0, x1 = -w / 2, w / 2
    return [
        ((x0, y0, 0.0), (x1, d / 2, f)),
        ((x0, y0, h - f), (x1, d / 2, h)),
        ((x0, y0, f), (x0 + f, d / 2, h - f)),
        ((x1 - f, y0, f), (x1, d / 2, h - f)),
    ]


def make_mirror(rng: np.random.Generator) -> Mesh:
    """A framed wall mirror: 0.4-0.8 m wide, 0.5-1.1 m high, 2.5 cm deep."""
    w, h, d = rng.uniform(0.4, 0.8), rng.uniform(0.5, 1.1), 0.025
    f = rng.uniform(0.02, 0.05)
    frame = _jitter(_WOODS[rng.integers(len(_WOODS))], rng, 0.05)
    pane = ((-w / 2 + f, -d / 2 + 0.006, f), (w / 2 - f, d / 2, h - f))
    return Mesh([_part(_frame(w, h, d, f), frame, "mirror_frame"),
                 _part([pane], _jitter(_MIRROR, rng, 0.03), "mirror_glass")])  # fmt: skip


def _painting(rng: np.random.Generator, w: float, h: float) -> np.ndarray:
    """(H, W, 3) uint8 RGB: an abstract picture of a few coloured shapes on a ground."""
    px = 96
    img = np.empty((round(px * h / w), px, 3), np.uint8)
    img[:] = rng.integers(30, 230, 3)
    for _ in range(int(rng.integers(3, 9))):
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        x, y = (int(v) for v in rng.integers(0, [img.shape[1], img.shape[0]]))
        r = int(rng.integers(6, px // 2))
        if rng.random() < 0.5:
            cv2.circle(img, (x, y), r, colour, -1)
        else:
            cv2.rectangle(img, (x - r, y - r // 2), (x + r, y + r // 2), colour, -1)
    return img


def make_picture(rng: np.random.Generator) -> Mesh:
    """A framed picture for a wall: 0.3-1.0 m wide, 0.25-0.8 m high, 3 cm deep, its canvas an
    abstract painting (a seeded texture)."""
    w, h, d = rng.uniform(0.3, 1.0), rng.uniform(0.25, 0.8), 0.03
    f = rng.uniform(0.015, 0.04)
    frame = _jitter(_WOODS[rng.integers(len(_WOODS))], rng, 0.05)
    canvas = Material((1.0, 1.0, 1.0), _painting(rng, w, h), "picture_canvas")
    back = ((-w / 2 + f, -d / 2 + 0.008, f), (w / 2 - f, d / 2, h - f))
    return Mesh([
        _part(_frame(w, h, d, f), frame, "picture_frame"),
        _part([back], (0.3, 0.3, 0.3), "picture_back"),
        _front_quad(-w / 2 + f, w / 2 - f, -d / 2 + 0.0079, f, h - f, canvas),
    ])  # fmt: skip


def make_wall_clock(rng: np.random.Generator) -> Mesh:
    """A round wall clock: 0.25-0.4 m across, 4 cm deep, a rim, a pale face and two hands."""
    r, d, n = rng.uniform(0.125, 0.2), 0.04, 24
    ang = np.linspace(0, 2 * math.pi, n + 1)
    rim = _jitter(_WOODS[rng.integers(len(_WOODS))] if rng.random() < 0.5 else (0.1, 0.1, 0.1),
                  rng, 0.04)  # fmt: skip
    tris, nrms = [], []
    centre = np.array([0.0, 0.0, r])
    off = np.array([0.0, d / 2, 0.0])
    for a0, a1 in itertools.pairwise(ang):
        p0 = centre + r * np.array([math.cos(a0), 0.0, math.sin(a0)])
        p1 = centre + r * np.array([math.cos(a1), 0.0, math.sin(a1)])
        front0, front1, back0, back1 = p0 - off, p1 - off, p0 + off, p1 + off
        c_f, c_b = centre - off, centre + off
        tris += [[c_f, front1, front0], [c_b, back0, back1], [front0, front1, back1],
                 [front0, back1, back0]]  # fmt: skip
        out = (p0 + p1) / 2 - centre
        out /= np.linalg.norm(out)
        nrms += [[[0, -1, 0]] * 3, [[0, 1, 0]] * 3, [out] * 3, [out] * 3]
    pos = np.asarray(tris, np.float64).reshape(-1, 3)
    nrm = np.asarray(nrms, np.float64).reshape(-1, 3)
    face_c = _jitter((0.93, 0.92, 0.86), rng, 0.04)
    front = nrm[:, 1] < -0.5  # the face: the front disc, paler than the rim

    def part(keep: np.ndarray, mat: Material) -> MeshPart:
        uv = np.zeros((int(keep.sum()), 2), np.float32)
        return MeshPart(pos[keep].astype(np.float32), nrm[keep].astype(np.float32), uv, mat)

    face = part(front, Material(face_c, None, "clock_face"))
    body = part(~front, Material(rim, None, "clock_rim"))
    t = rng.uniform(0, 2 * math.pi, 2)
    hands = []
    for k, length in enumerate((0.55 * r, 0.85 * r)):
        cx, cz = math.cos(t[k]) * length / 2, r + math.sin(t[k]) * length / 2
        hw = length / 2
        hands.append(((cx - max(abs(math.cos(t[k])) * hw, 0.006), -d / 2 - 0.004,
                       cz - max(abs(math.sin(t[k])) * hw, 0.006)),
                      (cx + max(abs(math.cos(t[k])) * hw, 0.006), -d / 2,
                       cz + max(abs(math.sin(t[k])) * hw, 0.006))))  # fmt: skip
    return Mesh([face, body, _part(hands, (0.05, 0.05, 0.05), "clock_hands")])


def make_door_leaf(rng: np.random.Generator) -> Mesh:
    """An interior door leaf (``DOOR_LEAF_M``) with a handle on each side near its free edge
    (local +x end; the hinge is at -x)."""
    w, t, h = DOOR_LEAF_M
    colour = _jitter(_WOODS[rng.integers(len(_WOODS))], rng, 0.05)
    hx = w / 2 - 0.07
    handles = [((hx - 0.06, -t / 2 - 0.05, 1.0), (hx + 0.02, -t / 2, 1.02)),
               ((hx - 0.06, t / 2, 1.0), (hx + 0.02, t / 2 + 0.05, 1.02))]  # fmt: skip
    return Mesh([_part([((-w / 2, -t / 2, 0.0), (w / 2, t / 2, h))], colour, "door_leaf"),
                 _part(handles, (0.75, 0.75, 0.76), "door_handle")])  # fmt: skip


def make_window(rng: np.random.Generator) -> Mesh:
    """A window as it shows inside a room: a frame 6 cm proud of the wall round a glass pane
    (the sky's colour), a mullion, and a sill 12 cm deep under it. 0.6-1.4 m wide, 1.0-1.3 m
    high; base (the sill's underside) at z = 0."""
    w, h = rng.uniform(0.6, 1.4), rng.uniform(1.0, 1.3)
    d, fd, f = 0.12, 0.06, rng.uniform(0.04, 0.07)
    frame = _jitter((0.95, 0.95, 0.93) if rng.random() < 0.7 else _WOODS[0], rng, 0.03)
    sill = ((-w / 2 - 0.05, -d / 2, 0.0), (w / 2 + 0.05, d / 2, 0.03))
    bars = _frame(w, h - 0.03, fd, f)
    bars = [((lo[0], lo[1] + d / 2 - fd / 2, lo[2] + 0.03), (hi[0], hi[1] + d / 2 - fd / 2,
             hi[2] + 0.03)) for lo, hi in bars]  # fmt: skip
    mullion = ((-f / 4, d / 2 - fd, 0.03 + f), (f / 4, d / 2 - 0.01, h - f))
    pane = ((-w / 2 + f, d / 2 - 0.03, 0.03 + f), (w / 2 - f, d / 2, h - f))
    return Mesh([
        _part([sill], frame, "window_sill"),
        _part([*bars, mullion], frame, "window_frame"),
        _part([pane], _jitter(_SKY, rng, 0.04), "window_glass"),
    ])  # fmt: skip


def make_shower(rng: np.random.Generator) -> Mesh:
    """A corner shower: a tray 0.8-1.0 m square, 5-8 cm high, two glass panels 1.9-2.0 m high
    (front and one side) and a head on the back wall."""
    w, dd = rng.uniform(0.8, 1.0), rng.uniform(0.8, 1.0)
    tray_h, glass_h, g = rng.uniform(0.05, 0.08), rng.uniform(1.9, 2.0), 0.01
    x0, x1, y0, y1 = -w / 2, w / 2, -dd / 2, dd / 2
    side = x0 if rng.random() < 0.5 else x1 - g
    panels = [((x0, y0, tray_h), (x1, y0 + g, tray_h + glass_h)),
              ((side, y0, tray_h), (side + g, y1, tray_h + glass_h))]  # fmt: skip
    metal = (0.75, 0.75, 0.77)
    head = [((-0.08, y1 - 0.25, 1.95), (0.08, y1 - 0.05, 1.98)),
            ((-0.01, y1 - 0.05, 1.0), (0.01, y1, 1.98))]  # fmt: skip
    return Mesh([
        _part([((x0, y0, 0.0), (x1, y1, tray_h))], _jitter((0.95, 0.95, 0.95), rng, 0.03), "tray"),
        _part(panels, _GLASS, "shower_glass"),
        _part(head, metal, "shower_head"),
    ])  # fmt: skip


def make_bathtub(rng: np.random.Generator) -> Mesh:
    """A built-in bathtub: 1.5-1.8 m long, 0.7-0.8 m wide, 0.5-0.6 m high, a 6-9 cm rim round
    a basin whose floor is 0.15 m above the ground, and a tap at the back (+y) corner."""
    w, d, h = rng.uniform(1.5, 1.8), rng.uniform(0.7, 0.8), rng.uniform(0.5, 0.6)
    r = rng.uniform(0.06, 0.09)
    x0, x1, y0, y1 = -w / 2, w / 2, -d / 2, d / 2
    rim = [((x0, y0, 0.0), (x1, y0 + r, h)), ((x0, y1 - r, 0.0), (x1, y1, h)),
           ((x0, y0 + r, 0.0), (x0 + r, y1 - r, h)), ((x1 - r, y0 + r, 0.0), (x1, y1 - r, h)),
           ((x0 + r, y0 + r, 0.0), (x1 - r, y1 - r, 0.15))]  # fmt: skip
    tap = [((x1 - r - 0.06, y1 - r - 0.02, h), (x1 - r - 0.03, y1 - r / 2, h + 0.18))]
    return Mesh([_part(rim, _jitter((0.95, 0.95, 0.94), rng, 0.03), "bathtub"),
                 _part(tap, (0.78, 0.78, 0.8), "tap")])  # fmt: skip


def make_piano(rng: np.random.Generator) -> Mesh:
    """An upright piano: case 1.4-1.55 m wide, 1.1-1.3 m high, the keyboard on a shelf 0.72 m
    up that stands 0.25 m out in front (-y), white keys with a row of black ones, toe blocks."""
    w, h, case_d = rng.uniform(1.4, 1.55), rng.uniform(1.1, 1.3), rng.uniform(0.3, 0.36)
    d = case_d + 0.25
    y_back, y_case = d / 2, d / 2 - case_d
    colour = _jitter(((0.05, 0.05, 0.06), _WOODS[1], (0.9, 0.9, 0.88))[rng.integers(3)], rng, 0.03)
    case = [((-w / 2, y_case, 0.0), (w / 2, y_back, h)),
            ((-w / 2, -d / 2, 0.62), (w / 2, y_case, 0.72)),  # keybed
            ((-w / 2, -d / 2, 0.0), (-w / 2 + 0.05, y_case, 0.72)),  # cheek blocks / legs
            ((w / 2 - 0.05, -d / 2, 0.0), (w / 2, y_case, 0.72))]  # fmt: skip
    white = [((-w / 2 + 0.06, -d / 2 + 0.02, 0.72), (w / 2 - 0.06, y_case, 0.74))]
    black = [((-w / 2 + 0.06, y_case - 0.09, 0.74), (w / 2 - 0.06, y_case, 0.75))]
    return Mesh([_part(case, colour, "piano_case"), _part(white, (0.95, 0.95, 0.93), "keys"),
                 _part(black, (0.03, 0.03, 0.03), "black_keys")])  # fmt: skip


MAKERS = {
    "shower": make_shower,
    "bathtub": make_bathtub,
    "piano": make_piano,
    "mirror": make_mirror,
    "picture": make_picture,
    "wallclock": make_wall_clock,
    "door": make_door_leaf,
    "window": make_window,
}
