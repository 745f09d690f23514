from __future__ import annotations

import dataclasses

import pytest
import torch

from models.losses import masked_cross_entropy
from models.memory import SceneMemory, SceneMemoryModel
from models.projection import Projection, project
from storage.conventions import MapGeometry
from tests.models._model_helpers import TINY_MEMORY, assert_all_grads, random_frames, tiny_pipeline

GEOM = MapGeometry(-4.0, -4.0, 0.02, 400, 400)


def test_gru_updates_only_observed_cells_and_is_initialised_small() -> None:
    """test that an update changes exactly the projected cells and GRU weights lie in +-0.01."""
    model = SceneMemoryModel(TINY_MEMORY)
    assert all(p.abs().max() <= 0.01 for p in model.gru.parameters())
    fr = random_frames(2, seed=3)
    proj = project(torch.randn(2, 8, 12, 16), fr.depth_m, fr.intr, fr.c2w, GEOM)
    before = torch.randn(GEOM.rows * GEOM.cols, 8)
    with torch.no_grad():
        after = model.update(before.clone(), proj)
    changed = (after != before).any(1)
    touched = torch.zeros_like(changed)
    touched[proj.cell] = True
    assert torch.equal(changed, touched)


@pytest.mark.parametrize("batch_norm", [True, False])
def test_memory_update_and_decoder_gradients_reach_every_parameter(batch_norm: bool) -> None:
    """test that the masked top-down CE backpropagates to the GRU and every decoder weight,
    with and without batch norm in the decoder."""
    model = SceneMemoryModel(dataclasses.replace(TINY_MEMORY, batch_norm=batch_norm)).train()
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in model.modules()) == batch_norm
    geom = MapGeometry(-1.0, -1.0, 0.05, 40, 40)
    fr = random_frames(3, seed=4)
    feats = torch.randn(3, 8, 12, 16, requires_grad=True)
    proj = project(feats, fr.depth_m, fr.intr, fr.c2w, geom)
    mem = model.update(torch.zeros(40 * 40, 8), proj)
    observed = torch.zeros(40 * 40, dtype=torch.bool)
    observed[proj.cell] = True
    logits = model.decode(mem.reshape(1, 40, 40, 8).permute(0, 3, 1, 2))  # (1, 13, 40, 40)
    assert logits.shape == (1, 13, 40, 40) and torch.isfinite(logits).all()
    target = torch.randint(0, 13, (1, 40, 40))
    loss = masked_cross_entropy(logits, target, observed.reshape(1, 40, 40))
    (loss + logits.sum() * 0).backward()
    assert_all_grads(model)
    assert feats.grad is not None and feats.grad.abs().sum() > 0


def test_whole_tour_in_one_call_equals_frame_by_frame() -> None:
    """test that six frames in one update_memory call give the memory of six one-frame calls."""
    pipe = tiny_pipeline()
    fr = random_frames(6, seed=5)
    one = pipe.update_memory(pipe.new_state(), fr)
    steps = pipe.new_state()
    for i in range(6):
        pipe.update_memory(steps, fr.slice(i, i + 1))
    assert one.geom == steps.geom and one.geom.rows > 0
    assert torch.equal(one.observed, steps.observed)
    assert torch.allclose(one.features, steps.features, atol=1e-5)
    assert torch.equal(one.temporal.bits, steps.temporal.bits)
    assert one.n_frames == steps.n_frames == 6


@pytest.mark.parametrize("quant", [0, 127])
def test_saved_memory_reloads_bit_identically_with_identical_answers(tmp_path, quant) -> None:
    """test that a saved and reloaded memory is bit-identical and answers identically, dense
    fp32 or int8 (the pipeline keeps its states on the int8 grid)."""
    pipe = tiny_pipeline()
    assert pipe.cfg.memory_quant == 127
    state = pipe.update_memory(pipe.new_state(), random_frames(4, seed=6))
    state.save(tmp_path / "m.safetensors", quant=quant)
    back = SceneMemory.load(tmp_path / "m.safetensors")
    assert back.geom == state.geom and back.n_frames == state.n_frames
    assert back.temporal.shift == state.temporal.shift
    pairs = [(state.features, back.features), (state.observed, back.observed),
             (state.temporal.bits, back.temporal.bits), (state.top_mm, back.top_mm)]  # fmt: skip
    for a, b in pairs:
        assert a.dtype == b.dtype and torch.equal(a, b)
    q = "where did you last see the couch?"
    assert torch.equal(pipe.answer(state, q), pipe.answer(back, q))


def test_map_growth_keeps_contents_at_the_same_world_positions() -> None:
    """test that growing pads by whole blocks on the old lattice and moves nothing in the world."""
    geom = MapGeometry(1.0, -2.0, 0.02, 50, 100)
    mem = SceneMemory.create(3, geom)
    mem.features = torch.randn(50 * 100, 3)
    mem.observed[::7] = True
    mem.temporal.bits[::5, 0] = 9
    old = (mem.features.clone(), mem.observed.clone(), mem.temporal.bits.clone())
    assert not mem.grow_to_include(1.1, -1.9, 2.9, -1.1)  # already covered
    assert mem.grow_to_include(0.55, -2.3, 3.5, -0.9)
    g = mem.geom
    assert (g.origin_x, g.origin_y) == (0.0, -3.0)  # one block left, one block down
    assert (g.cols - 100) % 50 == 0 and (g.rows - 50) % 50 == 0
    assert g.origin_x + g.cols * g.cell_m >= 3.5 and g.origin_y + g.rows * g.cell_m >= -0.9
    r0, c0 = 50, 50  # old cell (0, 0) in the new grid
    for new, before, tail in zip((mem.features, mem.observed, mem.temporal.bits), old,
                                 [(3,), (), (32,)], strict=True):  # fmt: skip
        grid = new.reshape(g.rows, g.cols, *tail)
        assert torch.equal(grid[r0 : r0 + 50, c0 : c0 + 100].reshape(before.shape), before)
        assert int((grid != 0).sum()) == int((before != 0).sum())  # new cells empty
    x, y = g.cell_centre(r0 + 10, c0 + 20)
    assert (
        abs(x - geom.cell_centre(10, 20)[0]) < 1e-9 and abs(y - geom.cell_centre(10, 20)[1]) < 1e-9
    )


def test_empty_memory_grows_on_the_block_lattice() -> None:
    """test that the first growth of an empty memory lands on multiples of the block size."""
    mem = SceneMemory.create(4)
    assert mem.grow_to_include(-0.3, 0.7, 0.4, 1.9)
    assert mem.geom == MapGeometry(-1.0, 0.0, 0.02, 100, 100)
    assert mem.features.shape == (100 * 100, 4)


def test_int8_memory_file_is_small_and_refuses_off_grid_features(tmp_path) -> None:
    """test that the int8 file holds about a byte a channel per observed cell (plus the time
    bins and the 4-byte height), and that a memory off the 1/127 grid is not silently rounded."""
    pipe = tiny_pipeline()
    state = pipe.update_memory(pipe.new_state(), random_frames(4, seed=6))
    path = tmp_path / "m.safetensors"
    state.save(path, quant=127)
    n_obs, c = int(state.observed.sum()), state.features.shape[1]
    per_cell = state.temporal.bits.shape[1] + c + 4
    assert path.stat().st_size < n_obs * per_cell + state.observed.numel() / 8 + 4096
    state.features[state.observed.nonzero()[0]] += 1e-3  # off the grid
    with pytest.raises(ValueError, match="grid"):
        state.save(path, quant=127)


def _proj(frames: list[tuple[list[int], list[float]]], dim: int = 8) -> Projection:
    """A projection of hand-made frames: per frame (cells, heights in metres)."""
    frame = torch.cat(
        [torch.full((len(c),), i, dtype=torch.int64) for i, (c, _) in enumerate(frames)]
    )
    cell = torch.cat([torch.tensor(c, dtype=torch.int64) for c, _ in frames])
    height = torch.cat([torch.tensor(h, dtype=torch.float64) for _, h in frames])
    feats = torch.randn(len(cell), dim, generator=torch.Generator().manual_seed(1))
    return Projection(frame, cell, feats, height, torch.zeros_like(cell), len(frames))


@pytest.mark.parametrize("gate", [None, 0.05])
def test_the_height_gate_keeps_a_cells_top_surface(gate) -> None:
    """test that with the gate a cell's memory is not updated by a point more than gate_m below
    the highest it has seen (the floor seen under a table's edge), that points within it and
    first sightings still update, that the highest point is kept in mm, and that without the
    gate every point updates."""
    model = SceneMemoryModel(TINY_MEMORY)
    state = SceneMemory.create(8, MapGeometry(0, 0, 0.02, 2, 3))
    with torch.no_grad():
        model.step(state, _proj([([1, 2], [1.0, 1.0])]), gate_m=gate)
        before = state.features.clone()
        model.step(state, _proj([([1, 2, 3], [0.9, 0.98, 0.2])]), gate_m=gate)
    changed = (state.features != before).any(1)
    assert changed.tolist() == [False, gate is None, True, True, False, False]
    assert state.top_mm[1:4].tolist() == [1000, 1000, 200]
    assert state.observed.tolist() == [False, True, True, True, False, False]


def test_the_gated_memory_of_a_whole_tour_equals_frame_by_frame_and_survives_a_reload(
    tmp_path,
) -> None:
    """test that with the height gate a tour in one call equals one-frame calls, and that a
    memory saved and reloaded mid-tour goes on exactly as the one kept in memory (the gate's
    heights are saved with it)."""
    pipe = tiny_pipeline()
    pipe.cfg = dataclasses.replace(pipe.cfg, height_gate_m=0.05)
    fr = random_frames(6, seed=5)
    one = pipe.update_memory(pipe.new_state(), fr)
    steps = pipe.new_state()
    for i in range(3):
        pipe.update_memory(steps, fr.slice(i, i + 1))
    steps.save(tmp_path / "m.safetensors", quant=127)
    back = SceneMemory.load(tmp_path / "m.safetensors")
    for i in range(3, 6):
        pipe.update_memory(steps, fr.slice(i, i + 1))
        pipe.update_memory(back, fr.slice(i, i + 1))
    assert torch.equal(one.observed, steps.observed) and torch.equal(one.top_mm, steps.top_mm)
    assert torch.allclose(one.features, steps.features, atol=1e-5)
    assert torch.equal(steps.features, back.features) and torch.equal(steps.top_mm, back.top_mm)


def test_a_copied_memory_goes_on_as_the_original_with_the_gates_heights() -> None:
    """test that a memory copied mid-tour (as the service's ingest does before each part:
    `MemoryEngine.clone`) keeps the height gate's tops, so the rest of the tour gives what one
    pass gives, and that the copy shares no tensor with the original."""
    from service.engine import MemoryEngine

    pipe = tiny_pipeline()
    pipe.cfg = dataclasses.replace(pipe.cfg, height_gate_m=0.05)
    fr = random_frames(6, seed=5)
    one = pipe.update_memory(pipe.new_state(), fr)
    half = pipe.update_memory(pipe.new_state(), fr.slice(0, 3))
    for copy in (half.copy, lambda: MemoryEngine.clone(half)):
        rest = copy()
        assert (
            torch.equal(rest.top_mm, half.top_mm)
            and rest.top_mm.data_ptr() != half.top_mm.data_ptr()
        )
        pipe.update_memory(rest, fr.slice(3, 6))
        assert torch.equal(rest.top_mm, one.top_mm) and torch.equal(rest.observed, one.observed)
        assert torch.allclose(rest.features, one.features, atol=1e-5)
        assert torch.equal(rest.temporal.bits, one.temporal.bits)
    assert half.n_frames == 3 and not torch.equal(half.top_mm, one.top_mm)


def test_class_probs_are_zero_off_the_observed_cells_and_a_crop_gives_the_whole_maps() -> None:
    """test that the semantic input is a distribution on observed cells, zero elsewhere, and that
    a crop of the observed cells with a 4-cell margin gives the whole map's values."""
    model = SceneMemoryModel(dataclasses.replace(TINY_MEMORY, batch_norm=False)).eval()
    obs = torch.zeros(40, 50, dtype=torch.bool)
    obs[10:25, 12:30] = True
    x = torch.randn(1, 8, 40, 50) * obs
    with torch.no_grad():
        p = model.class_probs(x, obs)
        crop = model.class_probs(x[..., 6:29, 8:34], obs[6:29, 8:34])
    assert torch.allclose(p.sum(1)[0][obs], torch.ones(int(obs.sum())))
    assert torch.equal(p[0][:, ~obs], torch.zeros(13, int((~obs).sum())))
    assert torch.allclose(crop, p[..., 6:29, 8:34], atol=1e-6)


def _with_context(widths=(8, 12)) -> SceneMemoryModel:
    return SceneMemoryModel(
        dataclasses.replace(TINY_MEMORY, batch_norm=False, context_widths=widths)
    )


def test_a_decoder_that_gains_the_context_branch_decodes_as_before() -> None:
    """test that the context branch starts at zero: the decoder with it, loaded from one
    without it, gives the same logits, and only the branch's parameters are new."""
    torch.manual_seed(0)
    plain = SceneMemoryModel(dataclasses.replace(TINY_MEMORY, batch_norm=False)).eval()
    grown = _with_context().eval()
    res = grown.load_state_dict(plain.state_dict(), strict=False)
    assert not res.unexpected_keys and res.missing_keys
    assert all(k.startswith("context.") for k in res.missing_keys)
    x = torch.randn(1, 8, 37, 45)
    with torch.no_grad():
        assert torch.equal(grown.decode(x), plain.decode(x))


def test_the_context_branch_maps_zeros_to_zeros_and_a_lattice_crop_gives_the_whole_maps() -> None:
    """test that the bias-free branch keeps never-observed memory at exactly zero, so a crop of
    the observed cells whose corner lies on the branch's lattice (here 4 cells) decodes as the
    whole map however far the branch reaches (the fast answer path's crop), at odd sizes too."""
    torch.manual_seed(1)
    model = _with_context().eval()
    torch.nn.init.normal_(model.context.up[0].weight, std=0.3)  # as if trained
    with torch.no_grad():
        hidden = model.decoder[-1].in_channels
        assert torch.equal(model.context(torch.zeros(1, 8, 30, 31)), torch.zeros(1, hidden, 30, 31))
        obs = torch.zeros(61, 70, dtype=torch.bool)
        obs[21:40, 14:50] = True
        x = torch.randn(1, 8, 61, 70) * obs
        whole = model.class_probs(x, obs)
        crop = model.class_probs(x[..., 16:47, 8:57], obs[16:47, 8:57])
        assert torch.allclose(crop, whole[..., 16:47, 8:57], atol=1e-5)
        # the branch changes the answer: the decoded map differs from the branch-less one
        plain = model.decoder(x)
        assert not torch.allclose(model.decode(x), plain, atol=1e-3)


def test_the_floor_is_the_most_common_top_and_the_height_map_is_measured_from_it() -> None:
    """test that the floor estimate is the median of the fullest 2 cm bin of observed tops (here
    a floor at 312-318 mm, tables at 1.07 m, a shelf top at 3.9 m, never-observed cells at 0),
    and that the height map is each observed cell's top above it, clipped, 0 where never
    observed, on a box as on the whole map; an empty memory's floor is 0."""
    geom = MapGeometry(0.0, 0.0, 0.02, 10, 12)
    state = SceneMemory.create(4, geom)
    assert state.floor_mm() == 0 and torch.equal(state.height_map(), torch.zeros(1, 1, 10, 12))
    n = geom.rows * geom.cols
    top = torch.zeros(n, dtype=torch.int32)
    top[:60] = 312 + torch.arange(60, dtype=torch.int32) % 7  # the floor: 312..318
    top[60:90] = 1070  # table tops
    top[90] = 3900  # above the clip
    state.top_mm[:] = top
    state.observed[:91] = True
    assert state.floor_mm() == 315
    h = state.height_map().reshape(-1)
    assert torch.allclose(h[:60], (top[:60] - 315).float() / 1000.0)
    assert torch.allclose(h[60:90], torch.full((30,), 0.755))
    assert h[90] == 2.5 and torch.equal(h[91:], torch.zeros(n - 91))
    assert torch.equal(state.height_map((2, 7, 3, 11)), state.height_map()[..., 2:7, 3:11])


def test_a_decoder_that_gains_the_height_input_decodes_as_before_and_learns_from_it() -> None:
    """test that a decoder grown by the height input (its new input channel's weights zero,
    `lab._stage._grow_into`) gives the plain decoder's logits, reads one more channel
    (`decoder_input`: the memory, then the height map), and that the top-down CE reaches the
    new weights, which then make the logits depend on the heights."""
    from lab._stage import _grow_into

    torch.manual_seed(2)
    plain = SceneMemoryModel(dataclasses.replace(TINY_MEMORY, batch_norm=False)).eval()
    grown = SceneMemoryModel(dataclasses.replace(plain.config, height_input=True)).eval()
    res = grown.load_state_dict(_grow_into(grown, plain.state_dict(), "m", lambda m: None))
    assert not res.missing_keys and not res.unexpected_keys and grown.in_channels == 9
    geom = MapGeometry(0.0, 0.0, 0.02, 30, 34)
    state = SceneMemory.create(8, geom)
    state.observed[:700] = True
    state.features[:700] = torch.rand(700, 8) * 2 - 1
    state.top_mm[:700] = torch.randint(0, 1500, (700,), dtype=torch.int32)
    x = grown.decoder_input(state)
    assert x.shape == (1, 9, 30, 34) and torch.equal(x[:, :8], state.feature_map())
    assert torch.equal(x[:, 8:], state.height_map())
    with torch.no_grad():
        same = plain.decode(plain.decoder_input(state))  # up to the sums' order
        assert torch.allclose(grown.decode(x), same, atol=1e-6)
    grown.train()
    loss = masked_cross_entropy(grown.decode(x), torch.randint(0, 13, (1, 30, 34)),
                                state.observed_map()[None])  # fmt: skip
    loss.backward()
    assert grown.decoder[0].weight.grad[:, 8].abs().sum() > 0  # the height channel's weights
    with torch.no_grad():
        grown.decoder[0].weight[:, 8].normal_(0, 0.5)
        flat = x.clone()
        flat[:, 8] = 0
        assert not torch.allclose(grown.decode(x), grown.decode(flat), atol=1e-4)


def test_context_branch_gradients_reach_every_parameter() -> None:
    """test that the top-down CE backpropagates through the context branch to every weight
    once its last layer is off zero (it starts at zero, as a residual branch)."""
    model = _with_context().train()
    torch.nn.init.normal_(model.context.up[0].weight, std=0.1)
    x = torch.randn(1, 8, 33, 29)
    logits = model.decode(x)
    assert logits.shape == (1, 13, 33, 29) and torch.isfinite(logits).all()
    loss = masked_cross_entropy(logits, torch.randint(0, 13, (1, 33, 29)), torch.ones(1, 33, 29))
    loss.backward()
    for n, p in model.named_parameters():
        if not n.startswith("gru."):
            assert p.grad is not None and p.grad.abs().sum() > 0, n


def _probs(rows: list[list[int]]) -> torch.Tensor:
    """(N, 3) int32 hand-made quantised probabilities (three classes)."""
    return torch.tensor(rows, dtype=torch.int32)


@pytest.mark.parametrize("gate", [None, 0.05])
def test_class_evidence_restarts_on_a_higher_surface_and_ignores_points_under_the_gate(
    gate,
) -> None:
    """test the evidence's rule: a first sighting sets a cell's sums, a point within the gate
    of the cell's highest adds its probabilities, one more than the gate above restarts the
    sums (a table top seen over the floor seen before), one more than the gate below is
    ignored (the floor under the table's edge); without the gate every later point adds."""
    model = SceneMemoryModel(TINY_MEMORY)
    state = SceneMemory.create(8, MapGeometry(0, 0, 0.02, 2, 3), evidence_classes=3)
    with torch.no_grad():
        model.step(state, _proj([([1, 2, 3], [0.0, 0.75, 0.75])]), gate_m=gate,
                   probs=_probs([[255, 0, 0], [0, 255, 0], [0, 0, 255]]))  # fmt: skip
        # cell 1: the table top over the floor; 2: the same surface again; 3: the floor under it
        model.step(state, _proj([([1, 2, 3], [0.75, 0.78, 0.0])]), gate_m=gate,
                   probs=_probs([[0, 200, 55], [10, 240, 5], [255, 0, 0]]))  # fmt: skip
    ev = state.evidence.tolist()
    assert ev[0] == ev[4] == ev[5] == [0, 0, 0]
    assert ev[2] == [10, 495, 5]
    if gate is None:
        assert ev[1] == [255, 200, 55] and ev[3] == [255, 0, 255]
    else:
        assert ev[1] == [0, 200, 55] and ev[3] == [0, 0, 255]
    p = state.evidence_probs()  # (1, 3, rows, cols), rows of observed cells sum to 1
    assert p.shape == (1, 3, 2, 3)
    sums = p[0].sum(0).reshape(-1)
    assert torch.allclose(sums[1:4], torch.ones(3)) and sums[[0, 4, 5]].tolist() == [0, 0, 0]
    assert torch.allclose(p[0, :, 0, 2], torch.tensor([10, 495, 5]) / 510.0)


def test_class_evidence_is_halved_before_it_overflows_16_bits() -> None:
    """test that a cell whose largest sum would pass 32767 has all its sums halved (floor), so
    the int16 sums hold it exactly, and the proportions stay."""
    from models.memory import EVIDENCE_MAX

    model = SceneMemoryModel(TINY_MEMORY)
    state = SceneMemory.create(8, MapGeometry(0, 0, 0.02, 1, 2), evidence_classes=3)
    with torch.no_grad():
        model.step(state, _proj([([0], [0.5])]), gate_m=0.05, probs=_probs([[255, 0, 0]]))
        state.evidence[0] = torch.tensor([EVIDENCE_MAX - 100, 1001, 3], dtype=torch.int16)
        model.step(state, _proj([([0], [0.5])]), gate_m=0.05, probs=_probs([[200, 50, 5]]))
    assert state.evidence[0].tolist() == [(EVIDENCE_MAX + 100) // 2, 1051 // 2, 8 // 2]


def test_a_memory_with_evidence_refuses_frames_without_probabilities() -> None:
    """test that the evidence and the winners' probabilities go together: a memory that keeps
    evidence refuses an update without them, one that keeps none refuses them."""
    model = SceneMemoryModel(TINY_MEMORY)
    with_ev = SceneMemory.create(8, MapGeometry(0, 0, 0.02, 1, 2), evidence_classes=3)
    without = SceneMemory.create(8, MapGeometry(0, 0, 0.02, 1, 2))
    with torch.no_grad(), pytest.raises(ValueError, match="needs the winners"):
        model.step(with_ev, _proj([([0], [0.5])]))
    with torch.no_grad(), pytest.raises(ValueError, match="keeps no class evidence"):
        model.step(without, _proj([([0], [0.5])]), probs=_probs([[1, 2, 3]]))
    with pytest.raises(ValueError, match="keeps no class evidence"):
        without.evidence_probs()


def test_the_evidence_of_a_whole_tour_equals_frame_by_frame_and_survives_a_reload(
    tmp_path,
) -> None:
    """test that a pipeline with class evidence builds the same evidence from a tour in one
    call and frame by frame, that its file (format sparse-4, int16 sums) reloads it exactly,
    mid-tour, and goes on as the memory kept, that the map grows with it, and that a copy
    holds its own evidence."""
    from safetensors import safe_open

    pipe = tiny_pipeline()
    pipe.cfg = dataclasses.replace(pipe.cfg, height_gate_m=0.05, evidence_weight=0.5)
    fr = random_frames(6, seed=5)
    one = pipe.update_memory(pipe.new_state(), fr)
    assert one.evidence is not None and one.evidence.shape == (one.observed.numel(), 13)
    seen = one.evidence.sum(1) > 0
    assert torch.equal(seen, one.observed)  # every observed cell has votes, no other does
    steps = pipe.new_state()
    for i in range(3):
        pipe.update_memory(steps, fr.slice(i, i + 1))
    copy = steps.copy()
    path = tmp_path / "m.safetensors"
    steps.save(path, quant=127)
    with safe_open(str(path), framework="pt") as f:
        assert f.metadata()["format"] == "sparse-4"
        assert f.get_tensor("evidence").dtype == torch.int16
    back = SceneMemory.load(path)
    assert torch.equal(back.evidence, steps.evidence)
    for i in range(3, 6):
        pipe.update_memory(steps, fr.slice(i, i + 1))
        pipe.update_memory(back, fr.slice(i, i + 1))
    assert torch.equal(one.evidence, steps.evidence) and torch.equal(steps.evidence, back.evidence)
    assert not torch.equal(copy.evidence, steps.evidence)  # the copy did not follow
    plain = tiny_pipeline()  # evidence_weight 0: no evidence kept, the file as before
    state = plain.update_memory(plain.new_state(), fr.slice(0, 2))
    assert state.evidence is None
    state.save(path, quant=127)
    assert SceneMemory.load(path).evidence is None
