"""The renderer against arithmetic: projection, metric depth, instance ids, top-down map."""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pytest

from sim.mesh import Material, Mesh, MeshPart, SceneObject
from sim.render import Frame, Lighting, PointLight, Renderer
from sim.textures import (
    PROCEDURAL_KINDS,
    floor_texture,
    gimp_patterns,
    load_gimp_pattern,
    procedural,
    wall_texture,
)
from storage.conventions import Intrinsics, MapGeometry

LIGHT = Lighting(
    (0.3, 0.3, 0.3), (0.2, 0.1, -1.0), (0.5, 0.5, 0.5), (PointLight((1, 1, 2), (1, 1, 1), 1.0),)
)


def box_part(
    lo: tuple[float, ...], hi: tuple[float, ...], material: Material | None = None
) -> MeshPart:
    """12 triangles of an axis-aligned box from corner lo to corner hi, metres."""
    lo_a, hi_a = np.asarray(lo, float), np.asarray(hi, float)
    unit = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
    corners = lo_a + unit * (hi_a - lo_a)  # (8, 3), index = x + 2y + 4z
    quads = [
        ((0, 2, 3, 1), (0, 0, -1)), ((4, 5, 7, 6), (0, 0, 1)), ((0, 1, 5, 4), (0, -1, 0)),
        ((2, 6, 7, 3), (0, 1, 0)), ((0, 4, 6, 2), (-1, 0, 0)), ((1, 3, 7, 5), (1, 0, 0)),
    ]  # fmt: skip
    tris = [q[i] for q, _ in quads for i in (0, 1, 2, 0, 2, 3)]
    pos = corners[tris].astype(np.float32)  # (36, 3)
    nrm = np.repeat(np.array([n for _, n in quads], np.float32), 6, axis=0)  # (36, 3)
    uv = (pos[:, :2] + pos[:, 2:]).astype(np.float32)
    return MeshPart(pos, nrm, uv, material or Material())


def box(lo: tuple[float, ...], hi: tuple[float, ...], iid: int, **kw: object) -> SceneObject:
    return SceneObject(Mesh([box_part(lo, hi)]), np.eye(4), instance_id=iid, **kw)  # type: ignore[arg-type]


def look_at(eye: tuple[float, float, float], target: tuple[float, float, float]) -> np.ndarray:
    """(4, 4) c2w of an OpenCV camera at eye looking at target with world z up."""
    f = np.subtract(target, eye).astype(float)
    f /= np.linalg.norm(f)
    r = np.cross(f, (0.0, 0.0, 1.0))
    r /= np.linalg.norm(r)
    c2w = np.eye(4)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = r, np.cross(f, r), f, eye
    return c2w


def project(c2w: np.ndarray, intr: Intrinsics, pts: np.ndarray) -> np.ndarray:
    """(N, 2) pixel (u, v) of (N, 3) world points, by hand."""
    cam = (pts - c2w[:3, 3]) @ c2w[:3, :3]  # (N, 3) optical frame
    return np.stack([intr.fx * cam[:, 0] / cam[:, 2] + intr.cx,
                     intr.fy * cam[:, 1] / cam[:, 2] + intr.cy], axis=1)  # fmt: skip


def render(objects: list[SceneObject], intr: Intrinsics, c2w: np.ndarray) -> Frame:
    with Renderer(intr) as r:
        r.set_scene(objects, LIGHT)
        return r.render(c2w)


def test_box_face_projects_and_has_metric_depth() -> None:
    """test that a box seen head-on covers the pixels arithmetic gives, at its exact depth."""
    intr = Intrinsics(180.0, 200.0, 150.0, 110.0, 320, 240)
    # Camera at the origin looking along +x: optical x = world -y, optical y = world -z.
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)
    frame = render([box((3.0, -0.605, -0.4), (4.0, 0.5215, 0.7), 77)], intr, c2w)
    # Front face x = 3: u = 180 * (-y) / 3 + 150 in (118.71, 186.3), v = 200 * (-z) / 3 + 110 in
    # (63.3, 136.7): exactly the pixels whose centres lie inside, columns 119..186, rows 64..136.
    expected = np.zeros((240, 320), bool)
    expected[64:137, 119:187] = True
    assert np.array_equal(frame.instance == 77, expected)
    assert set(np.unique(frame.instance)) == {0, 77}
    # The face centre (3, -0.042, 0.15) projects to u = 152.5, v = 100, at depth 3 m.
    assert abs(frame.depth_m[100, 153] - 3.0) < 1e-3
    assert np.allclose(frame.depth_m[frame.instance == 77], 3.0, atol=1e-3)
    assert np.all(frame.depth_m[frame.instance == 0] == 0)
    assert frame.rgb.shape == (240, 320, 3) and frame.rgb.dtype == np.uint8
    assert frame.depth_m.dtype == np.float32 and frame.instance.dtype == np.uint16


def test_oblique_box_corners_land_on_computed_pixels() -> None:
    """test that an oblique view of a box has the silhouette extent of its projected corners."""
    intr = Intrinsics(250.0, 240.0, 170.3, 105.8, 320, 240)
    lo, hi = (1.0, 2.0, 0.0), (2.0, 3.0, 1.0)
    c2w = look_at((-1.5, -0.5, 2.2), (1.6, 2.4, 0.4))
    frame = render([box(lo, hi, 65535)], intr, c2w)
    corners = np.array([[x, y, z] for x in (1, 2) for y in (2, 3) for z in (0, 1)], float)
    uv = project(c2w, intr, corners)
    rows, cols = np.nonzero(frame.instance == 65535)
    assert abs(cols.min() - uv[:, 0].min()) <= 1 and abs(cols.max() - uv[:, 0].max()) <= 1
    assert abs(rows.min() - uv[:, 1].min()) <= 1 and abs(rows.max() - uv[:, 1].max()) <= 1
    # Back-projecting the depth of box pixels lands on the box surface.
    z = frame.depth_m[rows, cols]
    cam = np.stack([(cols - intr.cx) / intr.fx * z, (rows - intr.cy) / intr.fy * z, z], axis=1)
    world = cam @ c2w[:3, :3].T + c2w[:3, 3]
    dist = np.minimum(np.abs(world - np.array(lo)), np.abs(world - np.array(hi))).min(axis=1)
    assert np.all(world > np.array(lo) - 1e-3) and np.all(world < np.array(hi) + 1e-3)
    assert np.all(dist < 1e-3)


def test_floor_is_below_the_horizon() -> None:
    """test that a camera looking along world +x with z up sees the floor in the bottom half."""
    intr = Intrinsics.from_hfov(160, 120, 90.0)
    c2w = np.eye(4)
    c2w[:3, :3] = np.array([[0, 0, 1], [-1, 0, 0], [0, -1, 0]], float)  # columns: x, y, z axes
    c2w[:3, 3] = (0.0, 0.0, 1.5)
    frame = render([box((-20, -20, -0.1), (20, 20, 0.0), 5)], intr, c2w)
    floor = frame.instance == 5
    assert not floor[: intr.height // 2].any()
    # The floor ends 20 m ahead: every row below the image of that edge is all floor.
    edge_v = intr.cy + intr.fy * 1.5 / 20.0
    assert floor[int(np.ceil(edge_v)) + 1 :].all()
    # Straight down the bottom row: depth z = 1.5 m * fy / (v - cy).
    v = intr.height - 1
    assert abs(frame.depth_m[v, 80] - 1.5 * intr.fy / (v - intr.cy)) < 1e-3


def test_topdown_upper_box_wins_on_the_right_cells() -> None:
    """test that the top-down map shows the upper of two stacked boxes on exactly its cells."""
    geom = MapGeometry(-0.5, -0.3, 0.05, 40, 70)
    objects = [
        box((1.0, 0.5, 0.0), (2.0, 1.0, 0.5), 3),
        box((1.5, 0.5, 0.5), (2.5, 1.0, 0.8), 4),
        box((0.0, 0.0, 2.4), (0.5, 0.5, 2.6), 9),  # entirely above z_max: cut away
        box((-1.0, -1.0, 1.0), (5.0, 5.0, 1.1), 0, top_down=False),  # a "ceiling"
    ]
    with Renderer(Intrinsics.from_hfov(64, 48)) as r:
        r.set_scene(objects, LIGHT)
        inst, top = r.render_topdown(geom, z_max_m=2.3)
    rr, cc = np.mgrid[0 : geom.rows, 0 : geom.cols]
    x, y = geom.cell_centre(rr, cc)
    in_a = (x > 1.0) & (x < 2.0) & (y > 0.5) & (y < 1.0)
    in_b = (x > 1.5) & (x < 2.5) & (y > 0.5) & (y < 1.0)
    expected = np.where(in_b, 4, np.where(in_a, 3, 0))
    assert inst.shape == (40, 70) and inst.dtype == np.uint16 and top.dtype == np.float32
    assert np.array_equal(inst, expected)
    assert np.allclose(top[in_b], 0.8, atol=1e-5) and np.allclose(top[in_a & ~in_b], 0.5, atol=1e-5)
    assert np.all(np.isneginf(top[expected == 0]))


def test_topdown_tiles_agree_with_one_pass() -> None:
    """test that a top-down map rendered in small tiles equals the single-pass one."""
    geom = MapGeometry(0.0, 0.0, 0.03, 45, 61)
    objects = [box((0.2, 0.1, 0.0), (1.1, 0.9, 0.4), 1), box((0.5, 0.6, 0.0), (1.7, 1.2, 0.9), 2)]
    maps = []
    for tile in (4096, 16):
        with Renderer(Intrinsics.from_hfov(64, 48), topdown_tile=tile) as r:
            r.set_scene(objects, LIGHT)
            maps.append(r.render_topdown(geom, 2.3))
    assert np.array_equal(maps[0][0], maps[1][0]) and np.array_equal(maps[0][1], maps[1][1])
    assert set(np.unique(maps[0][0])) == {0, 1, 2}


def test_renders_are_bit_identical() -> None:
    """test that the same textured scene and pose give bit-identical frames, twice and anew."""
    rng = np.random.default_rng(3)
    tex, _ = floor_texture(rng, "kitchen")
    objects = [
        SceneObject(Mesh([box_part((-3, -3, -0.1), (3, 3, 0), Material(texture=tex))]), np.eye(4)),
        SceneObject(
            Mesh([box_part((0.5, -0.5, 0), (1.5, 0.5, 1), Material((0.7, 0.2, 0.1)))]),
            np.eye(4),
            instance_id=12,
        ),
    ]
    intr = Intrinsics.from_hfov(128, 96)
    lighting = Lighting.random(rng, [(0.0, 0.0), (2.0, 1.0)], 2.5)
    c2w = look_at((-2.0, -1.0, 1.4), (1.0, 0.0, 0.5))
    with Renderer(intr) as r:
        r.set_scene(objects, lighting)
        a, b = r.render(c2w), r.render(c2w)
    with Renderer(intr) as r:
        r.set_scene(objects, lighting)
        c = r.render(c2w)
    for f in (b, c):
        assert np.array_equal(a.rgb, f.rgb) and np.array_equal(a.instance, f.instance)
        assert np.array_equal(a.depth_m, f.depth_m)
    assert a.rgb.std() > 5 and 12 in a.instance


def test_set_scene_replaces_the_scene() -> None:
    """test that a second set_scene replaces the first scene's objects."""
    intr = Intrinsics.from_hfov(64, 48)
    c2w = look_at((-3.0, 0.0, 0.5), (0.0, 0.0, 0.5))
    with Renderer(intr) as r:
        r.set_scene([box((-0.5, -0.5, 0), (0.5, 0.5, 1), 257)], LIGHT)
        first = r.render(c2w)
        r.set_scene([box((-0.5, -0.5, 0), (0.5, 0.5, 1), 31000)], LIGHT)
        second = r.render(c2w)
    assert set(np.unique(first.instance)) == {0, 257}
    assert set(np.unique(second.instance)) == {0, 31000}


def write_pat(path: Path, px: np.ndarray, name: bytes = b"Test") -> None:
    """A GIMP .pat file of (H, W, bpp) uint8 pixels."""
    h, w, bpp = px.shape
    header = struct.pack(">5I", 24 + len(name) + 1, 1, w, h, bpp) + b"GPAT" + name + b"\0"
    path.write_bytes(header + px.tobytes())


@pytest.mark.parametrize("bpp", [1, 2, 3, 4])
def test_gimp_pattern_reader_decodes_every_pixel_format(tmp_path: Path, bpp: int) -> None:
    """test that a .pat of each bytes-per-pixel decodes to the right (H, W, 3) pixels."""
    px = np.random.default_rng(bpp).integers(0, 256, (5, 7, bpp), dtype=np.uint8)
    write_pat(tmp_path / "t.pat", px)
    rgb = load_gimp_pattern(tmp_path / "t.pat")
    assert rgb.shape == (5, 7, 3) and rgb.dtype == np.uint8
    expected = px[:, :, :3] if bpp >= 3 else np.repeat(px[:, :, :1], 3, axis=2)
    assert np.array_equal(rgb, expected)


def test_installed_gimp_patterns_load() -> None:
    """test that the curated installed GIMP floor and wall patterns load with their shapes."""
    floors, walls = gimp_patterns("floor"), gimp_patterns("wall")
    if not floors:
        pytest.skip("gimp-data is not installed")
    assert len(walls) > 0
    parquet = load_gimp_pattern(next(p for p in floors if p.name == "parque1.pat"))
    assert parquet.shape == (64, 64, 3)
    for p in floors + walls:
        assert load_gimp_pattern(p).ndim == 3


def test_texture_generators_give_rgb_and_tile_size() -> None:
    """test that procedural, floor and wall textures are RGB uint8 with a positive tile size."""
    rng = np.random.default_rng(0)
    for kind in PROCEDURAL_KINDS:
        tex = procedural(kind, rng)
        assert tex.shape == (256, 256, 3) and tex.dtype == np.uint8 and tex.std() > 1
    for _ in range(10):
        for tex, tile_m in (floor_texture(rng, "bathroom"), floor_texture(rng, "bedroom"),
                            wall_texture(rng)):  # fmt: skip
            assert tex.ndim == 3 and tex.shape[2] == 3 and tex.dtype == np.uint8
            assert 0.1 < tile_m < 3.0


def test_ambient_occlusion_darkens_the_crease_and_not_the_open_floor() -> None:
    """test that with ambient occlusion the floor where it meets a wall gets darker while open
    floor keeps its colour, and that with it off frames are bit-identical to a plain renderer."""
    from sim.render import LightConfig

    intr = Intrinsics.from_hfov(160, 120, 90.0)
    objects = [box((-5, -5, -0.1), (5, 5, 0.0), 1), box((2.0, -5, 0.0), (2.2, 5, 2.5), 2)]
    c2w = look_at((-1.0, 0.0, 1.2), (2.0, 0.0, 0.0))
    plain = render(objects, intr, c2w)
    with Renderer(intr, light=LightConfig()) as r:
        r.set_scene(objects, LIGHT)
        off = r.render(c2w)
    assert np.array_equal(off.rgb, plain.rgb) and np.array_equal(off.depth_m, plain.depth_m)
    with Renderer(intr, light=LightConfig(ambient_occlusion=0.8)) as r:
        r.set_scene(objects, LIGHT)
        ao = r.render(c2w)
    assert np.array_equal(ao.depth_m, plain.depth_m) and np.array_equal(ao.instance, plain.instance)
    floor = plain.instance == 1
    rows = np.flatnonzero(floor[:, 80])
    crease, open_floor = rows.min(), rows.max()  # the floor's far edge meets the wall
    darker = plain.rgb.astype(int) - ao.rgb.astype(int)
    assert darker[crease + 1, 80].mean() > 8
    assert np.abs(darker[open_floor, 80]).max() <= 1


def test_lamps_add_warm_lights_inside_the_rooms() -> None:
    """test that with_lamps adds n lamps per room within its walls at lamp height, keeping the
    room lights."""
    rng = np.random.default_rng(0)
    base = Lighting.random(rng, [(1.0, 1.0), (4.0, 1.0)], 2.5)
    lit = base.with_lamps(np.random.default_rng(1), [(0, 0, 2, 2), (3, 0, 5, 2)], 2)
    assert lit.points[:2] == base.points and len(lit.points) == 6
    for p, (x0, x1) in zip(lit.points[2:], ((0, 2), (0, 2), (3, 5), (3, 5)), strict=True):
        assert x0 + 0.3 <= p.position[0] <= x1 - 0.3 and 0.5 <= p.position[2] <= 1.7
        assert p.color[0] > p.color[2]  # warm
