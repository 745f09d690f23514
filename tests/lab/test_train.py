"""The training recipe: its pieces, and the whole of it on tiny generated tours."""

import numpy as np
import pytest
import torch

from lab.train_encoder import _class_weights


def test_class_weights_keep_void_at_one_and_bound_rare_classes():
    """test that void weighs 1, rarer classes weigh more, and no weight exceeds the bound."""
    labels = np.zeros(10000, np.uint8)
    labels[:100] = 3  # 1% cushion
    labels[100:110] = 7  # 0.1% table
    w = _class_weights(labels, 13, max_weight=4.0).numpy()
    assert w.shape == (13,)
    assert w[0] == 1.0
    assert 1.0 < w[3] < w[7] <= 4.0
    assert w[5] == 4.0  # absent classes get the bound


def _tiny_data(tmp_path, train_frames: int, val_frames: int) -> None:
    """tmp_path/data with one tiny train tour and one tiny val tour (160x120, 3 rooms)."""
    from sim.house import HouseConfig
    from sim.world import WorldConfig, write_tour

    small = WorldConfig(width=160, height=120, house=HouseConfig(max_rooms=3, max_area_m2=50.0))
    (tmp_path / "data" / "train").mkdir(parents=True)
    (tmp_path / "data" / "val").mkdir()
    write_tour(3, tmp_path / "data/train/t.mcap", "train", small, max_frames=train_frames)
    write_tour(501, tmp_path / "data/val/v.mcap", "val", small, max_frames=val_frames)


def test_recolouring_changes_only_the_chosen_categories_pixels_within_range() -> None:
    """test that the encoder's colour augmentation leaves (at probability 0) every pixel
    alone, gives (at probability 1) each class's pixels, void's too, a new colour in [0, 1],
    the same transform for all of one class's pixels in a frame and another for another
    class, and that the CLI refuses a probability outside [0, 1]."""
    from lab.train_encoder import recolour_categories
    from service.cli import main

    torch.manual_seed(0)
    rgb = torch.rand(2, 3, 12, 16) * 0.8 + 0.1
    labels = torch.zeros(2, 12, 16, dtype=torch.long)
    labels[:, 2:6, 3:9] = 3
    labels[1, 7:, 10:] = 7
    assert torch.equal(recolour_categories(rgb, labels, np.random.default_rng(1), 0.0), rgb)
    out = recolour_categories(rgb, labels, np.random.default_rng(1), 1.0)
    assert out.min() >= 0 and out.max() <= 1
    for b, c in ((0, 0), (0, 3), (1, 0), (1, 3), (1, 7)):
        sel = labels[b] == c
        assert not torch.allclose(out[b][:, sel], rgb[b][:, sel], atol=1e-3)
    # one colour at two pixels of a class: recoloured alike; at a pixel of another class: not
    rgb2 = rgb.clone()
    rgb2[0, :, 2, 3] = rgb2[0, :, 5, 8]
    rgb2[0, :, 0, 0] = rgb2[0, :, 5, 8]  # void
    out2 = recolour_categories(rgb2, labels, np.random.default_rng(1), 1.0)
    assert torch.allclose(out2[0, :, 2, 3], out2[0, :, 5, 8])
    assert not torch.allclose(out2[0, :, 0, 0], out2[0, :, 5, 8], atol=1e-3)
    assert main(["train", "--data", "nowhere", "--encoder-recolour", "1.5"]) == 2


@pytest.mark.slow
def test_the_whole_recipe_runs_resumes_and_loads(tmp_path) -> None:
    """test that `emqa train` runs every stage on tiny generated tours, writes a weights folder
    the pipeline and the evaluator load (with calibrated thresholds), and skips finished
    stages when run again."""
    from lab._evalmodels import load_models
    from lab.train import STAGES, train
    from models.pipeline import Pipeline

    _tiny_data(tmp_path, 60, 40)
    out = tmp_path / "w"
    said: list[str] = []
    minutes = dict.fromkeys(STAGES, 0.01)
    record = train(tmp_path / "data", out, list(STAGES), minutes, said.append)
    assert set(record) == set(STAGES)
    assert record["qa"]["val"]["ours+temporal"]["threshold"] in (0.2, 0.3, 0.4, 0.5, 0.6, 0.7)
    pipe = Pipeline.from_dir(out)
    assert pipe.cfg.answer_threshold == record["qa"]["val"]["ours+temporal"]["threshold"]
    # the answer-time settings the shipped weights use, not the config's defaults
    assert pipe.cfg.height_gate_m == 0.05 and pipe.cfg.instance_min_mass == 0.1
    assert pipe.cfg.encoder_flip and pipe.cfg.evidence_weight == 0.35
    assert pipe.lingunet.config.out_stride == 2 and pipe.encoder.config.input_scale == 0.5
    models = load_models(out)
    assert not models.skipped and set(models.thresholds) == {"Ours+temporal", "Ours", "LangOnly"}
    said.clear()
    train(tmp_path / "data", out, list(STAGES), minutes, said.append)
    assert all("skipped" in line for line in said) and len(said) == len(STAGES)
    # the qa stage's second phase: longer windows on bigger crops (here 40 steps, 120 cells)
    from lab.train_qa import train_qa

    (out / ".train" / "qa.pt").unlink()
    qa = train_qa(tmp_path / "data", out, 0.01, said.append, long_from_minutes=0.0,
                  long_windows=((40, 120),), long_per_house=1, long_share=1.0)  # fmt: skip
    assert qa["long_windows"] == 1 and qa["long_steps"] >= 1
    assert Pipeline.from_dir(out).lingunet.config.out_stride == 2
    # the memory stage's decoder phase, resumed from the joint phase: the GRU stays as it was
    from lab.train_memory import train_memory
    from models.memory import SceneMemoryModel

    before = SceneMemoryModel.from_checkpoint(out / "memory.safetensors")
    assert before.context is None and pipe.memory_model.context is None  # an optional stage
    done_min = torch.load(out / ".train" / "memory.pt", weights_only=True)["elapsed_s"] / 60
    mem = train_memory(tmp_path / "data", out, done_min + 0.1, said.append,
                       decoder_from_minutes=0.0)  # fmt: skip
    after = SceneMemoryModel.from_checkpoint(out / "memory.safetensors")
    assert mem["decoder_steps"] >= 1 and "long_windows" in mem["val"]
    _assert_only_the_decoder_moved(before, after)
    # the optional context stage on it: the GRU unchanged, the branch added and trained, and
    # the pipeline loads it
    record = train(tmp_path / "data", out, ["context"], {"context": 0.01}, said.append)
    grown = SceneMemoryModel.from_checkpoint(out / "memory.safetensors")
    assert record["context"]["steps"] >= 1 and "long_windows" in record["context"]["val"]
    assert grown.context is not None and Pipeline.from_dir(out).memory_model.context is not None
    _assert_only_the_decoder_moved(after, grown)
    assert any(p.abs().sum() > 0 for p in grown.context.up[0].parameters())
    # the optional height stage on top: one more input channel, trained, the GRU unchanged
    record = train(tmp_path / "data", out, ["height"], {"height": 0.01}, said.append)
    tall = SceneMemoryModel.from_checkpoint(out / "memory.safetensors")
    assert record["height"]["steps"] >= 1 and record["height"]["config"] == {"height_input": True}
    assert tall.config.height_input and tall.context is not None
    assert Pipeline.from_dir(out).memory_model.in_channels == tall.config.mem_dim + 1
    _assert_only_the_decoder_moved(grown, tall)
    assert tall.decoder[0].weight[:, -1].abs().sum() > 0
    # retraining the memory stage replaces the decoder: the grown stages are then to run again
    record = train(tmp_path / "data", out, ["memory"], {"memory": 0.01}, said.append, restart=True)
    assert "context" not in record and "height" not in record
    assert SceneMemoryModel.from_checkpoint(out / "memory.safetensors").context is None


@pytest.mark.slow
def test_the_encoder_stage_with_the_height_input(tmp_path) -> None:
    """test that `emqa train --stage encoder --encoder-height` writes an encoder with the
    height input, and that the later stages' features of a short tour come from it (depth
    and heights in, the plain depth out for the projection)."""
    from lab.data import load_house
    from lab.train import train
    from lab.train_memory import _short_tours, _window_inputs
    from models.encoder import RGBDEncoder
    from service.cli import main

    _tiny_data(tmp_path, 30, 20)
    out = tmp_path / "w"
    record = train(tmp_path / "data", out, ["encoder"], {"encoder": 0.01}, [].append,
                   encoder_height=True)  # fmt: skip
    assert record["encoder"]["height_input"] is True and "miou" in record["encoder"]["val"]
    enc = RGBDEncoder.from_checkpoint(out / "encoder.safetensors").eval()
    assert enc.config.height_input and enc.depth_stem[0].in_channels == 2
    house = load_house(tmp_path / "data/train/t.mcap", observed=False)
    depth = house.tensors([0, 5], height=True)[1]
    assert depth.shape == (2, 2, 120, 160) and torch.equal(depth[:, :1], house.tensors([0, 5])[1])
    t = _short_tours(house, np.random.default_rng(0), 1, length=4, size=60)[0]
    feats, d1 = _window_inputs(house, t, enc)[:2]
    assert feats.shape[:2] == (4, enc.config.feat_dim) and d1.shape == (4, 1, 120, 160)
    assert main(["train", "--data", str(tmp_path / "data"), "--out", str(out), "--stage",
                 "encoder", "--encoder-height"]) == 0  # fmt: skip
    # a fine-tune starts from the encoder it is given, and refuses one read otherwise
    init = out / "encoder.safetensors"
    record = train(tmp_path / "data", tmp_path / "ft", ["encoder"], {"encoder": 0.01}, [].append,
                   encoder_height=True, encoder_init=init, encoder_lr=1e-7)  # fmt: skip
    assert record["encoder"]["init"] == str(init) and record["encoder"]["lr"] == 1e-7
    assert record["encoder"]["steps"] >= 1
    tuned = RGBDEncoder.from_checkpoint(tmp_path / "ft/encoder.safetensors").state_dict()
    for k, v in enc.state_dict().items():
        if v.is_floating_point() and "running" not in k:
            assert torch.allclose(tuned[k], v, atol=1e-4), k
    with pytest.raises(ValueError, match="height_input"):
        train(tmp_path / "data", tmp_path / "ft2", ["encoder"], {"encoder": 0.01}, [].append,
              encoder_init=init)  # fmt: skip
    assert main(["train", "--data", "nowhere", "--encoder-init", str(tmp_path / "none")]) == 2
    assert main(["train", "--data", "nowhere", "--encoder-lr", "0"]) == 2


@pytest.mark.slow
def test_the_features_projected_finer_from_the_memory_stage_on(tmp_path) -> None:
    """test that `emqa train --feat-upsample 4` writes the factor into the trained encoder's
    config (its tensors unchanged) and the record, that the memory stage then builds its
    memories from the finer projection (more cells of a window observed than at 2), and
    that the CLI refuses a factor the projection does not take."""
    from lab.data import load_house
    from lab.train import train
    from lab.train_memory import _build_memory, _short_tours, _window_inputs
    from models.encoder import RGBDEncoder
    from models.memory import SceneMemoryModel
    from models.pipeline import PipelineConfig
    from service.cli import main

    _tiny_data(tmp_path, 30, 20)
    out, said = tmp_path / "w", []
    record = train(tmp_path / "data", out, ["encoder"], {"encoder": 0.01}, said.append)
    assert RGBDEncoder.from_checkpoint(out / "encoder.safetensors").config.feat_upsample == 2
    before = RGBDEncoder.from_checkpoint(out / "encoder.safetensors").state_dict()
    record = train(tmp_path / "data", out, ["memory"], {"memory": 0.01}, said.append,
                   feat_upsample=4)  # fmt: skip
    enc = RGBDEncoder.from_checkpoint(out / "encoder.safetensors")
    assert enc.config.feat_upsample == 4 and record["encoder"]["feat_upsample"] == 4
    assert record["memory"]["feat_upsample"] == 4 and any("4x" in line for line in said)
    assert all(torch.equal(v, before[k]) for k, v in enc.state_dict().items())
    house = load_house(tmp_path / "data/train/t.mcap", observed=False)
    t = _short_tours(house, np.random.default_rng(0), 1, length=4, size=60)[0]
    feats, depth, c2w, _ = _window_inputs(house, t, enc.eval())
    assert feats.shape[-2:] == (30, 40) and depth.shape[-2:] == (120, 160)
    model, pcfg = SceneMemoryModel.from_checkpoint(out / "memory.safetensors"), PipelineConfig()
    with torch.no_grad():
        seen = [_build_memory(model, feats, depth, c2w, house, t, pcfg, up)[0].observed.sum()
                for up in (2, 4)]  # fmt: skip
    assert seen[1] > seen[0] > 0
    with pytest.raises(SystemExit):
        main(["train", "--data", str(tmp_path / "data"), "--out", str(out), "--stage", "memory",
              "--feat-upsample", "3"])  # fmt: skip


def _assert_only_the_decoder_moved(before, after) -> None:
    """The GRU's parameters equal, every decoder parameter the two share changed."""
    b, a = dict(before.named_parameters()), dict(after.named_parameters())
    shared = b.keys() & a.keys()
    same = {n for n in shared if torch.equal(b[n], a[n])}
    assert same == {n for n in shared if n.startswith("gru.")}


def test_a_resumed_stage_keeps_new_parameters_at_their_initial_values(tmp_path) -> None:
    """test that a stage saved before a module gained a (zero-initialised) branch resumes into
    it: the old weights load, the new ones keep their values, the optimiser starts afresh,
    and a state with parameters the module lacks is refused."""
    from dataclasses import replace

    import pytest

    from lab._stage import _Stage
    from models.lingunet import LingUNet, LingUNetConfig

    cfg = LingUNetConfig(in_channels=4, q_dim=8, width=8, head_dim=8, out_stride=2)
    old = LingUNet(cfg)
    opt = torch.optim.Adam(old.parameters())
    old(torch.randn(1, 4, 16, 16), torch.randn(1, 8)).sum().backward()
    opt.step()
    said: list[str] = []
    st = _Stage("qa", tmp_path, 1.0, said.append)
    st.step = 7
    st.maybe_save({"head": old, "opt": opt}, force=True)
    new = LingUNet(replace(cfg, global_context=True))
    new_opt = torch.optim.Adam(new.parameters())
    again = _Stage("qa", tmp_path, 1.0, said.append)
    again.resume({"head": new, "opt": new_opt})
    assert again.step == 7 and torch.equal(new.enc[0][0].weight, old.enc[0][0].weight)
    assert not new.glob[-1].weight.any() and not new_opt.state
    assert any("starts afresh" in s for s in said) and any("glob." in s for s in said)
    st.maybe_save({"head": new, "opt": new_opt}, force=True)
    with pytest.raises(RuntimeError, match="has no parameters"):
        _Stage("qa", tmp_path, 1.0, said.append).resume({"head": LingUNet(cfg), "opt": opt})


def test_a_resumed_head_that_gained_input_channels_answers_as_before(tmp_path) -> None:
    """test that a LingUNet saved with 4 input channels resumes into one with 6 (the decoded
    classes appended): the old kernels fill the first channels, the new ones start at zero, so
    the grown head's answers do not depend on the new channels until it trains; a saved tensor
    larger than the module's is refused."""
    from dataclasses import replace

    import pytest

    from lab._stage import _Stage
    from models.lingunet import LingUNet, LingUNetConfig

    cfg = LingUNetConfig(in_channels=4, q_dim=8, width=8, head_dim=8, out_stride=2)
    old = LingUNet(cfg).eval()
    opt = torch.optim.Adam(old.parameters())
    x, q = torch.randn(1, 4, 16, 16), torch.randn(1, 8)
    old(x, q).sum().backward()
    opt.step()
    said: list[str] = []
    _Stage("qa", tmp_path, 1.0, said.append).maybe_save({"head": old, "opt": opt}, force=True)
    new = LingUNet(replace(cfg, in_channels=6)).eval()
    new_opt = torch.optim.Adam(new.parameters())
    _Stage("qa", tmp_path, 1.0, said.append).resume({"head": new, "opt": new_opt})
    assert any("grew from (8, 4, 3, 3) to (8, 6, 3, 3)" in s for s in said), said
    assert any("starts afresh" in s for s in said) and not new_opt.state
    extra = torch.randn(1, 2, 16, 16)
    with torch.no_grad():
        assert torch.equal(new(torch.cat([x, extra], 1), q), old(x, q))
    new(torch.cat([x, extra], 1), q).sum().backward()
    new_opt.step()  # the moments match the grown shapes
    _Stage("qa", tmp_path, 1.0, said.append).maybe_save({"head": new}, force=True)
    with pytest.raises(RuntimeError, match="saved"):
        _Stage("qa", tmp_path, 1.0, said.append).resume({"head": LingUNet(cfg)})


def test_the_house_stream_keeps_what_fits_and_loads_the_rest_again(tmp_path) -> None:
    """test that `_houses` gives every tour once a pass, keeps loaded houses for later passes
    while they fit in its byte budget (the same arrays come back, not decoded again), loads
    them afresh with no budget, and draws new noisy poses for a kept house each pass."""
    from lab._stage import _house_bytes, _houses
    from sim.house import HouseConfig
    from sim.world import WorldConfig, write_tour

    small = WorldConfig(width=80, height=60, house=HouseConfig(max_rooms=3, max_area_m2=50.0))
    for seed in (1, 2):
        write_tour(seed, tmp_path / f"t{seed}.mcap", "train", small, max_frames=6)
    stream = _houses(tmp_path, np.random.default_rng(0), 2, False)
    first = [next(stream) for _ in range(2)]
    assert sorted(h.path.name for h in first) == ["t1.mcap", "t2.mcap"]
    assert len(first[0]) == 3 and _house_bytes(first[0]) > first[0].rgb.nbytes
    later = [next(stream) for _ in range(4)]
    assert all(any(h is f for f in first) for h in later)
    fresh = _houses(tmp_path, np.random.default_rng(0), 2, False, cache_bytes=0)
    seen = [next(fresh) for _ in range(4)]
    assert len({id(h.rgb) for h in seen}) == 4
    assert all(np.array_equal(a.rgb, b.rgb) for a, b in zip(seen[:2], first, strict=True))
    noisy = _houses(tmp_path, np.random.default_rng(0), 2, False, pose_noise="independent:1")
    poses: dict[str, list[np.ndarray]] = {}
    for _ in range(4):
        h = next(noisy)
        poses.setdefault(h.path.name, []).append(h.c2w_model.copy())
    assert all(len(v) == 2 and not np.allclose(v[0], v[1]) for v in poses.values())
