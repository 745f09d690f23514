from __future__ import annotations

import math
from dataclasses import replace

import pytest
import torch

from models import lingunet
from models.lingunet import LingUNet, LingUNetConfig
from models.losses import masked_cross_entropy, prior_bias, sigmoid_focal_loss
from tests.models._model_helpers import assert_all_grads

CFG = LingUNetConfig(in_channels=12, q_dim=16, width=8, head_dim=8, prior=0.02)


@pytest.mark.parametrize("size", [(25, 25), (40, 31)])
def test_lingunet_output_matches_input_size(size: tuple[int, int]) -> None:
    """test that logits come at the input's full (odd or even) resolution, finite."""
    out = LingUNet(CFG)(torch.randn(2, 12, *size), torch.randn(2, 16))
    assert out.shape == (2, *size) and torch.isfinite(out).all()


def test_answer_batch_shares_the_encoder_and_equals_per_question_passes() -> None:
    """test that batched questions over one memory equal one forward pass per question."""
    net = LingUNet(CFG)
    mem, q = torch.randn(1, 12, 30, 30), torch.randn(3, 16)
    batch = net.answer_batch(mem, q)
    single = torch.cat([net(mem, q[i : i + 1]) for i in range(3)])
    assert batch.shape == (3, 30, 30) and torch.allclose(batch, single, atol=1e-5)
    assert not torch.allclose(batch[0], batch[1])  # the question matters


def test_lingunet_gradients_and_prior_bias() -> None:
    """test that the focal loss reaches every parameter and the last bias is log(p/(1-p))."""
    net = LingUNet(CFG)
    assert math.isclose(float(net.head[-1].bias.detach()), math.log(0.02 / 0.98), rel_tol=1e-6)
    logits = net(torch.randn(2, 12, 20, 20), torch.randn(2, 16))
    target = (torch.rand(2, 20, 20) < 0.1).float()
    (sigmoid_focal_loss(logits, target) + logits.sum() * 1e-3).backward()
    assert_all_grads(net)


def test_half_resolution_decoder() -> None:
    """test that out_stride 2 gives full-size finite logits, shares the encoder across
    questions, and trains every parameter."""
    cfg = LingUNetConfig(in_channels=12, q_dim=16, width=8, head_dim=8, prior=0.02, out_stride=2)
    net = LingUNet(cfg)
    mem, q = torch.randn(1, 12, 33, 26), torch.randn(3, 16)
    batch = net.answer_batch(mem, q)
    assert batch.shape == (3, 33, 26) and torch.isfinite(batch).all()
    assert torch.allclose(batch[1:2], net(mem, q[1:2]), atol=1e-5)
    logits = net(torch.randn(2, 12, 20, 20), torch.randn(2, 16))
    (sigmoid_focal_loss(logits, (torch.rand(2, 20, 20) < 0.1).float())).backward()
    assert_all_grads(net)
    with pytest.raises(ValueError, match="out_stride"):
        LingUNetConfig(out_stride=4)


def test_decoder_prior_blends_the_category_log_odds_and_trains_the_blend() -> None:
    """test that a LingUNet with the decoder prior answers a * its plain self's logits + b * the
    given prior + c (bilinear logits at half resolution, the prior at full), that the loss
    reaches every parameter including the blend, that a missing or unexpected prior is refused,
    and that the prior is the clipped log-odds of the decoded classes."""
    cfg = replace(CFG, out_stride=2, global_context=True, decoder_prior=True)
    torch.manual_seed(0)
    net = LingUNet(cfg)
    plain = LingUNet(replace(cfg, decoder_prior=False))
    plain.load_state_dict({k: v for k, v in net.state_dict().items() if k != "prior_mix"})
    mem, q, prior = torch.randn(1, 12, 21, 18), torch.randn(3, 16), torch.randn(3, 21, 18)
    own = plain.answer_batch(mem, q)
    assert torch.allclose(net.answer_batch(mem, q, prior), own + prior, atol=1e-5)  # at first
    with torch.no_grad():
        net.prior_mix.copy_(torch.tensor([0.5, 0.7, -1.5]))
    out = net.answer_batch(mem, q, prior)
    assert torch.allclose(out, 0.5 * own + 0.7 * prior - 1.5, atol=1e-5)
    with torch.no_grad():  # the tap decoder adds it alike
        taps = net.decode(net.encode(mem), q, (21, 18), taps=True, prior=prior)
    assert torch.allclose(taps, out, atol=1e-4)
    sigmoid_focal_loss(out, (torch.rand(3, 21, 18) < 0.1).float()).backward()
    assert_all_grads(net)
    assert net.prior_mix.grad is not None and bool((net.prior_mix.grad != 0).all())
    with pytest.raises(ValueError, match="needs each question's decoder prior"):
        net.answer_batch(mem, q)
    with pytest.raises(ValueError, match="takes no decoder prior"):
        plain.answer_batch(mem, q, prior)
    probs = torch.tensor([0.0, 0.5, 0.9, 1.0]).view(1, 4, 1, 1)
    odds = lingunet.decoder_prior_logits(probs)[:, 0, 0]
    eps = lingunet.PRIOR_EPS
    want = torch.tensor([math.log(eps / (1 - eps)), 0.0, math.log(9.0), math.log((1 - eps) / eps)])
    assert odds.shape == (4,) and torch.allclose(odds, want, atol=1e-3)


def test_focal_loss_down_weights_easy_cells() -> None:
    """test that focal loss with gamma 2 is below BCE and near zero for confident right answers."""
    logits = torch.tensor([[[4.0, -4.0, 0.5]]])
    target = torch.tensor([[[1.0, 0.0, 1.0]]])
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, target, reduction="sum")
    focal = sigmoid_focal_loss(logits, target, normalize_by_positives=False) * 3
    assert focal < bce
    easy = sigmoid_focal_loss(torch.tensor([[[9.0, -9.0]]]), torch.tensor([[[1.0, 0.0]]]))
    assert easy < 1e-6
    masked = sigmoid_focal_loss(logits, target, mask=torch.tensor([[[False, False, True]]]))
    assert torch.isclose(masked, sigmoid_focal_loss(logits[..., 2:], target[..., 2:]))
    with pytest.raises(ValueError):
        prior_bias(1.0)


def test_masked_cross_entropy_ignores_unobserved_cells() -> None:
    """test that cells outside the mask do not change the segmentation loss."""
    logits = torch.randn(1, 13, 4, 4)
    target = torch.randint(0, 13, (1, 4, 4))
    mask = torch.zeros(1, 4, 4, dtype=torch.bool)
    mask[0, :2] = True
    other = logits.clone()
    other[:, :, 2:] = 100.0
    assert torch.equal(masked_cross_entropy(logits, target, mask),
                       masked_cross_entropy(other, target, mask))  # fmt: skip


@pytest.mark.parametrize("glob", [False, True])
@pytest.mark.parametrize("bands", ["one", "many"])
@pytest.mark.parametrize("size", [(32, 32), (37, 29), (9, 50)])
def test_tap_decoder_equals_the_transposed_convs(size: tuple[int, int], bands: str, glob: bool,
                                                 monkeypatch) -> None:  # fmt: skip
    """test that the inference decoder (folded kernels, per-tap products, four phases, in one
    band of rows or in bands of 4) gives the layers' own logits on even and odd maps, in fp32
    and close in bf16."""
    if bands == "many":
        monkeypatch.setattr(lingunet, "_BAND_ELEMENTS", 1)
    torch.manual_seed(0)
    net = LingUNet(LingUNetConfig(in_channels=12, q_dim=16, width=8, head_dim=8, out_stride=2,
                                  global_context=glob))  # fmt: skip
    for p in net.parameters():  # biases matter: make them non-trivial
        p.data.normal_(0, 0.3)
    mem, q = torch.randn(1, 12, *size), torch.randn(3, 16)
    mem[..., : size[0] // 3, :] = 0  # unobserved rows: the global term ignores them
    with torch.no_grad():
        enc = net.encode(mem)
        ref = net.decode(enc, q, size)
        taps = net.decode(enc, q, size, taps=True)
        assert taps.shape == (3, *size)
        assert torch.allclose(taps, ref, atol=1e-4), (taps - ref).abs().max()
        half = net.decode([e if e.dtype == torch.bool else e.bfloat16() for e in enc], q, size,
                          taps=True)  # fmt: skip
    assert half.dtype == torch.float32 and (half - ref).abs().max() < 0.05 * ref.abs().max()
    assert not torch.allclose(taps[0], taps[1])  # each question its own answer


GLOBAL = LingUNetConfig(in_channels=12, q_dim=16, width=8, head_dim=8, prior=0.02, out_stride=2,
                        global_context=True)  # fmt: skip


def test_global_context_starts_as_the_plain_lingunet_and_trains_every_parameter() -> None:
    """test that the zero-initialised global branch leaves the answers of the same weights
    unchanged, and that once it is non-zero the loss reaches every parameter."""
    torch.manual_seed(1)
    plain = LingUNet(replace(GLOBAL, global_context=False))
    net = LingUNet(GLOBAL)
    missing = net.load_state_dict(plain.state_dict(), strict=False).missing_keys
    assert missing and all(k.startswith("glob.") for k in missing)
    mem, q = torch.randn(1, 12, 24, 24), torch.randn(2, 16)
    with torch.no_grad():
        assert torch.equal(net.answer_batch(mem, q), plain.answer_batch(mem, q))
    for p in net.glob.parameters():
        p.data.normal_(0, 0.3)
    logits = net(torch.randn(2, 12, 20, 20), torch.randn(2, 16))
    (sigmoid_focal_loss(logits, (torch.rand(2, 20, 20) < 0.1).float())).backward()
    assert_all_grads(net)


def test_global_context_sees_far_cells_and_ignores_empty_margins() -> None:
    """test that with the global branch a cell's answer depends on content far outside its
    receptive field (without it, it does not), and that padding the map with never-observed
    cells on an 8-cell lattice leaves every answer unchanged (the service's crop)."""
    torch.manual_seed(2)
    mem, q = torch.zeros(1, 12, 96, 96), torch.randn(2, 16)
    mem[..., 32:40, 32:40] = torch.randn(12, 8, 8)  # 32 cells from the border, as the crop
    far = mem.clone()
    far[..., 56:64, 56:64] = 3 * torch.randn(12, 8, 8)
    near = (slice(None), slice(32, 40), slice(32, 40))
    for glob in (False, True):
        net = LingUNet(replace(GLOBAL, global_context=glob))
        for p in net.parameters():
            p.data.normal_(0, 0.3)
        with torch.no_grad():
            a, b = net.answer_batch(mem, q), net.answer_batch(far, q)
            assert torch.allclose(a[near], b[near]) != glob
            padded = torch.nn.functional.pad(far, (0, 16, 16, 8))  # 16 rows above, 16 right
            c = net.answer_batch(padded, q)[:, 16 : 16 + 96, :96]
            assert torch.allclose(c[near], b[near], atol=1e-5)
