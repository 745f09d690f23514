"""Tests of the furniture catalog, its pools, the OBJ loader and the procedural stand-ins."""

from __future__ import annotations

import os
import random
import subprocess
import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

from sim import furniture as F
from sim._obj import parse_mtl, parse_obj
from storage.conventions import CATEGORIES

needs_furniture = pytest.mark.skipif(
    not any(Path(F.DEFAULT_FURNITURE_DIR).glob("*.sh3f")),
    reason="Debian package sweethome3d-furniture is not installed",
)
REPO = Path(__file__).resolve().parents[2]


def _by_key(key: str) -> F.FurnitureModel:
    return next(m for m in F.catalog() if m.key == key)


def _all_positions(mesh: F.Mesh) -> np.ndarray:
    return np.concatenate([p.positions for p in mesh.parts]).astype(np.float64)


def _check_parts(mesh: F.Mesh) -> None:
    for p in mesh.parts:
        assert p.positions.dtype == np.float32 and p.positions.shape[1] == 3
        assert len(p.positions) % 3 == 0 and len(p.positions) > 0
        assert p.normals.shape == p.positions.shape and p.uvs.shape == (len(p.positions), 2)
        assert np.isfinite(p.positions).all() and np.isfinite(p.uvs).all()
        np.testing.assert_allclose(np.linalg.norm(p.normals, axis=1), 1.0, atol=1e-3)


def _winding_agrees(part: F.MeshPart) -> float:
    """Fraction of triangles whose counter-clockwise normal points along the stored normals."""
    t = part.positions.reshape(-1, 3, 3).astype(np.float64)  # (T, 3, 3)
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    stored = part.normals.reshape(-1, 3, 3).mean(axis=1)
    area = np.linalg.norm(n, axis=1) > 1e-12
    return float(((n * stored).sum(axis=1)[area] > 0).mean())


# --- catalog and pools ------------------------------------------------------------------------


@needs_furniture
def test_catalog_has_three_models_per_category():
    """test that every category (the 30 and the clutter) has at least 3 models and every key
    is unique."""
    models = F.catalog()
    assert len({m.key for m in models}) == len(models)
    for cat in (*CATEGORIES, F.CLUTTER):
        assert sum(m.category == cat for m in models) >= 3, cat
    assert all(m.category in CATEGORIES or m.category == F.CLUTTER for m in models)
    assert all(m.width_m > 0 and m.depth_m > 0 and m.height_m > 0 for m in models)


@needs_furniture
def test_pools_are_disjoint_and_cover_the_catalog():
    """test that models_for splits every category into disjoint, non-empty train/val/test pools."""
    models = F.catalog()
    seen: set[str] = set()
    for cat in (*CATEGORIES, F.CLUTTER):
        for pool in F.POOLS:
            keys = {m.key for m in F.models_for(cat, pool)}
            assert keys, (cat, pool)
            assert not keys & seen
            seen |= keys
    assert seen == {m.key for m in models}
    for cat in CATEGORIES:
        n = {p: len(F.models_for(cat, p)) for p in F.POOLS}
        assert n["train"] >= n["val"] and n["train"] >= n["test"], (cat, n)


@needs_furniture
def test_split_is_stable_across_calls_orders_and_hash_seeds():
    """test that a key's pool depends on neither call, list order nor PYTHONHASHSEED."""
    first = {m.key: m.pool for m in F.catalog()}
    F._catalog.cache_clear()
    assert {m.key: m.pool for m in F.catalog()} == first
    chairs = [m.key for m in F.catalog() if m.category == "chair"]
    shuffled = chairs[:]
    random.Random(3).shuffle(shuffled)
    assert F.split_pools(shuffled) == F.split_pools(chairs) == {k: first[k] for k in chairs}
    code = "from sim.furniture import catalog; print(sorted((m.key, m.pool) for m in catalog()))"
    outs = {
        subprocess.run(
            [sys.executable, "-c", code],
            cwd=REPO,
            env={**os.environ, "PYTHONHASHSEED": seed},
            capture_output=True,
            text=True,
            check=True,
        ).stdout
        for seed in ("1", "2")
    }
    assert outs == {str(sorted(first.items())) + "\n"}


def test_split_pools_sizes():
    """test that split_pools gives about 60/20/20 and one model per pool from three models up."""
    for n in (3, 4, 5, 10, 51):
        pools = list(F.split_pools([f"k{i}" for i in range(n)]).values())
        assert {p: pools.count(p) >= 1 for p in F.POOLS} == dict.fromkeys(F.POOLS, True)
        if n >= 10:
            assert abs(pools.count("train") / n - 0.6) <= 0.05
    assert set(F.split_pools(["a", "b"]).values()) == {"train"}


@needs_furniture
def test_catalog_fields_from_the_library():
    """test that sizes, elevation, wall flag, library and licence come from the catalog entry."""
    cab = _by_key("Blend Swap CC-0#upperCabinet")
    assert (cab.width_m, cab.depth_m, cab.height_m, cab.elevation_m) == (0.60, 0.41, 0.72, 1.45)
    assert cab.category == "cabinet" and cab.against_wall and cab.license == "CC0-1.0"
    bed = _by_key("Scopia#bed1")
    assert bed.category == "bed" and bed.against_wall and bed.library == "Scopia"
    assert not _by_key("Scopia#round-table").against_wall


def test_missing_package_is_a_clear_error(tmp_path):
    """test that catalog names the Debian package when no library is installed."""
    with pytest.raises(FileNotFoundError, match="sweethome3d-furniture"):
        F.catalog(tmp_path / "nowhere")


def test_models_for_rejects_unknown_names():
    """test that models_for raises KeyError for an unknown category or pool."""
    with pytest.raises(KeyError):
        F.models_for("harpsichord", "train")
    with pytest.raises(KeyError):
        F.models_for("chair", "holdout")


# --- loading real models ----------------------------------------------------------------------


@needs_furniture
@pytest.mark.parametrize(
    "key",
    [
        "Scopia#bed1",
        "Scopia#beige_sofa_2seats",  # has a modelRotation
        "Scopia#black_table",  # modelRotation ignored
        "Blend Swap CC-0#upperCabinet",
        "Kator Legaz#full-bookcase",
        "Blend Swap CC-BY#kitchenSink",
    ],
)
def test_load_mesh_fills_the_catalog_box(key):
    """test that a loaded model is finite, centred, based at z = 0 and sized as the catalog says."""
    model = _by_key(key)
    mesh = F.load_mesh(model)
    _check_parts(mesh)
    lo, hi = mesh.bounds()
    size = np.array([model.width_m, model.depth_m, model.height_m])
    np.testing.assert_allclose(hi - lo, size, rtol=0.01)
    np.testing.assert_allclose((lo + hi)[:2] / 2, 0.0, atol=0.01 * size.max())
    assert abs(lo[2]) < 1e-4


@needs_furniture
@pytest.mark.parametrize(
    "key",
    [
        "Scopia#leather_sofa",
        "Scopia#beige_sofa_2seats",
        "Blend Swap CC-0#couch",
        "Kator Legaz#mid-century-sofa",
        "Scopia#bed1",
        "Blend Swap CC-0#bed2",
        "Blend Swap CC-BY#juniorBed",
        "Scopia#chair",
        "Blend Swap CC-BY#kitchenChair",
    ],
)
def test_front_faces_minus_y(key):
    """test that backrests and headboards, the tallest parts, lie at the back (+y)."""
    p = _all_positions(F.load_mesh(_by_key(key)))
    top = p[p[:, 2] >= np.quantile(p[:, 2], 0.95)]
    assert top[:, 1].mean() > 0.1 * _by_key(key).depth_m


@needs_furniture
def test_textures_are_rgb_and_small():
    """test that textured materials carry (H, W, 3) uint8 images no larger than 512 px."""
    mesh = F.load_mesh(_by_key("Scopia#bed1"))
    textures = [p.material.texture for p in mesh.parts if p.material.texture is not None]
    assert textures
    for t in textures:
        assert t.dtype == np.uint8 and t.ndim == 3 and t.shape[2] == 3
        assert max(t.shape[:2]) <= F.MAX_TEXTURE_PX


# --- the loader on a known model --------------------------------------------------------------

# A 2 x 1 x 4 box in Sweet Home 3D axes (y up, front +z) with a quad bottom, a pentagon top, no
# normals (flat ones are computed), "v//vn"-free corners, negative indices, two materials and a
# thin fin sticking out of the front (+z) so the front can be found after loading.
_BOX_OBJ = """mtllib box.mtl
v -1 0 -0.5
v 1 0 -0.5
v 1 0 0.5
v -1 0 0.5
v -1 4 -0.5
v 1 4 -0.5
v 1 4 0.5
v 0 4 0.5
v -1 4 0.5
vt 0 0
vt 1 0
vt 1 1
usemtl red
f 1/1 2/2 3/3 4/1
f 5 9 8 7 6
f 1 5 6 2
f 2 6 7 3
usemtl plain
f 3 7 9 4
f 4 9 5 1
v -0.05 0.5 0.5
v 0.05 0.5 0.5
v 0 0.5 0.9
f -3 -2 -1
"""
_BOX_MTL = "newmtl red\nKd 1 0 0\nmap_Kd tex/red.png\nnewmtl plain\nKd 0.5 0.5 0.5\nd 0.2\n"
_BOX_PROPS = """id#1=Test#box
name#1=Box
category#1=Test
model#1=/test/box.obj
width#1=40
depth#1=30
height#1=80
creator#1=Us
"""


def _test_library(tmp_path: Path) -> Path:
    red = np.zeros((1024, 600, 3), np.uint8)
    red[:, :, 2] = 255  # pure red in OpenCV's BGR order
    ok, png = cv2.imencode(".png", red)
    assert ok
    with zipfile.ZipFile(tmp_path / "Test.sh3f", "w") as zf:
        zf.writestr("PluginFurnitureCatalog.properties", _BOX_PROPS)
        zf.writestr("test/box.obj", _BOX_OBJ)
        zf.writestr("test/box.mtl", _BOX_MTL)
        zf.writestr("test/tex/red.png", png.tobytes())
    return tmp_path


def test_parse_obj_triangulates_and_resolves_negative_indices():
    """test that n-gons become n - 2 triangles and negative indices name the latest vertices."""
    obj = parse_obj(_BOX_OBJ)
    assert obj.v.shape == (12, 3) and obj.vt.shape == (3, 2) and obj.mtllibs == ["box.mtl"]
    assert len(obj.faces["red"]) == 2 + 3 + 2 + 2
    assert len(obj.faces["plain"]) == 2 + 2 + 1
    np.testing.assert_array_equal(obj.faces["plain"][-1][:, 0], [9, 10, 11])
    assert (obj.faces["red"][0][:, 1] >= 0).all() and (obj.faces["plain"][:, :, 1] == -1).all()
    fan = obj.faces["red"][2:5, :, 0]  # the pentagon 5 9 8 7 6
    np.testing.assert_array_equal(fan, [[4, 8, 7], [4, 7, 6], [4, 6, 5]])
    both = parse_obj("v 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\nf 1//1 2//1 3//1\nf 1/0/1 2 3\n")
    np.testing.assert_array_equal(both.faces[""][0][:, 2], [0, 0, 0])


def test_parse_mtl_reads_colour_texture_and_opacity():
    """test that parse_mtl reads Kd, map_Kd (last token) and d / Tr."""
    mtl = parse_mtl(_BOX_MTL + "newmtl glass\nTr 0.9\nmap_Kd -s 2 2 1 a b.jpg\n")
    assert mtl["red"].kd == (1.0, 0.0, 0.0) and mtl["red"].map_kd == "tex/red.png"
    assert mtl["plain"].opacity == pytest.approx(0.2)
    assert mtl["glass"].opacity == pytest.approx(0.1) and mtl["glass"].map_kd == "b.jpg"


def test_loader_orients_stretches_and_reads_textures(tmp_path):
    """test that a known SH3D model comes out z-up, front at -y, catalog-sized, with RGB texture."""
    lib = _test_library(tmp_path)
    assert list(F._entries(str(lib))) == ["Test#box"]
    fm = F.FurnitureModel(
        "Test#box", "Box", "cabinet", 0.4, 0.3, 0.8, 0.0, True, "Test", "", "", ""
    )
    mesh = F.load_mesh(fm, lib)
    _check_parts(mesh)
    lo, hi = mesh.bounds()
    np.testing.assert_allclose(lo, [-0.2, -0.15, 0.0], atol=1e-6)
    np.testing.assert_allclose(hi, [0.2, 0.15, 0.8], atol=1e-6)
    p = _all_positions(mesh)
    fin = p[np.abs(p[:, 1] - lo[1]) < 1e-6]  # the fin tip is the only point at the very front
    assert len(fin) and np.allclose(fin[:, 2], 0.5 / 4 * 0.8, atol=1e-6)
    red = next(part for part in mesh.parts if part.material.name == "red").material
    assert red.texture is not None and red.texture.shape == (512, 300, 3)
    assert (red.texture[..., 0] == 255).all() and (red.texture[..., 2] == 0).all()
    plain = next(part for part in mesh.parts if part.material.name == "plain").material
    assert plain.color != (0.5, 0.5, 0.5)  # the nearly transparent material got the glass tint


# --- procedural stand-ins ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(6))
def test_make_cushion_size(seed):
    """test that a cushion is 0.35-0.5 m square-ish, 0.10-0.18 m thick, centred, base at 0."""
    mesh = F.make_cushion(np.random.default_rng(seed))
    _check_parts(mesh)
    lo, hi = mesh.bounds()
    size = hi - lo
    assert 0.35 * 0.85 - 1e-6 <= size[1] <= size[0] + 1e-6 and 0.35 - 1e-6 <= size[0] <= 0.5
    assert 0.10 - 1e-6 <= size[2] <= 0.18 + 1e-6
    np.testing.assert_allclose((lo + hi)[:2], 0.0, atol=1e-6)
    assert abs(lo[2]) < 1e-6
    assert _winding_agrees(mesh.parts[0]) > 0.95


@pytest.mark.parametrize("length", [0.6, 1.2, 2.7])
def test_make_counter_size_and_overhang(length):
    """test that a counter run fills length x depth x height and its worktop overhangs the front."""
    mesh = F.make_counter(length, np.random.default_rng(1), depth_m=0.62, height_m=0.91)
    _check_parts(mesh)
    lo, hi = mesh.bounds()
    np.testing.assert_allclose(lo, [-length / 2, -0.31, 0.0], atol=1e-6)
    np.testing.assert_allclose(hi, [length / 2, 0.31, 0.91], atol=1e-6)
    parts = {p.material.name: p for p in mesh.parts}
    top, body = parts["worktop"].positions, parts["counter_body"].positions
    assert top[:, 1].min() == pytest.approx(-0.31) and top[:, 2].min() > 0.85
    assert 0.015 < body[:, 1].min() + 0.31 < 0.035 and body[:, 1].max() == pytest.approx(0.31)
    for p in mesh.parts:
        assert _winding_agrees(p) == 1.0


def test_make_counter_rejects_tiny_sizes():
    """test that make_counter raises ValueError for a run too small to build."""
    with pytest.raises(ValueError):
        F.make_counter(0.05, np.random.default_rng(0))


@needs_furniture
def test_procedural_variants_are_seeded():
    """test that procedural catalog entries load the same mesh each time, sized as listed."""
    keys = [m.key for m in F.catalog() if m.library == F.PROCEDURAL]
    assert {k.split("#")[1].rsplit("-", 1)[0] for k in keys} >= {"cushion", "counter", "shower",
            "bathtub", "piano", "mirror", "picture", "wallclock", "door", "window"}  # fmt: skip
    for key in keys:
        m = _by_key(key)
        a, b = F.load_mesh(m), F.load_mesh(m)
        np.testing.assert_array_equal(a.parts[0].positions, b.parts[0].positions)
        lo, hi = a.bounds()
        np.testing.assert_allclose(hi - lo, [m.width_m, m.depth_m, m.height_m], rtol=1e-6)


@needs_furniture
def test_wall_pieces_are_thin_with_their_back_on_the_wall():
    """test that mirrors, pictures, wall clocks, flat TVs and windows are at most 12 cm deep,
    and that their procedural meshes reach the wall side (+y) of their box."""
    wall = [m for m in F.catalog() if m.mount in (F.Mount.WALL, F.Mount.WINDOW)]
    assert {m.category for m in wall} == {"mirror", "picture", "clock", "tv", "window"}
    for m in wall:
        assert m.depth_m <= 0.125, m.key
        if m.library == F.PROCEDURAL:
            lo, hi = F.load_mesh(m).bounds()
            assert hi[1] >= m.depth_m / 2 - 0.01 and lo[2] == 0.0, m.key

