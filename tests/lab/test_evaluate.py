"""The evaluator: metrics by hand, grid alignment, the equivalences its shortcuts rely on, and one
tiny generated house through every method."""

from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from lab._evalmodels import Method, RandomSizes
from lab.evaluate import _paired, evaluate, format_table
from lab.ingest import _egobuffer_answers, _ingest
from lab.metrics import (
    EgoSampling,
    MaskScores,
    QuestionScores,
    mask_scores,
    mean_sem,
    pick_frames,
    score_tour,
    summarise,
    to_grid,
)
from lab.outputs import _map_input
from models.baselines import EgoBuffer, EgoBufferConfig, EgoBufferMode
from models.encoder import RGBDEncoder
from models.pipeline import Frames
from sim.house import HouseConfig
from sim.world import WorldConfig, write_tour
from storage.conventions import CATEGORIES, MapGeometry
from storage.tourfile import read_frames, read_ground_truth
from tests.models._model_helpers import TINY_ENCODER, TINY_MEMORY, random_frames, tiny_pipeline

TINY_WORLD = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=3, max_area_m2=45))
TINY_SIZES = RandomSizes(
    TINY_ENCODER,
    TINY_MEMORY,
    8,
    EgoBufferConfig(width=8, embed_dim=16, dec_width=4, map_size=50),
)


@pytest.fixture(scope="module")
def tiny_tour(tmp_path_factory: pytest.TempPathFactory):
    """A 40-frame tour of a small house with its ground truth."""
    path = tmp_path_factory.mktemp("eval") / "test-00007-40.mcap"
    write_tour(7, path, "test", TINY_WORLD, max_frames=40)
    return path


@pytest.fixture(scope="module")
def tiny_result(tiny_tour):
    return evaluate([tiny_tour], random_init=True, sizes=TINY_SIZES)


def test_mask_scores_match_hand_counts() -> None:
    """test that IoU, precision and recall count intersection, union and sizes as by hand."""
    pred = np.array([[1, 1, 0], [1, 0, 0]], bool)  # 3 cells
    gt = np.array([[0, 1, 1], [1, 0, 0]], bool)  # 3 cells, 2 shared
    s = mask_scores(pred, gt)
    assert (s.iou, s.precision, s.recall) == pytest.approx((2 / 4, 2 / 3, 2 / 3))
    valid = np.array([[0, 1, 1], [1, 1, 1]], bool)  # drops the predicted-only corner
    s = mask_scores(pred, gt, valid)
    assert (s.iou, s.precision, s.recall) == pytest.approx((2 / 3, 1.0, 2 / 3))


def test_mask_scores_conventions_for_empty_masks() -> None:
    """test that empty predictions score 0 precision and both-empty masks IoU 1."""
    empty, gt = np.zeros((2, 2), bool), np.eye(2, dtype=bool)
    assert mask_scores(empty, gt) == MaskScores(0.0, 0.0, 0.0)
    assert mask_scores(empty, empty).iou == 1.0
    with pytest.raises(ValueError, match="differ in shape"):
        mask_scores(empty, np.zeros((3, 2), bool))


def test_mean_sem_and_summarise_by_hand() -> None:
    """test that the standard error is the sample std over sqrt(n), and empty lists are null."""
    mean, sem = mean_sem([0.2, 0.4, 0.9])
    assert mean == pytest.approx(0.5)
    assert sem == pytest.approx(math.sqrt((0.09 + 0.01 + 0.16) / 2) / math.sqrt(3))
    assert mean_sem([0.3]) == (0.3, 0.0)
    s = summarise([MaskScores(1.0, 0.5, 0.25), MaskScores(0.0, 0.5, 0.75)])
    assert (s["iou"], s["iou_sem"], s["precision_sem"], s["recall"], s["n"]) == pytest.approx(
        (0.5, 0.5, 0.0, 0.5, 2)
    )
    assert summarise([])["iou"] is None


def test_to_grid_puts_each_cell_at_its_world_position() -> None:
    """test that a prediction on a shifted grid lands on the ground-truth cells of its points."""
    dst = MapGeometry(-0.1, -0.1, 0.02, 40, 60)  # a ground-truth grid
    src = MapGeometry(0.0, -1.0, 0.02, 100, 50)  # a memory grid on world (0, 0)'s lattice
    x, y = np.array([0.31, 0.0, 0.95]), np.array([-0.05, 0.61, 0.4])  # world points
    r, c = src.cells_of(x, y)
    pred = np.zeros((src.rows, src.cols), bool)
    pred[r, c] = True
    out = to_grid(pred, src, dst)
    rr, cc = dst.cells_of(x, y)
    assert out.shape == (40, 60) and out.sum() == 3 and out[rr, cc].all()
    # Cells of dst beyond src (x < 0) stay empty; src cells beyond dst (y >= 0.7) are cut off.
    assert not out[:, :5].any() and to_grid(np.ones((1, 100, 50)), src, dst)[0].sum() == 40 * 50
    with pytest.raises(ValueError, match="one lattice"):
        to_grid(pred, replace(src, origin_x=0.01), dst)


def test_pick_frames_spreads_over_the_qualifying_frames() -> None:
    """test that up to K frames with enough answer pixels are taken, evenly spaced, ends kept."""
    pixels = np.zeros(100, np.int64)
    pixels[10:60] = 80
    pixels[30] = 49  # too few
    got = pick_frames(pixels, EgoSampling(frames=5, min_pixels=50))
    assert len(got) == 5 and got[0] == 10 and got[-1] == 59 and (pixels[got] >= 50).all()
    assert np.diff(got).min() >= 10
    assert list(pick_frames(pixels[:12], EgoSampling(10, 50))) == [10, 11]


@pytest.mark.parametrize("mode", list(EgoBufferMode))
def test_egobuffer_chunk_answers_equal_the_forward_pass(mode: EgoBufferMode) -> None:
    """test that the evaluator's shared-chunk EgoBuffer path equals EgoBuffer.forward."""
    cfg = EgoBufferConfig(
        mode=mode.value, feat_dim=8, width=8, embed_dim=16, q_dim=16, dec_width=4, map_size=50
    )
    net = EgoBuffer(cfg).eval()
    feats, q = torch.randn(7, 8, 12, 16), torch.randn(3, 16)
    with torch.no_grad():
        want = torch.sigmoid(net(feats[None].expand(3, -1, -1, -1, -1), q))
        got = _egobuffer_answers(net, feats, q)
    torch.testing.assert_close(got, want)


@pytest.mark.parametrize("heights", [False, True])
def test_ingest_equals_update_memory_and_map_input_equals_memory_input(heights: bool) -> None:
    """test that ingesting with the encoder outputs kept builds the memory update_memory does
    (with an encoder reading heights too)."""
    pipe = tiny_pipeline()
    if heights:
        pipe.encoder = RGBDEncoder(replace(TINY_ENCODER, height_input=True)).eval()
    f = random_frames(10)
    c2w = f.c2w.clone()
    c2w[:, :2, 3] *= 0.2  # cameras within 0.4 m and depth within 1 m: a small map, fast
    frames = Frames(f.rgb, f.depth_m * 0.3, c2w, f.intr)
    a, b = pipe.new_state(), pipe.new_state()
    pipe.update_memory(a, frames)
    with torch.no_grad():
        for lo in range(0, 10, 4):
            part = frames.slice(lo, lo + 4)
            logits, feats = _ingest(pipe, b, Frames(part.rgb, part.depth_m, part.c2w, part.intr))
    assert logits.shape == (2, 13, 24, 32) and feats.shape[1] == TINY_ENCODER.feat_dim
    assert a.geom == b.geom
    torch.testing.assert_close(a.features, b.features)
    assert torch.equal(a.observed, b.observed)
    torch.testing.assert_close(_map_input(pipe, b, b.temporal_map), pipe.memory_input(a))


def test_a_perfect_predictor_scores_one_through_a_shifted_grid(tiny_tour) -> None:
    """test that the ground-truth answers, moved onto a memory-like grid and back, score IoU 1,
    and that predictions one cell off score lower (the metric path can fail)."""
    gt = read_ground_truth(tiny_tour)
    assert gt is not None and gt.observed_map is not None and gt.questions
    masks = np.stack(
        [np.isin(gt.instance_map, q["answer_instances"]) & gt.observed_map for q in gt.questions]
    )
    mem = MapGeometry(-1.0, -2.0, gt.geom.cell_m, 400, 500)  # on world (0, 0)'s lattice
    back = to_grid(to_grid(masks, gt.geom, mem), mem, gt.geom)
    off = np.roll(back, 1, axis=-1)
    scores = score_tour(lambda: read_frames(tiny_tour), gt, {"gt": back, "off": off})
    perfect, shifted = scores["gt"], scores["off"]
    assert len(perfect) == len(gt.questions)
    assert all(s.topdown == MaskScores(1.0, 1.0, 1.0) for s in perfect)
    assert np.mean([s.topdown.iou for s in shifted]) < 0.95
    # Egocentric: the top-down answer carried to the frames' pixels covers most answer pixels.
    ego = [s.egocentric for s in perfect if s.egocentric is not None]
    assert ego and np.mean([e.recall for e in ego]) > 0.5 and np.mean([e.iou for e in ego]) > 0.3


@pytest.mark.slow
def test_evaluate_reports_every_method_with_fractions(tiny_result) -> None:
    """test that the result has every method with top-down, egocentric, per-type and
    per-category metrics in [0, 1], standard errors, counts and timings, and serialises as
    strict JSON."""
    r = tiny_result
    json.dumps(r, allow_nan=False)
    assert r["houses"] == 1 and r["questions"] > 0 and r["random_init"] is True
    assert list(r["methods"]) == [m.value for m in Method]
    for name, m in r["methods"].items():
        assert "skipped" not in m, name
        assert m["topdown"]["n"] == r["questions"] and m["wall_s"] >= 0
        assert sum(m["by_type"][t]["n"] for t in ("spatial", "first", "last")) == r["questions"]
        assert sum(b["n"] for b in m["by_category"].values()) == r["questions"]
        assert set(m["by_category"]) <= set(CATEGORIES) and "" not in m["by_category"]
        blocks = [m["topdown"], m["egocentric"], *(b for b in m["by_type"].values() if b["n"]),
                  *m["by_category"].values()]  # fmt: skip
        for block in blocks:
            for key in ("iou", "iou_sem", "recall", "recall_sem", "precision", "precision_sem"):
                assert 0.0 <= block[key] <= 1.0, (name, key, block[key])
    # the paired comparisons, question by question, of the same per-question IoUs
    pair = r["paired"]["Ours+temporal - Ours"]
    assert list(r["paired"]) == ["Ours+temporal - Ours", "Ours+temporal - SMNetDecoder"]
    assert pair["all"]["n"] == r["questions"]
    a, b = r["methods"]["Ours+temporal"]["topdown"], r["methods"]["Ours"]["topdown"]
    assert pair["all"]["diff"] == pytest.approx(a["iou"] - b["iou"])
    assert pair["all"]["wins"] + pair["all"]["losses"] <= r["questions"]
    table = format_table(r)
    assert "question by question" in table and "top-down IoU by category" in table
    for c, b in r["methods"]["Ours+temporal"]["by_category"].items():
        assert f"{c} ({b['n']})" in table


def test_short_tours_are_windows_of_the_tour_with_their_own_questions(tiny_tour, tmp_path):
    """test that each short tour file holds 20 consecutive frames of the tour unchanged, a
    250x250 crop of its maps, the cells its frames observe and questions with steps inside the
    window; that cutting again reuses the files; and that evaluate scores every question."""
    from lab.short import short_tour_files

    paths = short_tour_files([tiny_tour], tmp_path / "short", per_tour=3)
    assert 1 <= len(paths) <= 3
    full = list(read_frames(tiny_tour))
    gt_full = read_ground_truth(tiny_tour)
    for p in paths:
        start = int(p.stem.rsplit("-", 1)[1])
        frames, gt = list(read_frames(p)), read_ground_truth(p)
        assert [f.index for f in frames] == list(range(20))
        for f, g in zip(frames, full[start : start + 20], strict=True):
            assert np.array_equal(f.rgb, g.rgb) and np.array_equal(f.depth_m, g.depth_m)
            assert np.allclose(f.c2w, g.c2w, atol=1e-9)  # a pose as stored: to its rounding
        assert gt.semantic_map.shape == gt.instance_map.shape == gt.observed_map.shape == (250, 250)
        assert gt.questions and gt.observed_map.any()
        assert set(np.unique(gt.instance_map)) <= set(np.unique(gt_full.instance_map))
        for q in gt.questions:
            assert all(0 <= a <= b < 20 for runs in q["seen"].values() for a, b in runs)
    mtimes = [p.stat().st_mtime_ns for p in paths]
    assert short_tour_files([tiny_tour], tmp_path / "short", per_tour=3) == paths
    assert [p.stat().st_mtime_ns for p in paths] == mtimes
    r = evaluate(paths, random_init=True, sizes=TINY_SIZES, methods=["Ours+temporal"])
    assert r["questions"] == sum(len(read_ground_truth(p).questions) for p in paths)
    with pytest.raises(ValueError, match="at least 1"):
        short_tour_files([tiny_tour], tmp_path / "short", per_tour=0)


def test_paired_differences_by_hand() -> None:
    """test that the paired comparison is the mean and s.e. of per-question differences, by
    type, with wins and losses counted."""
    s = lambda t, iou: QuestionScores(t, MaskScores(iou, 0.0, 0.0), None)  # noqa: E731
    a = [s("spatial", 0.5), s("spatial", 0.7), s("first", 0.4), s("last", 0.2)]
    b = [s("spatial", 0.4), s("spatial", 0.7), s("first", 0.1), s("last", 0.3)]
    got = _paired(a, b)
    mean, sem = mean_sem([0.1, 0.0, 0.3, -0.1])
    assert (got["all"]["diff"], got["all"]["diff_sem"]) == pytest.approx((mean, sem))
    assert (got["all"]["wins"], got["all"]["losses"], got["all"]["n"]) == (2, 1, 4)
    assert got["spatial"]["diff"] == pytest.approx(0.05) and got["spatial"]["wins"] == 1
    assert got["first"] == {"diff": pytest.approx(0.3), "diff_sem": 0.0, "wins": 1, "losses": 0,
                            "n": 1}  # fmt: skip
    assert _paired(a[:1], b[:1])["last"]["diff"] is None


def test_evaluate_skips_methods_without_weights(tiny_tour, tmp_path) -> None:
    """test that missing weights skip a method with the missing path, and a subset can be run."""
    empty = evaluate([tiny_tour], tmp_path, methods=["SMNetDecoder", "Ours"])
    assert list(empty["methods"]) == ["SMNetDecoder", "Ours"]
    assert empty["methods"]["SMNetDecoder"]["skipped"].startswith(f"no weights at {tmp_path}")
    assert empty["questions"] > 0
    tiny_pipeline().save_dir(tmp_path)  # the shared encoder + memory and Ours+temporal only
    r = evaluate([tiny_tour], tmp_path, methods=["SMNetDecoder", "Ours", "Ours+temporal"])
    assert r["methods"]["Ours"] == {
        "skipped": f"no weights at {tmp_path / 'ours'}/lingunet.safetensors"
    }
    assert r["methods"]["SMNetDecoder"]["topdown"]["n"] == r["questions"]
    assert r["methods"]["Ours+temporal"]["topdown"]["n"] == r["questions"]


@pytest.mark.slow
def test_pose_noise_changes_the_memory_not_the_truth(tiny_tour, tiny_result) -> None:
    """test that --pose-noise builds the memory from noisy poses (other answers, same
    questions and ground truth) and is recorded in the result."""
    from lab.ingest import EvalConfig
    from service.settings import DEFAULT_WEIGHTS_DIR

    noisy = evaluate([tiny_tour], random_init=True, sizes=TINY_SIZES,
                     methods=["Ours+temporal", "SMNetDecoder"],
                     config=EvalConfig(pose_noise="independent:1"))  # fmt: skip
    assert noisy["pose_noise"] == "independent:1" and tiny_result["pose_noise"] == "none"
    assert noisy["questions"] == tiny_result["questions"]
    # trained weights find the questions' objects, so a noisier memory shows in the scores
    # (untrained tiny ones may find none either way)
    exact, moved = (evaluate([tiny_tour], DEFAULT_WEIGHTS_DIR, methods=["SMNetDecoder"],
                             config=EvalConfig(pose_noise=n))["methods"]["SMNetDecoder"]
                    for n in ("none", "independent:5"))  # fmt: skip
    assert exact["topdown"]["iou"] > 0
    assert moved["topdown"] != exact["topdown"]  # the noisy memory answers differently


@pytest.mark.slow
def test_a_threshold_sweep_scores_every_threshold_from_one_ingestion(tiny_tour, tmp_path) -> None:
    """test that evaluate_tour's sweep gives each method's top-down IoU per question at each
    threshold, and that write_thresholds stores them where the loaders read them."""
    import json

    from lab._evalmodels import load_models
    from lab.calibrate import write_thresholds
    from lab.evaluate import evaluate_tour

    models = load_models(None, random_init=True, sizes=TINY_SIZES)
    methods = [Method.OURS_TEMPORAL, Method.LANG_ONLY]
    got = evaluate_tour(tiny_tour, models, methods, sweep=(0.0001, 0.5, 0.9999))
    n = len(read_ground_truth(tiny_tour).questions)
    assert set(got) == {0.0001, 0.5, 0.9999}
    for per in got.values():
        assert set(per) == set(methods) and all(len(v) == n for v in per.values())
        assert all(0.0 <= x <= 1.0 for v in per.values() for x in v)
    assert got[0.0001][Method.OURS_TEMPORAL] != got[0.9999][Method.OURS_TEMPORAL]
    (tmp_path / "pipeline.json").write_text(json.dumps({"use_temporal": True}))
    write_thresholds(tmp_path, {"Ours+temporal": 0.7, "Ours": 0.6})
    assert json.loads((tmp_path / "thresholds.json").read_text()) == {"Ours+temporal": 0.7,
                                                                      "Ours": 0.6}  # fmt: skip
    assert json.loads((tmp_path / "pipeline.json").read_text())["answer_threshold"] == 0.7


@pytest.mark.slow
def test_the_blend_sweep_scores_decoder_prior_heads_and_writes_their_weight(
    tiny_tour, tmp_path
) -> None:
    """test that with prior_weights the sweep also scores each (threshold, ratio) for the heads
    with a decoder prior only, that the ratio changes their answers and is undone afterwards,
    and that write_prior_weights stores a chosen ratio in the head's checkpoint."""
    from lab._evalmodels import load_models
    from lab.calibrate import write_prior_weights
    from lab.evaluate import evaluate_tour
    from models.lingunet import LingUNet

    models = load_models(None, random_init=True, sizes=TINY_SIZES)
    head = models.heads[Method.OURS_TEMPORAL]
    head.lingunet = LingUNet(replace(head.lingunet.config, decoder_prior=True)).eval()
    before = head.lingunet.prior_mix.detach().clone()
    methods = [Method.OURS_TEMPORAL, Method.LANG_ONLY]
    got = evaluate_tour(tiny_tour, models, methods, sweep=(0.0001,), prior_weights=(0.0, 5.0))
    assert set(got) == {0.0001, (0.0001, 0.0), (0.0001, 5.0)}
    assert set(got[(0.0001, 5.0)]) == {Method.OURS_TEMPORAL}
    # at a threshold this low only a heavily weighted prior (log-odds of -2.5 for a class of 13,
    # times 5) keeps cells out of the answer
    assert got[(0.0001, 0.0)] != got[(0.0001, 5.0)]
    assert torch.equal(head.lingunet.prior_mix, before)
    head.lingunet.save_checkpoint(tmp_path / "lingunet.safetensors")
    write_prior_weights(tmp_path, {"Ours+temporal": 2.0})
    mix = LingUNet.from_checkpoint(tmp_path / "lingunet.safetensors").prior_mix
    assert torch.allclose(mix, torch.tensor([before[0], 2.0 * before[0], before[2]]))
    write_prior_weights(tmp_path, {"Ours+temporal": "trained"})
    assert torch.equal(LingUNet.from_checkpoint(tmp_path / "lingunet.safetensors").prior_mix, mix)


@pytest.mark.slow
def test_the_timing_sweep_scores_the_temporal_head_and_writes_its_weight(
    tiny_tour, tmp_path
) -> None:
    """test that with timing_weights the sweep scores each (threshold, prior weight, timing
    weight) for the decoder-prior head with temporal features only (the blend as loaded too),
    that it restores the pipeline's config, and that calibrate's choice is written to
    pipeline.json, where the pipeline reads it."""
    import json

    from lab._evalmodels import load_models
    from lab.calibrate import write_timing_weight
    from lab.evaluate import evaluate_tour
    from models.lingunet import LingUNet
    from models.pipeline import Pipeline

    models = load_models(None, random_init=True, sizes=TINY_SIZES)
    for m in (Method.OURS_TEMPORAL, Method.OURS):
        head = models.heads[m]
        head.lingunet = LingUNet(replace(head.lingunet.config, decoder_prior=True)).eval()
    before = models.heads[Method.OURS_TEMPORAL].cfg
    methods = [Method.OURS_TEMPORAL, Method.OURS]
    got = evaluate_tour(tiny_tour, models, methods, sweep=(0.3,), prior_weights=(1.0,),
                        timing_weights=(0.0, 100.0))  # fmt: skip
    assert set(got) == {0.3, (0.3, 1.0), (0.3, None, 0.0), (0.3, None, 100.0), (0.3, 1.0, 0.0),
                        (0.3, 1.0, 100.0)}  # fmt: skip
    assert set(got[(0.3, 1.0)]) == set(methods)
    assert set(got[(0.3, 1.0, 100.0)]) == {Method.OURS_TEMPORAL}
    assert got[(0.3, None, 0.0)][Method.OURS_TEMPORAL] == got[0.3][Method.OURS_TEMPORAL]
    assert models.heads[Method.OURS_TEMPORAL].cfg == before
    (tmp_path / "pipeline.json").write_text(json.dumps({"use_temporal": True}))
    write_timing_weight(tmp_path, {"Ours+temporal": 20.0})
    assert json.loads((tmp_path / "pipeline.json").read_text())["instance_timing"] == 20.0
    pipe = models.heads[Method.OURS_TEMPORAL]
    pipe.save_dir(tmp_path / "w")
    cfg = json.loads((tmp_path / "w" / "pipeline.json").read_text()) | {"instance_timing": 20.0}
    (tmp_path / "w" / "pipeline.json").write_text(json.dumps(cfg))
    assert Pipeline.from_dir(tmp_path / "w").uses_timing


@pytest.mark.slow
def test_the_class_weight_fit_scores_as_evaluate_does_and_is_written(tiny_tour, tmp_path) -> None:
    """test that the class-weight fit scores a weighting exactly as `evaluate`'s own sweep
    scores the head with those weights set (a memory keeping class evidence, a decoder-prior
    head with the instance timing), never ends below where it began, and that
    write_class_weights stores its weights where the pipeline reads them."""
    from lab._evalmodels import load_models
    from lab.calibrate import (
        _fit_ious,
        _fit_tour,
        fit_class_weights,
        set_class_weights,
        write_class_weights,
    )
    from lab.evaluate import _sweep_topdown
    from lab.ingest import EvalConfig, _ingest_tour, _Timer
    from models.lingunet import LingUNet
    from models.pipeline import Pipeline

    torch.manual_seed(3)
    models = load_models(None, random_init=True, sizes=TINY_SIZES)
    models.ingest.cfg = replace(models.ingest.cfg, evidence_weight=0.5)
    ot = Method.OURS_TEMPORAL
    head = models.heads[ot]
    head.lingunet = LingUNet(replace(head.lingunet.config, decoder_prior=True)).eval()
    head.lingunet.prior_mix.data = torch.tensor([1.0, 1.0, 4.0])  # answers near 0.5
    head.cfg = replace(head.cfg, evidence_weight=0.5, instance_timing=50.0)
    ing = _ingest_tour(tiny_tour, models, [ot], EvalConfig(), _Timer())
    assert ing.state.evidence is not None
    k = head.memory_model.config.num_classes
    w = [0.3] + [1.0 + c for c in range(1, k)]
    thresholds = (0.3, 0.5, 0.7)
    fast = _fit_ious([_fit_tour(ing, head, ot)], head, w, thresholds)
    set_class_weights(head, w)
    with torch.no_grad():  # as evaluate_tour and calibrate run it
        swept = _sweep_topdown(ing, models, [ot], EvalConfig(), _Timer(), thresholds)
    set_class_weights(head, ())
    assert fast == pytest.approx([np.mean(swept[t][ot]) for t in thresholds], abs=1e-9)
    fit = fit_class_weights([ing], models, ot, thresholds, factors=(0.2, 5.0), rounds=1)
    assert len(fit["class_weights"]) == k and fit["threshold"] in thresholds
    assert fit["iou"] >= fit["iou_before"] and len(fit["trace"]) == k
    (tmp_path / "pipeline.json").write_text(json.dumps({"use_temporal": True}))
    write_class_weights(tmp_path, {"class_weights": w})
    assert json.loads((tmp_path / "pipeline.json").read_text())["class_weights"] == w
    pipe = models.heads[ot]
    pipe.save_dir(tmp_path / "w")
    cfg = json.loads((tmp_path / "w" / "pipeline.json").read_text()) | {"class_weights": w}
    (tmp_path / "w" / "pipeline.json").write_text(json.dumps(cfg))
    assert Pipeline.from_dir(tmp_path / "w").cfg.class_weights == tuple(w)


@pytest.mark.slow
def test_the_spatial_prior_fit_scores_as_evaluate_does_and_is_written(tiny_tour, tmp_path) -> None:
    """test that a spatial prior is scored by the fit exactly as `evaluate`'s sweep scores the
    head with it set (with class weights too), that it moves the spatial questions' answers
    only, that the fit picks the best of those it tries, and that write_spatial_prior stores
    it where the pipeline reads it."""
    from lab._evalmodels import load_models
    from lab.calibrate import (
        _fit_ious,
        _fit_tour,
        fit_spatial_prior,
        set_class_weights,
        set_spatial_prior,
        write_spatial_prior,
    )
    from lab.evaluate import _sweep_topdown
    from lab.ingest import EvalConfig, _ingest_tour, _Timer
    from models.lingunet import LingUNet
    from models.pipeline import Pipeline

    torch.manual_seed(4)
    models = load_models(None, random_init=True, sizes=TINY_SIZES)
    ot = Method.OURS_TEMPORAL
    head = models.heads[ot]
    head.lingunet = LingUNet(replace(head.lingunet.config, decoder_prior=True)).eval()
    head.lingunet.prior_mix.data = torch.tensor([1.0, 1.0, 4.0])  # answers near 0.5
    head.cfg = replace(head.cfg, instance_timing=50.0)
    ing = _ingest_tour(tiny_tour, models, [ot], EvalConfig(), _Timer())
    types = [q["type"] for q in ing.gt.questions]
    assert "spatial" in types and set(types) - {"spatial"}
    k = head.memory_model.config.num_classes
    w = [0.5] + [1.0 + 0.1 * c for c in range(1, k)]
    thresholds = (0.3, 0.5, 0.7)
    part = _fit_tour(ing, head, ot)
    fast = _fit_ious([part], head, w, thresholds, 3.0)
    set_class_weights(head, w)
    with torch.no_grad():
        plain = head.answer_many(ing.state, ing.texts)
        set_spatial_prior(head, 3.0)
        scaled = head.answer_many(ing.state, ing.texts)
        swept = _sweep_topdown(ing, models, [ot], EvalConfig(), _Timer(), thresholds)
    assert fast == pytest.approx([np.mean(swept[t][ot]) for t in thresholds], abs=1e-9)
    spatial = torch.tensor([t == "spatial" for t in types])
    assert torch.equal(plain[~spatial], scaled[~spatial])
    assert not torch.allclose(plain[spatial], scaled[spatial])
    set_spatial_prior(head, 1.0)
    fit = fit_spatial_prior([ing], models, ot, thresholds, priors=(1.0, 3.0), parts=[part])
    best = max(max(v.values()) for v in fit["iou_by_prior"].values())
    assert fit["spatial_prior"] in (1.0, 3.0) and fit["iou"] == pytest.approx(best, abs=1e-4)
    assert fit["threshold"] in thresholds and fit["iou"] >= fit["iou_before"]
    with pytest.raises(ValueError, match="spatial_prior"):
        Pipeline(head.encoder, head.memory_model, head.lingunet, head.question_encoder,
                 replace(head.cfg, spatial_prior=float("nan")))  # fmt: skip
    head.save_dir(tmp_path)
    write_spatial_prior(tmp_path, {"spatial_prior": 2.5})
    assert Pipeline.from_dir(tmp_path).cfg.spatial_prior == 2.5


@pytest.mark.slow
def test_calibrate_picks_an_egocentric_threshold_that_evaluate_then_uses(
    tiny_tour, tmp_path
) -> None:
    """test that calibrate scores egocentric answers at each threshold and picks the best,
    that write_thresholds stores it where load_models and the pipeline read it, and that
    evaluate then scores egocentric answers at it and top-down ones at their own threshold
    (an explicit --threshold, or --egocentric-threshold, overriding it)."""
    from lab._evalmodels import load_models
    from lab.calibrate import calibrate, write_thresholds
    from lab.ingest import EvalConfig
    from models.pipeline import Pipeline

    tiny_pipeline().save_dir(tmp_path)  # Ours+temporal only, no decoder prior
    r = calibrate([tiny_tour], tmp_path, thresholds=(0.0001, 0.5, 0.9999),
                  methods=("Ours+temporal",))  # fmt: skip
    ego = r["iou_egocentric"]["Ours+temporal"]
    assert set(ego) == {"0.0001", "0.5", "0.9999"} and r["questions_egocentric"] > 0
    assert all(0.0 <= v <= 1.0 for v in ego.values())
    assert ego["0.9999"] == 0.0 < ego["0.0001"]  # nothing answered, then every observed cell
    best = r["best_egocentric"]["Ours+temporal"]
    assert ego[f"{best:g}"] == max(ego.values())
    write_thresholds(tmp_path, {"Ours+temporal": 0.0001}, {"Ours+temporal": 0.9999})
    saved = json.loads((tmp_path / "thresholds.json").read_text())
    assert saved == {"Ours+temporal": 0.0001, "egocentric": {"Ours+temporal": 0.9999}}
    assert load_models(tmp_path).egocentric_thresholds == {Method.OURS_TEMPORAL: 0.9999}
    assert Pipeline.from_dir(tmp_path).cfg.egocentric_answer_threshold == 0.9999

    def scores(config: EvalConfig | None = None) -> dict:
        return evaluate([tiny_tour], tmp_path, methods=["Ours+temporal"],
                        config=config)["methods"]["Ours+temporal"]  # fmt: skip

    own, both_low = scores(), scores(EvalConfig(threshold=0.0001))
    assert own["topdown"] == both_low["topdown"]
    assert own["egocentric"]["iou"] == 0.0 < both_low["egocentric"]["iou"]
    assert scores(EvalConfig(egocentric_threshold=0.0001))["egocentric"] == both_low["egocentric"]
    from service.cli import main

    assert main(["eval", "--houses", "1", "--egocentric-threshold", "1.5"]) == 2  # a sentence


@pytest.mark.slow
def test_the_ceilings_match_the_ground_truth_and_egosemseg_fed_true_classes(tiny_tour) -> None:
    """test that `emqa ceilings` scores the ground-truth map's category cells as computed here,
    and that its latest-frame projection of the true pixel classes equals EgoSemSegMap fed
    one-hot true classes, at full and at half resolution."""
    import torch.nn.functional as F

    from lab.ceilings import summarise, tour_ceilings
    from lab.data import class_lut
    from models.baselines import EgoSemSegMap
    from storage.conventions import NUM_CLASSES, category_id

    got = tour_ceilings(tiny_tour, strides=(1, 2))
    gt = read_ground_truth(tiny_tour)
    obs = gt.observed_map.astype(bool)
    lut = class_lut(gt.instances)
    maps = {s: EgoSemSegMap(gt.geom) for s in (1, 2)}
    for f in read_frames(tiny_tour):
        labels = torch.from_numpy(lut[f.instances].astype(np.int64))
        depth = torch.from_numpy(f.depth_m)[None, None]
        c2w = torch.from_numpy(f.c2w)[None]
        for s, m in maps.items():
            onehot = F.one_hot(labels[::s, ::s], NUM_CLASSES).permute(2, 0, 1)[None].float()
            m.update(onehot, depth, f.intr, c2w)
    want: dict[str, dict[str, list[float]]] = {"gt-category": {}, "latest@1": {}, "latest@2": {}}
    for q in gt.questions:
        truth = np.isin(gt.instance_map, q["answer_instances"]) & obs
        pred = (gt.semantic_map == category_id(q["category"])) & obs
        want["gt-category"].setdefault(q["type"], []).append(mask_scores(pred, truth, obs).iou)
        for s, m in maps.items():
            p = m.answer(q["category"]).numpy() & obs
            want[f"latest@{s}"].setdefault(q["type"], []).append(mask_scores(p, truth, obs).iou)
    assert gt.questions and got["gt-category"] == want["gt-category"]
    assert got["projected-latest@1"] == want["latest@1"]
    assert got["projected-latest@2"] == want["latest@2"]
    summary = summarise([got])
    assert summary["gt-category"]["questions"] == len(gt.questions)
    assert all(0.0 <= r["iou"] <= 1.0 for r in summary.values())
