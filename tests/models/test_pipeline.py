from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import torch

from models.pipeline import Frames, OutputSpace, Pipeline, PipelineConfig
from storage.conventions import Intrinsics, MapGeometry
from tests.models._model_helpers import camera_pose, random_frames, tiny_pipeline


def _on(state, device: torch.device):
    """``state``'s tensors on ``device`` (a memory the tests build by hand on the CPU)."""
    from models.memory import SceneMemory
    from models.temporal import TemporalState

    t, ev = state.temporal, state.evidence
    return SceneMemory(state.geom, state.features.to(device), state.observed.to(device),
                       TemporalState(t.bits.to(device), t.shift, t.n_frames),
                       state.top_mm.to(device), None if ev is None else ev.to(device))  # fmt: skip


def test_answer_gives_probabilities_on_the_grown_map(device: torch.device) -> None:
    """test that answers are (rows, cols) probabilities on the CPU, zero on never-observed
    cells, from a memory on the pipeline's device."""
    pipe = tiny_pipeline().to(device)
    state = pipe.update_memory(pipe.new_state(), random_frames(3, seed=2))
    assert state.features.device.type == device.type
    probs = pipe.answer(state, "where did you first see the bed?")
    assert probs.shape == (state.geom.rows, state.geom.cols) and probs.device.type == "cpu"
    assert torch.isfinite(probs).all() and probs.min() >= 0 and probs.max() <= 1
    obs = state.observed_map().cpu()
    assert probs[~obs].eq(0).all() and probs[obs].gt(0).all()
    many = pipe.answer_many(state, ["where is my couch?", "where did you see the bed?"])
    assert many.shape == (2, *probs.shape)


def test_pipeline_without_temporal_and_empty_memory(device: torch.device) -> None:
    """test that "Ours" (no temporal channels) answers and an empty memory is refused."""
    pipe = tiny_pipeline(use_temporal=False).to(device)
    with pytest.raises(ValueError, match="empty"):
        pipe.answer(pipe.new_state(), "where is my couch?")
    state = pipe.update_memory(pipe.new_state(), random_frames(2, seed=1))
    assert pipe.answer(state, "where is my couch?").shape == state.observed_map().shape


def test_from_dir_reloads_the_same_pipeline(tmp_path, device: torch.device) -> None:
    """test that save_dir + from_dir give a pipeline with identical answers, its weights
    read onto the device asked for."""
    pipe = tiny_pipeline().to(device)
    pipe.save_dir(tmp_path)
    back = Pipeline.from_dir(tmp_path, device=device)
    assert back.device == device
    assert all(p.device.type == device.type for p in back.encoder.parameters())
    fr = random_frames(2, seed=3)
    a = pipe.update_memory(pipe.new_state(), fr)
    b = back.update_memory(back.new_state(), fr)
    assert torch.equal(a.features, b.features)
    q = "where did you last see the table?"
    assert torch.equal(pipe.answer(a, q), back.answer(b, q))


def test_egocentric_mask_looks_up_each_pixels_cell(device: torch.device) -> None:
    """test that a pixel is answer exactly when its back-projected cell is, invalid depth not."""
    geom = MapGeometry(-2.0, -2.0, 0.02, 200, 200)
    intr = Intrinsics.from_hfov(16, 12, 90.0)
    c2w = camera_pose((0.0, 0.0, 1.5), pitch=math.pi / 2)
    depth = torch.full((12, 16), 1.5)
    depth[0, 0] = 0.0
    topdown = torch.zeros(200, 200, dtype=torch.bool)
    topdown[100:] = True  # y >= 0
    mask = Pipeline.egocentric_mask(topdown, depth, intr, c2w, geom)
    # Camera x runs along world -y, so columns u < cx see y > 0.
    expect = torch.zeros(12, 16, dtype=torch.bool)
    expect[:, :8] = True
    expect[0, 0] = False
    assert torch.equal(mask, expect)
    probs = tiny_pipeline().to(device)
    state = probs.update_memory(probs.new_state(), random_frames(1, seed=0))
    ego = probs.answer(state, "where is my couch?", OutputSpace.EGOCENTRIC,
                       frame=(depth, intr, torch.tensor(c2w)))  # fmt: skip
    assert ego.shape == (12, 16) and ego[0, 0] == 0
    assert np.isfinite(ego.numpy()).all()


def test_fast_answers_match_the_reference_path_and_follow_updates(device: torch.device) -> None:
    """test that the fast path (bf16 where it is chosen, on CUDA `cuda_precision`; cached
    encoder, observed box only) answers as the fp32 whole-map reference does, and that its
    cache is not reused once the memory changed."""
    pipe = tiny_pipeline().to(device)
    fr = random_frames(4, seed=5)
    qs = ["where is my couch?", "where did you first see the bed?"]
    state = pipe.update_memory(pipe.new_state(), fr.slice(0, 2))

    def both() -> tuple[torch.Tensor, torch.Tensor]:
        fast = pipe.answer_many(state, qs)
        ref = pipe.set_fast(False).answer_many(state, qs)
        pipe.set_fast(True)
        return fast, ref

    fast, ref = both()
    assert fast.shape == ref.shape == (2, state.geom.rows, state.geom.cols)
    assert (fast - ref).abs().max() < 0.02 and fast.max() > 0
    assert torch.equal(pipe.answer_many(state, qs), fast)  # the cached encoding, same answers
    pipe.update_memory(state, fr.slice(2, 4))
    fast, ref = both()
    assert fast.shape == ref.shape == (2, state.geom.rows, state.geom.cols)
    assert (fast - ref).abs().max() < 0.02


def test_question_embeddings_are_kept_and_equal_the_encoders(monkeypatch) -> None:
    """test that kept question embeddings equal fresh ones, repeated texts included, and
    that the store stays bounded."""
    import models.pipeline as pipeline_module

    monkeypatch.setattr(pipeline_module, "QUESTION_CACHE_SIZE", 3)
    pipe = tiny_pipeline()
    texts = ["where is my couch?", "where did you see the bed?", "where is my couch?",
             "where did you last see the sink?", "where did you first see the plant?"]  # fmt: skip
    with torch.no_grad():
        fresh = pipe.question_encoder.encode_texts(texts)
        kept = pipe._question_embeddings(texts)
        again = pipe._question_embeddings(texts[:2])
    assert torch.allclose(kept, fresh, atol=1e-6) and torch.allclose(again, fresh[:2], atol=1e-6)
    assert len(pipe._q_cache) <= 3


@pytest.mark.parametrize(("last_row", "semantic", "prior", "timing", "context", "height"),
                         [(76, False, False, False, False, False),
                          (77, False, False, False, False, False),
                          (77, True, False, False, False, False),
                          (77, False, True, False, False, False),
                          (77, False, True, True, False, False),
                          (76, False, False, True, False, False),
                          (77, False, True, True, True, False),
                          (76, True, True, False, True, False),
                          (77, False, True, True, False, True),
                          (76, True, True, False, True, True)])  # fmt: skip
def test_the_fast_path_in_fp32_answers_exactly_as_the_whole_map(last_row: int, semantic: bool,
                                                                prior: bool, timing: bool,
                                                                context: bool, height: bool,
                                                                monkeypatch,
                                                                device) -> None:  # fmt: skip
    """test that, bf16 aside, decoding only the observed box changes no probability, whether
    the box's raw size is odd or even (the half-resolution logits must be upsampled by exactly 2
    on both paths; an odd box once moved the answers' edges), also with the decoded classes as
    input or as the answers' prior (decoded on the box, they must equal the whole map's), and
    with the instance timing (its instances found on the box as on the whole map), and with
    the memory decoder's context branch (its reach is the whole map: the box must still
    decode as the whole map does), and with its height input (the floor found on the whole
    map)."""
    from models.lingunet import LingUNet
    from models.memory import SceneMemory, SceneMemoryModel
    from models.temporal import TemporalState
    from storage.conventions import CATEGORIES

    monkeypatch.setattr(Pipeline, "_autocast", lambda self: torch.autocast("cpu", enabled=False))
    torch.manual_seed(3)
    pipe = tiny_pipeline(semantic_input=semantic)
    assert pipe.lingunet.config.in_channels == 8 + 20 + (13 if semantic else 0)
    pipe.lingunet = LingUNet(replace(pipe.lingunet.config, out_stride=2, global_context=True,
                                     decoder_prior=prior))  # fmt: skip
    for p in pipe.lingunet.parameters():
        p.data.normal_(0, 0.3)
    if context or height:
        cfg = replace(pipe.memory_model.config, batch_norm=False, height_input=height,
                      context_widths=(8, 8, 8) if context else ())  # fmt: skip
        pipe.memory_model = SceneMemoryModel(cfg).eval()
    for p in pipe.memory_model.decoder.parameters():  # a decoded map far from uniform
        p.data.normal_(0, 0.3)
    if context:  # the branch off zero, as trained
        for p in pipe.memory_model.context.parameters():
            p.data.normal_(0, 0.3)
    pipe.to(device)
    state = SceneMemory.create(pipe.memory_model.config.mem_dim, MapGeometry(0, 0, 0.02, 200, 200),
                               pipe.cfg.temporal_bins)  # fmt: skip
    obs = torch.zeros(200, 200, dtype=torch.bool)
    obs[40 : last_row + 1, 50:120] = True
    flat = obs.reshape(-1)
    state.features[flat] = torch.rand(int(flat.sum()), state.features.shape[1]) * 2 - 1
    state.observed[flat] = True
    if height:  # mostly floor at 0.3 m, the rest up to 2 m above it
        top = torch.full((int(flat.sum()),), 300, dtype=torch.int32)
        top[::3] = torch.randint(300, 2300, (len(top[::3]),), dtype=torch.int32)
        state.top_mm[flat] = top
    bits = torch.zeros(200 * 200, pipe.cfg.temporal_bins // 8, dtype=torch.uint8)
    bits[flat] = torch.randint(1, 255, (int(flat.sum()), bits.shape[1]), dtype=torch.uint8)
    state.temporal = TemporalState(bits, 2, 100)
    qs = ["where is my couch?", "where did you first see the bed?"]
    if timing:  # 10x10 blocks, each one feature and seen at its own time: instances
        blocks = torch.rand(20, 20, state.features.shape[1]) * 2 - 1
        feat = blocks.repeat_interleave(10, 0).repeat_interleave(10, 1)  # (200, 200, C)
        state.features[flat] = feat.reshape(200 * 200, -1)[flat]
        when = torch.arange(400).reshape(20, 20).repeat_interleave(10, 0)
        when = when.repeat_interleave(10, 1).reshape(-1) % 100  # (cells,) frame of its block
        bits.zero_()
        bits[torch.arange(len(bits)), when // 8] = (1 << (when % 8)).to(torch.uint8)
        bits[~flat] = 0
        state.temporal = TemporalState(bits, 0, 100)
    state = _on(state, device)
    if timing:
        decoded = pipe.class_probs(state)[0].argmax(0).cpu()[obs].unique().tolist()
        cats = [CATEGORIES[k - 1] for k in decoded if k > 0]
        assert len(cats) >= 2
        qs += [f"where did you {w} see the {c}?" for w in ("first", "last") for c in cats]
        untimed = pipe.answer_many(state, qs)
        pipe.cfg = replace(pipe.cfg, instance_timing=50.0)
    fast = pipe.answer_many(state, qs)
    ref = pipe.set_fast(False).answer_many(state, qs)
    assert torch.allclose(fast, ref, atol=1e-5), (fast - ref).abs().max()
    if timing:
        assert torch.equal(fast[0], untimed[0])  # a spatial question: no timing
        assert not torch.allclose(fast[2:], untimed[2:])


def test_both_paths_weigh_the_instances_by_the_same_answers(monkeypatch, device) -> None:
    """test that with ``instance_min_mass`` the fast path (observed box, cached encoding) and
    the reference path (whole map) give the timing the same untimed answers: on a memory of
    stripes, each decoded category has several instances seen at different times, the filter
    changes the answers, and both paths change them alike."""
    from models.lingunet import LingUNet
    from models.memory import SceneMemory
    from models.temporal import TemporalState
    from storage.conventions import CATEGORIES

    monkeypatch.setattr(Pipeline, "_autocast", lambda self: torch.autocast("cpu", enabled=False))
    torch.manual_seed(0)
    pipe = tiny_pipeline()
    pipe.lingunet = LingUNet(replace(pipe.lingunet.config, out_stride=2, global_context=True,
                                     decoder_prior=True))  # fmt: skip
    for p in [*pipe.lingunet.parameters(), *pipe.memory_model.decoder.parameters()]:
        p.data.normal_(0, 0.3)
    pipe.to(device)
    pipe.cfg = replace(pipe.cfg, instance_timing=50.0)
    state = SceneMemory.create(pipe.memory_model.config.mem_dim, MapGeometry(0, 0, 0.02, 200, 200),
                               pipe.cfg.temporal_bins)  # fmt: skip
    obs = torch.zeros(200, 200, dtype=torch.bool)
    obs[20:180, 20:180] = True
    flat = obs.reshape(-1)
    stripe = torch.arange(200) // 16  # 16-row stripes of two alternating features
    feats = (torch.rand(2, state.features.shape[1]) * 2 - 1)[stripe % 2]  # (200, C) by row
    state.features[flat] = feats[:, None, :].expand(200, 200, -1).reshape(200 * 200, -1)[flat]
    state.observed[flat] = True
    when = (stripe * 7)[:, None].expand(200, 200).reshape(-1)  # each stripe seen at its frame
    bits = torch.zeros(200 * 200, pipe.cfg.temporal_bins // 8, dtype=torch.uint8)
    bits[torch.arange(len(bits)), when // 8] = (1 << (when % 8)).to(torch.uint8)
    bits[~flat] = 0
    state = _on(replace(state, temporal=TemporalState(bits, 0, 100)), device)
    decoded = pipe.class_probs(state)[0].argmax(0).cpu()[obs].unique().tolist()
    qs = [f"where did you {w} see the {CATEGORIES[k - 1]}?"
          for w in ("first", "last") for k in decoded if k > 0]  # fmt: skip
    assert qs
    plain = pipe.answer_many(state, qs)
    pipe.cfg = replace(pipe.cfg, instance_min_mass=1.0)  # only the largest mass competes
    fast = pipe.answer_many(state, qs)
    ref = pipe.set_fast(False).answer_many(state, qs)
    assert not torch.allclose(fast, plain, atol=1e-3)
    assert torch.allclose(fast, ref, atol=1e-5), (fast - ref).abs().max()


def test_the_timing_weighs_instances_by_the_answers_it_is_given() -> None:
    """test that `Pipeline.timing_logits` passes over a table the answers doubt for a "last"
    question when ``instance_min_mass`` is set (the earlier, well-answered table keeps its
    logit and the doubted one is not chosen), and chooses by time alone without it."""
    from models.temporal import TemporalState
    from storage.conventions import category_id

    pipe = tiny_pipeline()
    pipe.cfg = replace(pipe.cfg, instance_timing=100.0)
    geom = MapGeometry(0.0, 0.0, 0.02, 60, 60)
    state = pipe.new_state()
    state.geom = geom
    bits = torch.zeros(60, 60, pipe.cfg.temporal_bins // 8, dtype=torch.uint8)
    bits[5:25, 5:25, 0] = 1  # table A (400 cells): frame 0
    bits[35:55, 35:55, 5] = 1  # table B: frame 40 (bin 40 = byte 5, bit 0), the last one seen
    state.temporal = TemporalState(bits.reshape(3600, -1), 0, 100)
    labels = torch.zeros(60, 60, dtype=torch.int64)
    labels[5:25, 5:25] = labels[35:55, 35:55] = category_id("table")
    probs = torch.zeros(1, 60, 60)
    probs[0, 5:25, 5:25] = 0.8
    probs[0, 35:55, 35:55] = 0.02  # B's mass: 8, a fortieth of A's
    q = ["where did you last see the table?"]
    plain = pipe.timing_logits(state, q, labels, probs=probs)[0]
    assert (plain[35:55, 35:55] == 0).all() and (plain[5:25, 5:25] == -40.0).all()
    pipe.cfg = replace(pipe.cfg, instance_min_mass=0.1)
    weighed = pipe.timing_logits(state, q, labels, probs=probs)[0]
    assert (weighed == 0).all()  # A chosen; B, seen later and not a candidate, left as it is
    probs[0, 35:55, 35:55] = 0.5
    assert torch.equal(pipe.timing_logits(state, q, labels, probs=probs)[0], plain)


def test_a_pipeline_whose_encoder_reads_heights_ingests_and_answers(tmp_path, device) -> None:
    """test that a pipeline with the encoder's height input builds the same memory from a
    tour in one call and frame by frame, comes back from its folder with the input, answers,
    and that its encode refuses frames without intrinsics and poses."""
    import dataclasses

    from tests.models._model_helpers import TINY_ENCODER, TINY_MEMORY

    pipe = Pipeline.random_init(dataclasses.replace(TINY_ENCODER, height_input=True),
                                TINY_MEMORY, lingunet_width=8, device=device)  # fmt: skip
    pipe.encoder.eval()
    fr = random_frames(4, seed=5)
    whole = pipe.update_memory(pipe.new_state(), fr)
    one = pipe.new_state()
    for i in range(len(fr)):
        pipe.update_memory(one, fr.slice(i, i + 1))
    assert whole.geom == one.geom
    torch.testing.assert_close(whole.features, one.features)
    pipe.save_dir(tmp_path)
    back = Pipeline.from_dir(tmp_path, device=device)
    assert back.encoder.config.height_input
    q = "where did you last see the table?"
    again = back.update_memory(back.new_state(), fr)
    assert torch.equal(pipe.answer(whole, q), back.answer(again, q))
    with pytest.raises(ValueError, match="intr and c2w"):
        pipe.encode(fr.rgb, fr.depth_m)
    fr = pipe.prepare_frames(fr)
    feats = pipe.encode(fr.rgb, fr.depth_m, fr.intr, fr.c2w)
    lifted = fr.c2w.clone()
    lifted[:, 2, 3] += 1.0  # the camera higher: the same heights above it, the same features
    assert torch.equal(feats, pipe.encode(fr.rgb, fr.depth_m, fr.intr, lifted))


def test_bf16_counts_as_native_only_where_the_cpu_flags_say_so(tmp_path, monkeypatch) -> None:
    """test that the fast path's bf16 check reads the CPU's flags (an AVX-512 Xeon without
    BF16, where oneDNN emulates bf16 and says it is supported, gets fp32; AVX512-BF16 or AMX
    gets bf16), that a missing cpuinfo leaves it to oneDNN, and that EMQA_BF16 overrides it."""
    from models import pipeline

    real = pipeline._cpu_flags

    def check(text: str | None) -> bool:
        path = tmp_path / "cpuinfo"
        if text is None:
            path.unlink(missing_ok=True)
        else:
            path.write_text(text)
        monkeypatch.setattr(pipeline, "_cpu_flags", lambda: real(str(path)))
        pipeline.native_bf16.cache_clear()
        try:
            return pipeline.native_bf16()
        finally:
            pipeline.native_bf16.cache_clear()

    monkeypatch.delenv("EMQA_BF16", raising=False)
    xeon = "processor\t: 0\nflags\t\t: fpu sse2 avx2 avx512f avx512bw avx512vl\n\nprocessor\t: 1\n"
    assert check(xeon) is False
    assert check(xeon.replace("avx512vl", "avx512vl avx512_bf16")) is True
    assert check(xeon.replace("avx512vl", "amx_tile amx_bf16")) is True
    assert real(str(tmp_path / "nowhere")) is None
    onednn = bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    assert check(None) is onednn
    monkeypatch.setenv("EMQA_BF16", "1")
    assert check(xeon) is True
    monkeypatch.setenv("EMQA_BF16", "0")
    assert check(xeon.replace("avx512vl", "amx_bf16")) is False


@pytest.mark.parametrize("fast", [False, True])
def test_encoder_flip_is_the_mean_of_a_frame_and_its_mirror(fast: bool, device) -> None:
    """test that with ``encoder_flip`` the encoder's logits and features are the mean of the
    frame's and its mirror's (mirrored back), so that a mirrored frame gives mirrored outputs."""
    pipe = tiny_pipeline().to(device).set_fast(fast)
    flipped = Pipeline(pipe.encoder, pipe.memory_model, pipe.lingunet, pipe.question_encoder,
                       replace(pipe.cfg, encoder_flip=True), device=device)  # fmt: skip
    flipped.set_fast(fast)
    fr = pipe.prepare_frames(random_frames(2, seed=4))
    mirror = Frames(fr.rgb.flip(-1), fr.depth_m.flip(-1), fr.c2w, fr.intr)
    plain = pipe.encode_for_memory(fr)
    plain_m = pipe.encode_for_memory(mirror)
    logits, feats = flipped.encode_for_memory(fr)
    tol = {"atol": 1e-5, "rtol": 1e-4}
    assert torch.allclose(logits, (plain[0] + plain_m[0].flip(-1)) / 2, **tol)
    assert torch.allclose(feats, (plain[1] + plain_m[1].flip(-1)) / 2, **tol)
    logits_m, feats_m = flipped.encode_for_memory(mirror)
    assert torch.allclose(logits_m, logits.flip(-1), **tol)
    assert torch.allclose(feats_m, feats.flip(-1), **tol)
    assert not torch.allclose(feats, plain[1], **tol)  # the mirror changed something


@pytest.mark.parametrize("weight", [0.5, 1.0])
def test_answers_read_the_blend_of_the_decoded_map_and_the_class_evidence(
    weight: float, monkeypatch, device: torch.device
) -> None:
    """test that with ``evidence_weight`` the map the answers read is the blend of the
    decoder's probabilities and the memory's normalised class evidence, that the prior and the
    timing's instances follow it on both paths alike (fp32: the same probabilities), that the
    answers differ from the decoder's alone, and that a memory made without evidence answers
    from the decoder's map."""
    from models.lingunet import LingUNet

    monkeypatch.setattr(Pipeline, "_autocast", lambda self: torch.autocast("cpu", enabled=False))
    torch.manual_seed(4)
    pipe = tiny_pipeline()
    pipe.lingunet = LingUNet(replace(pipe.lingunet.config, out_stride=2, decoder_prior=True))
    pipe.lingunet.prior_mix.data = torch.tensor([1.0, 1.0, 8.0])  # answers about 0.5, not 0
    for p in pipe.memory_model.decoder.parameters():
        p.data.normal_(0, 0.3)
    pipe.to(device)
    pipe.cfg = replace(pipe.cfg, height_gate_m=0.05, instance_timing=50.0, evidence_weight=weight)
    fr = random_frames(4, seed=5)
    state = pipe.update_memory(pipe.new_state(), fr)
    dec, ev = pipe.class_probs(state), state.evidence_probs()
    assert torch.allclose(pipe.answer_map(state), (1 - weight) * dec + weight * ev)
    obs = state.observed_map()
    assert torch.allclose(ev[0].sum(0)[obs], torch.ones(int(obs.sum()), device=obs.device))
    qs = ["where is my couch?", "where did you first see the bed?",
          "where did you last see the table?"]  # fmt: skip
    fast = pipe.answer_many(state, qs)
    ref = pipe.set_fast(False).answer_many(state, qs)
    assert torch.allclose(fast, ref, atol=1e-5), (fast - ref).abs().max()
    assert 0.05 < float(ref[0][state.observed_map().cpu()].mean()) < 0.95
    decoder_only = replace(pipe.cfg, evidence_weight=0.0)
    pipe.cfg, blended_cfg = decoder_only, pipe.cfg
    plain = pipe.answer_many(state, qs)
    assert not torch.allclose(plain, ref, atol=1e-3)
    pipe.cfg = blended_cfg
    old = pipe.set_fast(True).update_memory(_without_evidence(pipe), fr)
    assert old.evidence is None
    assert torch.equal(pipe.answer_map(old), pipe.class_probs(old).float())


def test_class_weights_reweigh_the_map_the_answers_read(monkeypatch, device) -> None:
    """test that ``class_weights`` multiply each cell's class probabilities and renormalise
    them (unobserved cells stay 0; equal weights change nothing), that both paths answer alike
    from the reweighed map and differently from the plain one, that the fast path's cache does
    not serve answers made with other weights, and that weights of the wrong length or not
    positive are refused with a message."""
    from models.lingunet import LingUNet
    from models.pipeline import reweigh_classes

    monkeypatch.setattr(Pipeline, "_autocast", lambda self: torch.autocast("cpu", enabled=False))
    torch.manual_seed(4)
    pipe = tiny_pipeline()
    pipe.lingunet = LingUNet(replace(pipe.lingunet.config, out_stride=2, decoder_prior=True))
    pipe.lingunet.prior_mix.data = torch.tensor([1.0, 1.0, 8.0])
    for p in pipe.memory_model.decoder.parameters():
        p.data.normal_(0, 0.3)
    pipe.to(device)
    pipe.cfg = replace(pipe.cfg, height_gate_m=0.05, instance_timing=50.0, evidence_weight=0.5)
    state = pipe.update_memory(pipe.new_state(), random_frames(4, seed=5))
    k = pipe.memory_model.config.num_classes
    plain_map = pipe.answer_map(state)
    w = tuple(0.25 if c == 0 else 1.0 + c for c in range(k))
    want = plain_map * torch.tensor(w, device=plain_map.device)[:, None, None]
    want = want / want.sum(1, keepdim=True).clamp_min(1e-30)
    assert torch.allclose(reweigh_classes(plain_map, w), want)
    assert torch.allclose(reweigh_classes(plain_map, (3.0,) * k), plain_map, atol=1e-6)
    qs = ["where is my couch?", "where did you first see the bed?",
          "where did you last see the table?"]  # fmt: skip
    plain = pipe.answer_many(state, qs)  # the fast path, its cache filled without weights
    pipe.cfg = replace(pipe.cfg, class_weights=w)
    got = pipe.answer_map(state)
    assert torch.allclose(got, want)
    obs = state.observed_map()
    assert torch.equal(got[0].sum(0)[~obs], torch.zeros(int((~obs).sum()), device=obs.device))
    fast = pipe.answer_many(state, qs)
    ref = pipe.set_fast(False).answer_many(state, qs)
    assert torch.allclose(fast, ref, atol=1e-5), (fast - ref).abs().max()
    assert not torch.allclose(fast, plain, atol=1e-3)
    for bad in ((1.0,) * (k - 1), (0.0,) + (1.0,) * (k - 1)):
        with pytest.raises(ValueError, match="class_weights"):
            Pipeline(pipe.encoder, pipe.memory_model, pipe.lingunet, pipe.question_encoder,
                     replace(pipe.cfg, class_weights=bad))  # fmt: skip
        with pytest.raises(ValueError, match="class_weights"):
            reweigh_classes(plain_map, bad)


def _without_evidence(pipe: Pipeline):
    """An empty memory as a pipeline without class evidence makes it (an older memory)."""
    from models.memory import SceneMemory

    return SceneMemory.create(pipe.memory_model.config.mem_dim, None, pipe.cfg.temporal_bins,
                              pipe.device)  # fmt: skip


def test_a_pipeline_runs_where_it_is_told_and_refuses_a_memory_elsewhere() -> None:
    """test that a pipeline built with ``device="cpu"`` keeps its modules and new memories
    there, and that a memory on another device is refused with the device to load it on."""
    from models.memory import SceneMemory

    pipe = Pipeline.random_init(*_tiny_parts(), device="cpu")
    assert pipe.device == torch.device("cpu")
    assert all(p.device.type == "cpu" for p in pipe.lingunet.parameters())
    assert pipe.new_state().features.device.type == "cpu"
    elsewhere = SceneMemory.create(pipe.memory_model.config.mem_dim, None,
                                   pipe.cfg.temporal_bins, "meta")  # fmt: skip
    with pytest.raises(ValueError, match="the memory is on meta, the pipeline on cpu: move it"):
        pipe.update_memory(elsewhere, random_frames(1))


def test_a_saved_memory_reloads_on_either_device_with_the_same_answers(
    tmp_path, device: torch.device
) -> None:
    """test that a memory made on the pipeline's device, saved (from CPU copies) and loaded on
    the CPU and on that device, holds the same tensors and gives the same answers, read where
    it is (a CPU memory answered by a pipeline on the device: the service's published copy),
    and that `memory_on` copies it there and back unchanged."""
    from models.memory import SceneMemory

    pipe = tiny_pipeline().to(device)
    state = pipe.update_memory(pipe.new_state(), random_frames(4, seed=7))
    path = tmp_path / "memory.safetensors"
    state.save(path, quant=pipe.cfg.memory_quant)
    qs = ["where is my couch?", "where did you last see the bed?"]
    want = pipe.answer_many(state, qs)
    for where in {torch.device("cpu"), device}:
        back = SceneMemory.load(path, where)
        assert back.features.device.type == where.type and back.geom == state.geom
        assert torch.equal(back.features.cpu(), state.features.cpu())
        assert torch.equal(back.temporal.bits.cpu(), state.temporal.bits.cpu())
        assert torch.allclose(pipe.answer_many(back, qs), want, atol=1e-6)
        there = pipe.memory_on(back)
        assert there.features.device.type == device.type
        assert torch.equal(pipe.answer_many(there, qs), want)
        home = pipe.memory_on(there, "cpu", copy=True)
        assert home is not there and torch.equal(home.features, back.features.cpu())
        assert torch.equal(home.top_mm, back.top_mm.cpu())
    cpu = Pipeline.random_init(*_tiny_parts(), device="cpu")
    cpu.encoder.load_state_dict(pipe.encoder.state_dict())  # the same weights on the CPU
    cpu.memory_model.load_state_dict(pipe.memory_model.state_dict())
    cpu.lingunet.load_state_dict(pipe.lingunet.state_dict())
    cpu.question_encoder.load_state_dict(pipe.question_encoder.state_dict())
    got = cpu.answer_many(SceneMemory.load(path, "cpu"), qs)  # made on the device, read here
    assert (got - want).abs().max() < 0.02


def test_frames_wider_than_the_working_width_are_read_at_it() -> None:
    """test that `Frames.resized` keeps each kept depth pixel's own ray (its back-projected
    point is the source pixel's), that a pipeline with ``working_width`` reads larger frames
    as that resize, builds from them the same memory as from the resized frames, and leaves
    frames no wider than it as they are."""
    from models.projection import frame_points

    fr = random_frames(3, seed=6, h=48, w=64)
    small = fr.resized(32, 24)
    assert small.rgb.shape[-2:] == (24, 32) and (small.intr.width, small.intr.height) == (32, 24)
    assert torch.allclose(small.rgb[:, :, 0, 0], fr.rgb[:, :, :2, :2].mean((-1, -2)))
    pts = frame_points(fr.depth_m, fr.intr, fr.c2w).reshape(3, 48, 64, 3)
    kept = frame_points(small.depth_m, small.intr, small.c2w).reshape(3, 24, 32, 3)
    assert torch.equal(small.depth_m, fr.depth_m[..., ::2, ::2])
    valid = small.depth_m[:, 0] > 0
    assert torch.allclose(kept[valid], pts[:, ::2, ::2][valid], atol=1e-9)
    with pytest.raises(ValueError, match="not made larger"):
        small.resized(64, 48)
    cfg = PipelineConfig(working_width=32)
    assert cfg.working_size(64, 48) == (32, 24) and cfg.working_size(32, 24) == (32, 24)
    assert cfg.working_size(1280, 720) == (32, 18)
    assert PipelineConfig(working_width=None).working_size(64, 48) == (64, 48)
    pipe = Pipeline.random_init(*_tiny_parts(), cfg=cfg)
    assert pipe.prepare_frames(fr).rgb.shape[-2:] == (24, 32)
    assert pipe.prepare_frames(small) is small
    a = pipe.update_memory(pipe.new_state(), fr)
    b = pipe.update_memory(pipe.new_state(), small)
    assert a.geom == b.geom and torch.equal(a.features, b.features)
    native = Pipeline(pipe.encoder, pipe.memory_model, pipe.lingunet, pipe.question_encoder,
                      replace(cfg, working_width=None))  # fmt: skip
    assert native.prepare_frames(fr).rgb.shape[-2:] == (48, 64)
    with pytest.raises(ValueError, match="working_width"):
        Pipeline(pipe.encoder, pipe.memory_model, pipe.lingunet, pipe.question_encoder,
                 replace(cfg, working_width=0))  # fmt: skip


def _tiny_parts() -> tuple:
    """`Pipeline.random_init`'s first three arguments for the tiny test models."""
    from tests.models._model_helpers import TINY_ENCODER, TINY_MEMORY

    return TINY_ENCODER, TINY_MEMORY, 8
