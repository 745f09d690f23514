"""A small, numpy-vectorised Wavefront OBJ/MTL reader for the Sweet Home 3D furniture libraries.

``parse_obj`` turns OBJ text into indexed arrays and per-material triangle lists (faces with more
than three corners are fan-triangulated, negative indices resolved); ``parse_mtl`` reads the
``Kd``, ``map_Kd``, ``d`` and ``Tr`` of each material. Geometry stays in the file's own units and
axes; ``sim.furniture`` applies Sweet Home 3D's rotation, axis change and scaling.
"""

from __future__ import annotations

import logging
import posixpath
from dataclasses import dataclass, field

import numpy as np

__all__ = ["MtlMaterial", "ObjData", "parse_mtl", "parse_obj", "resolve"]

log = logging.getLogger(__name__)


@dataclass
class ObjData:
    """Indexed geometry of one OBJ file.

    v: (V, 3) float64 positions, vt: (T, 2) float64 texture coordinates, vn: (N, 3) float64 normals
    (file units and axes). ``faces`` maps a material name ("" = none) to an (F, 3, 3) int64 array of
    zero-based (position, uv, normal) indices per triangle corner, -1 where the face gave none.
    ``mtllibs``: the MTL file names the OBJ refers to, as written.
    """

    v: np.ndarray
    vt: np.ndarray
    vn: np.ndarray
    faces: dict[str, np.ndarray]
    mtllibs: list[str] = field(default_factory=list)


@dataclass
class MtlMaterial:
    """One ``newmtl`` entry: diffuse colour (0..1), texture path as written, opacity (0..1)."""

    name: str
    kd: tuple[float, float, float] = (0.8, 0.8, 0.8)
    map_kd: str | None = None
    opacity: float = 1.0


def _floats(rows: list[str], width: int) -> np.ndarray:
    """(len(rows), width) float64 from whitespace-separated rows; extra columns are dropped."""
    if not rows:
        return np.zeros((0, width))
    flat = np.array(" ".join(rows).split(), dtype=np.float64)
    if flat.size == len(rows) * width:
        return flat.reshape(-1, width)  # (rows, width)
    # rows of unequal length (e.g. "vt u v w" mixed with "vt u v"): slow path
    out = np.zeros((len(rows), width))
    for i, row in enumerate(rows):
        vals = row.split()[:width]
        out[i, : len(vals)] = [float(x) for x in vals]
    return out


def _corner_indices(tokens: list[str]) -> np.ndarray:
    """(len(tokens), 3) int64 raw OBJ indices (1-based, negative = relative, 0 = absent)."""
    fixed = [t.replace("//", "/0/") for t in tokens]
    slashes = {t.count("/") for t in fixed[:: max(1, len(fixed) // 64)]}
    if len(slashes) == 1:
        k = slashes.pop() + 1
        flat = np.array(" ".join(fixed).replace("/", " ").split(), dtype=np.int64)
        if flat.size == len(fixed) * k:
            out = np.zeros((len(fixed), 3), dtype=np.int64)
            out[:, :k] = flat.reshape(-1, k)  # (corners, k)
            return out
    out = np.zeros((len(fixed), 3), dtype=np.int64)  # mixed corner formats: slow path
    for i, t in enumerate(fixed):
        parts = t.split("/")
        for j, p in enumerate(parts[:3]):
            if p:
                out[i, j] = int(p)
    return out


def parse_obj(text: str) -> ObjData:
    """Parse OBJ text (v, vt, vn, f, usemtl, mtllib; other statements ignored)."""
    text = text.replace("\\\n", " ")
    v_rows: list[str] = []
    vt_rows: list[str] = []
    vn_rows: list[str] = []
    tokens: list[str] = []  # face corner tokens, all faces concatenated
    counts: list[int] = []  # corners per face
    face_mtl: list[int] = []  # material index per face
    seen: list[tuple[int, int, int]] = []  # (#v, #vt, #vn) read before each face
    materials: list[str] = [""]
    mtl_index = {"": 0}
    current = 0
    mtllibs: list[str] = []
    for line in text.splitlines():
        head, _, rest = line.strip().partition(" ")
        if head == "v":
            v_rows.append(rest)
        elif head == "f":
            corners = rest.split()
            if len(corners) < 3:
                continue
            tokens.extend(corners)
            counts.append(len(corners))
            face_mtl.append(current)
            seen.append((len(v_rows), len(vt_rows), len(vn_rows)))
        elif head == "vt":
            vt_rows.append(rest)
        elif head == "vn":
            vn_rows.append(rest)
        elif head == "usemtl":
            name = rest.strip()
            if name not in mtl_index:
                mtl_index[name] = len(materials)
                materials.append(name)
            current = mtl_index[name]
        elif head == "mtllib":
            mtllibs.extend(rest.split())
    v = _floats(v_rows, 3)
    vt = _floats(vt_rows, 2)
    vn = _floats(vn_rows, 3)
    faces: dict[str, np.ndarray] = {}
    if not counts:
        return ObjData(v, vt, vn, faces, mtllibs)

    raw = _corner_indices(tokens)  # (C, 3) 1-based / negative / 0
    n = np.asarray(counts, dtype=np.int64)  # (F,)
    start = np.concatenate([[0], np.cumsum(n)[:-1]])  # (F,) first corner of each face
    seen_arr = np.repeat(np.asarray(seen, dtype=np.int64), n, axis=0)  # (C, 3) counts per corner
    idx = np.where(raw > 0, raw - 1, np.where(raw < 0, seen_arr + raw, -1))  # (C, 3) zero-based
    sizes = np.array([len(v), len(vt), len(vn)], dtype=np.int64)
    idx = np.where((idx >= 0) & (idx < sizes), idx, -1)
    if (idx[:, 0] < 0).any():
        log.warning("OBJ face refers to %d missing vertices", int((idx[:, 0] < 0).sum()))

    # fan triangulation: face f with n corners gives triangles (0, i, i + 1), i = 1 .. n - 2
    ntri = n - 2
    face_of_tri = np.repeat(np.arange(len(n)), ntri)  # (T,)
    first_tri = np.concatenate([[0], np.cumsum(ntri)[:-1]])  # (F,)
    i = np.arange(len(face_of_tri)) - first_tri[face_of_tri] + 1  # (T,) in 1 .. n - 2
    s = start[face_of_tri]
    corners = np.stack([s, s + i, s + i + 1], axis=1)  # (T, 3) corner rows
    tri = idx[corners]  # (T, 3 corners, 3 index kinds)
    valid = (tri[:, :, 0] >= 0).all(axis=1)  # (T,) every corner has a position
    tri = tri[valid]
    tri_mtl = np.asarray(face_mtl, dtype=np.int64)[face_of_tri][valid]
    for m in np.unique(tri_mtl):
        faces[materials[m]] = tri[tri_mtl == m]
    return ObjData(v, vt, vn, faces, mtllibs)


def parse_mtl(text: str) -> dict[str, MtlMaterial]:
    """Parse MTL text into materials by name (``Kd``, ``map_Kd``, ``d``, ``Tr``)."""
    out: dict[str, MtlMaterial] = {}
    cur: MtlMaterial | None = None
    for line in text.replace("\\\n", " ").splitlines():
        head, _, rest = line.strip().partition(" ")
        rest = rest.strip()
        if head == "newmtl":
            cur = MtlMaterial(rest)
            out[rest] = cur
        elif cur is None:
            continue
        elif head == "Kd":
            vals = [float(x) for x in rest.split()[:3]]
            if len(vals) == 1:
                vals *= 3
            if len(vals) == 3:
                cur.kd = (vals[0], vals[1], vals[2])
        elif head == "map_Kd" and rest:
            cur.map_kd = rest.split()[-1]  # options such as "-s 1 1 1" come first
        elif head == "d" and rest:
            cur.opacity = float(rest.split()[-1])
        elif head == "Tr" and rest:
            cur.opacity = 1.0 - float(rest.split()[-1])
    return out


def resolve(base_file: str, relative: str) -> str:
    """Path inside a zip of ``relative`` (as written in ``base_file``) without a leading slash."""
    rel = relative.replace("\\", "/")
    joined = posixpath.normpath(posixpath.join(posixpath.dirname(base_file.lstrip("/")), rel))
    return joined.lstrip("/")
