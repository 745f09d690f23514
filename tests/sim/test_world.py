"""A rendered world and its tour file: geometry against geometry, the MCAP, determinism."""

import json

import numpy as np
from mcap.reader import make_reader

from sim.render import Renderer
from storage.conventions import backproject

from .conftest import SMALL


def test_backprojected_instance_pixels_land_on_their_cells(small_world):
    """test that each instance's pixels, lifted with depth and pose, fall on its top-down cells."""
    w = small_world
    intr = SMALL.intrinsics
    with Renderer(intr) as r:
        r.set_scene(w.objects, w.lighting)
        inst_map, _ = r.render_topdown(w.geom, w.house.config.wall_height_m - 0.05)
        hits = total = 0
        for i in np.linspace(0, len(w.c2w) - 1, 12).astype(int):
            f = r.render(w.c2w[i])
            pts = backproject(f.depth_m, intr, w.c2w[i])  # (H, W, 3)
            sel = (f.instance > 0) & (f.depth_m > 0)
            ids = f.instance[sel].astype(np.int64)
            row, col = w.geom.cells_of(pts[sel][:, 0], pts[sel][:, 1])
            ok = np.zeros(len(ids), bool)
            for dr in (-1, 0, 1):
                for dc in (-1, 0, 1):
                    rr = np.clip(row + dr, 0, w.geom.rows - 1)
                    cc = np.clip(col + dc, 0, w.geom.cols - 1)
                    ok |= inst_map[rr, cc] == ids
            hits += int(ok.sum())
            total += len(ids)
    assert total > 1000
    # pixels under another piece's top (a chair under a table, a sofa under a cushion) are the
    # only ones allowed to miss
    assert hits / total > 0.9, hits / total


def test_tour_file_reads_with_the_plain_mcap_library(small_tour):
    """test that the plain mcap reader sees the topics, schemas, metadata and attachments."""
    path, summary = small_tour
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        s = reader.get_summary()
        topics = {c.topic: s.schemas[c.schema_id].name for c in s.channels.values()}
        counts = {s.channels[k].topic: v for k, v in s.statistics.channel_message_counts.items()}
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
        attachments = {a.name: a.data for a in reader.iter_attachments()}
    assert topics["/camera/color"] == "foxglove.CompressedImage"
    assert topics["/camera/depth"] == "foxglove.RawImage"
    assert topics["/camera/calibration"] == "foxglove.CameraCalibration"
    assert topics["/camera/pose"] == "foxglove.FrameTransform"
    assert topics["/gt/instances"] == "foxglove.RawImage"
    assert counts["/camera/color"] == counts["/camera/depth"] == 120 == summary["frames"]
    m = meta["emqa.map"]
    assert float(m["cell_m"]) == 0.02 and int(m["rows"]) > 0 and int(m["cols"]) > 0
    assert {"gt/semantic_map.png", "gt/instance_map.png", "gt/questions.json"} <= set(attachments)
    questions = json.loads(attachments["gt/questions.json"])
    assert questions, "a 120-frame tour of a furnished house asks something"
    for q in questions:
        for runs in q["seen"].values():
            assert all(0 <= a <= b < 120 for a, b in runs)  # only the frames written


def test_summary_reports_the_house_and_its_questions(small_tour):
    """test that the summary line carries frames, rooms, area, instances, questions, fps."""
    _, s = small_tour
    assert s["frames"] == 120 and 3 <= s["rooms"] <= 4
    assert 30 <= s["area_m2"] <= 62
    assert sum(s["instances"].values()) >= 5
    assert set(s["questions"]) <= {"spatial", "first", "last"} and s["questions"]
    assert s["render_fps"] > 0


def test_ground_truth_round_trips_through_the_reader(small_tour):
    """test that the tour's own reader gives back frames and ground truth that agree."""
    from storage.tourfile import read_frames, read_ground_truth

    path, _ = small_tour
    gt = read_ground_truth(path)
    frames = list(read_frames(path))
    assert len(frames) == 120
    assert gt.instance_map.shape == (gt.geom.rows, gt.geom.cols)
    ids = set(np.unique(gt.instance_map).tolist()) - {0}
    assert ids <= {int(k) for k in gt.instances}
    sem_ids = np.unique(gt.semantic_map[gt.instance_map > 0])
    assert sem_ids.min() >= 1 and sem_ids.max() <= 12
    seen_ids = {int(i) for f in frames for i in np.unique(f.instances)} - {0}
    assert seen_ids <= {int(k) for k in gt.instances}


def test_rendering_is_deterministic(small_world):
    """test that the same world renders bit-identical frames in two renderers."""
    w = small_world
    outs = []
    for _ in range(2):
        with Renderer(SMALL.intrinsics) as r:
            r.set_scene(w.objects, w.lighting)
            f = r.render(w.c2w[len(w.c2w) // 2])
            outs.append((f.rgb.copy(), f.depth_m.copy(), f.instance.copy()))
    for a, b in zip(outs[0], outs[1], strict=True):
        assert np.array_equal(a, b)


def test_a_varied_mesh_is_stretched_recoloured_and_leaves_the_original_alone():
    """test that Mesh.varied scales positions per axis, keeps normals unit and normal to the
    stretched surfaces, multiplies colours and textures by the gains (clipped), and copies."""
    from sim.mesh import Material, Mesh, MeshPart

    # one triangle in the plane x + y = 1 (normal (1, 1, 0) / sqrt 2)
    pos = np.array([[1, 0, 0], [0, 1, 0], [0, 1, 1]], np.float32)
    nrm = np.tile(np.array([[1, 1, 0]], np.float32) / np.sqrt(2), (3, 1))
    tex = np.full((2, 2, 3), 200, np.uint8)
    mesh = Mesh([MeshPart(pos, nrm, np.zeros((3, 2), np.float32),
                          Material((0.5, 0.9, 0.2), tex, "m"))])  # fmt: skip
    v = mesh.varied((2.0, 1.0, 0.5), (1.2, 1.4, 0.5))
    p = v.parts[0]
    np.testing.assert_allclose(p.positions, pos * [2.0, 1.0, 0.5])
    # the stretched plane x / 2 + y = 1 has normal (1/2, 1, 0), made unit
    want = np.array([0.5, 1.0, 0.0]) / np.linalg.norm([0.5, 1.0, 0.0])
    np.testing.assert_allclose(p.normals, np.tile(want, (3, 1)), atol=1e-6)
    edges = p.positions[1:] - p.positions[0]
    np.testing.assert_allclose(edges @ p.normals[0], 0.0, atol=1e-6)
    np.testing.assert_allclose(p.material.color, (0.6, 1.0, 0.1), atol=1e-6)
    assert p.material.texture[0, 0].tolist() == [240, 255, 100] and tex[0, 0, 0] == 200
    assert np.array_equal(mesh.parts[0].positions, pos)


def test_model_variety_makes_each_placed_model_a_variant_of_its_catalog_model():
    """test that with model_variety each placed catalog model has its own size within the
    stated factors of the catalog's, its mesh filling that box, while the house is the same;
    without it, the catalog sizes; and that out-of-range values are refused (the CLI with
    exit code 2)."""
    import dataclasses

    import pytest

    from service.cli import main
    from sim import furniture
    from sim.world import generate_world

    plain = generate_world(5, "train", SMALL)
    varied = generate_world(5, "train", dataclasses.replace(SMALL, model_variety=0.2))
    assert plain.house == varied.house
    catalog = {m.key: m for m in furniture.catalog()}
    stretched = 0
    for world in (plain, varied):
        for p in world.placements:
            if p.key not in catalog or catalog[p.key].library == furniture.PROCEDURAL:
                continue
            m = catalog[p.key]
            f = np.array(p.size) / [m.width_m, m.depth_m, m.height_m]
            if world is plain:
                np.testing.assert_allclose(f, 1.0)
                continue
            assert np.all((f > 0.8 - 1e-9) & (f < 1.2 + 1e-9)), (p.key, f)
            lo, hi = p.mesh.bounds()
            np.testing.assert_allclose(hi - lo, p.size, rtol=0.02, atol=0.01)
            stretched += int(np.abs(f - 1).max() > 0.02)
    assert stretched >= 3
    with pytest.raises(ValueError, match="variety"):
        generate_world(5, "train", dataclasses.replace(SMALL, model_variety=0.7))
    assert main(["sim", "dataset", "--houses", "1", "--out", "x", "--model-variety", "0.5"]) == 2


def test_default_world_renders_the_frames_it_always_did(small_world):
    """test that every 40th frame of the small world's tour renders bit for bit as before the
    sensor and camera models existed (hash recorded from that code, Mesa llvmpipe)."""
    import hashlib

    h = hashlib.sha256()
    with Renderer(SMALL.intrinsics) as r:
        r.set_scene(small_world.objects, small_world.lighting)
        for c2w in small_world.c2w[::40]:
            f = r.render(c2w)
            for a in (f.rgb, f.depth_m, f.instance):
                h.update(a.tobytes())
    assert h.hexdigest() == "91ca7c7c51437f2e6d5cdbed3f2f9d905d311b4c2597bf8c105270852931c421"


def test_a_sensed_tour_keeps_the_renderers_ground_truth(tmp_path):
    """test that a tour written through the Kinect sensor model has depth only within 0.4-5 m,
    with holes, changed colour and its sensor in the metadata, while its poses, instance frames
    and ground truth equal those of the same tour without it."""
    import dataclasses

    from mcap.reader import make_reader

    from sim.sensor import SensorConfig
    from sim.world import write_tour
    from storage.tourfile import read_frames, read_ground_truth

    kinect = dataclasses.replace(SMALL, sensor=SensorConfig.preset("kinect"))
    paths = {}
    for name, cfg in (("plain", SMALL), ("kinect", kinect)):
        paths[name] = tmp_path / f"{name}.mcap"
        write_tour(5, paths[name], "train", cfg, max_frames=12)
    plain, sensed = (list(read_frames(paths[k])) for k in ("plain", "kinect"))
    valid = np.concatenate([f.depth_m.ravel() for f in sensed])
    valid = valid[valid > 0]
    assert valid.min() >= 0.4 and valid.max() <= 5.0
    assert np.mean([(f.depth_m > 0).mean() for f in sensed]) < 0.98
    assert np.mean([(f.depth_m > 0).mean() for f in plain]) > 0.99
    for a, b in zip(plain, sensed, strict=True):
        assert np.array_equal(a.c2w, b.c2w) and np.array_equal(a.instances, b.instances)
        assert not np.array_equal(a.rgb, b.rgb)
    ga, gb = read_ground_truth(paths["plain"]), read_ground_truth(paths["kinect"])
    assert np.array_equal(ga.instance_map, gb.instance_map)
    assert ga.questions == gb.questions
    with open(paths["kinect"], "rb") as f:
        tour_meta = [
            dict(m.metadata) for m in make_reader(f).iter_metadata() if m.name == "emqa.tour"
        ]
    sensor = [m["sensor"] for m in tour_meta if "sensor" in m]
    assert sensor and set(sensor[0].split(",")) == set(SensorConfig.preset("kinect").enabled)
