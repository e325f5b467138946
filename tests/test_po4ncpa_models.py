"""PO4NCPA networks: shapes, gradients, the batched ensemble, the relative loss (hand case)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from po4ncpa_agent.config import PRESETS, PO4NCPAConfig
from po4ncpa_agent.models import (EnsembleDynamics, Policy, patch_conv, relative_error,
                                  relative_loss)

torch.set_num_threads(1)
N = 55


@pytest.fixture()
def batch():
    g = torch.Generator().manual_seed(0)
    images = 0.2 * torch.randn(6, 2, 33, 33, generator=g)
    prev = torch.rand(6, N, generator=g) * 2 - 1
    act = torch.rand(6, N, generator=g) * 2 - 1
    return images, prev, act


@pytest.mark.parametrize("channels", [(8, 16), (4,), (4, 8, 8)])
def test_ensemble_shapes_and_batched_equals_loop(batch, channels):
    images, prev, act = batch
    torch.manual_seed(0)
    model = EnsembleDynamics(33, N, n_members=3, channels=channels, hidden=32)
    out = model(images, prev, act)
    assert out.shape == (6, 3, 33, 33)
    # the grouped/GEMM evaluation is the same maths as running member by member with plain convs
    ref = model.forward_loop(images, prev, act)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    # members are initialised independently, so they disagree
    assert (out[:, 0] - out[:, 1]).abs().max() > 1e-3


def test_ensemble_odd_image_size_falls_back_to_convolutions():
    model = EnsembleDynamics(32, 7, n_members=2, channels=(4, 8), hidden=16)  # 32 % 3 != 0
    x = torch.randn(3, 2, 32, 32)
    a = torch.zeros(3, 7)
    out = model(x, a, a)
    assert out.shape == (3, 2, 32, 32)
    torch.testing.assert_close(out, model.forward_loop(x, a, a), rtol=1e-5, atol=1e-5)


def test_patch_conv_matches_conv2d():
    x = torch.randn(4, 2, 33, 33)
    w = torch.randn(5, 2, 3, 3)
    b = torch.randn(5)
    torch.testing.assert_close(patch_conv(x, w, b, 3), F.conv2d(x, w, b, stride=3),
                               rtol=1e-5, atol=1e-5)


def test_gradients_reach_every_parameter_and_the_inputs(batch):
    images, prev, act = batch
    model = EnsembleDynamics(33, N, n_members=2, channels=(8, 16), hidden=32)
    images = images.clone().requires_grad_()
    act = act.clone().requires_grad_()
    model(images, prev, act).pow(2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name
    assert images.grad.abs().sum() > 0 and act.grad.abs().sum() > 0


def test_policy_shapes_bounds_and_gradients(batch):
    images, prev, _ = batch
    policy = Policy(33, N, channels=(8, 16), hidden=(64,), action_scale=0.5)
    out = policy(images, prev)
    assert out.shape == (6, N)
    assert out.abs().max() <= 0.5
    # the previous action joins at the first fully connected layer: changing it changes the output
    assert not torch.allclose(policy(images, prev), policy(images, -prev))
    out.sum().backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_model_return_gradient_reaches_policy_through_the_ensemble(batch):
    """Policy gradient through an imagined roll-out: reward of the ensemble-mean chained state."""
    images, prev, _ = batch
    model = EnsembleDynamics(33, N, n_members=3, channels=(8, 16), hidden=32).requires_grad_(False)
    policy = Policy(33, N, channels=(8, 16), hidden=(64,))
    o_t, o_prev, a_prev = images[:, 0], images[:, 1], prev
    ret = 0.0
    for _ in range(3):
        s = torch.stack([o_t, o_prev], 1)
        a = policy(s, a_prev)
        pred = model(s, a_prev, a)
        ret = ret + (-(pred**2).sum((-2, -1))).mean(1)
        o_prev, o_t, a_prev = o_t, pred.mean(1), a
    ret.mean().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())
    assert all(p.grad is None for p in model.parameters())


def test_relative_loss_hand_case():
    # sample 0: target norm 5, error norm 3 -> 0.6 ; sample 1: target norm 2, error norm 1 -> 0.5
    target = torch.tensor([[[3.0, 0.0], [0.0, 4.0]], [[1.0, 1.0], [1.0, 1.0]]])
    pred = torch.tensor([[[0.0, 0.0], [0.0, 4.0]], [[2.0, 1.0], [1.0, 1.0]]])
    err = relative_error(pred, target, eps=0.0)
    torch.testing.assert_close(err, torch.tensor([0.6, 0.5]))
    torch.testing.assert_close(relative_loss(pred, target, eps=0.0), torch.tensor(0.55))
    # epsilon enters under the root of the denominator: sqrt(25 + 11) = 6 -> 3 / 6
    torch.testing.assert_close(relative_error(pred[:1], target[:1], eps=11.0), torch.tensor([0.5]))
    # ensemble form: (B, E, H, W) against (B, H, W), with per-member bootstrap weights
    ens = torch.stack([pred, target], dim=1)  # member 1 is perfect
    weights = torch.tensor([[1.0, 1.0], [3.0, 0.0]])
    per_member = relative_loss(ens, target, eps=0.0, weights=weights)
    torch.testing.assert_close(per_member, torch.tensor([(0.6 + 3 * 0.5) / 4, 0.0]))
    # perfect prediction: zero loss and a finite (zero) gradient
    p = target.clone().requires_grad_()
    relative_loss(p, target).backward()
    assert torch.isfinite(p.grad).all()


def test_config_defaults_are_the_paper_values_and_typos_raise():
    cfg = PO4NCPAConfig()
    assert (cfg.ensemble_size, cfg.dynamics_iterations, cfg.policy_iterations) == (5, 8, 5)
    assert (cfg.batch_size, cfg.horizon_min, cfg.horizon_max) == (64, 2, 7)
    assert cfg.warmup_action_std == 0.2 and cfg.warmup_episodes == 4000
    assert cfg.device == "auto"
    with pytest.raises(TypeError, match="no field"):
        cfg.replace(ensembel_size=3)
    with pytest.raises(ValueError):
        PO4NCPAConfig(horizon_min=5, horizon_max=2)
    with pytest.raises(Exception):
        cfg.ensemble_size = 3  # frozen
    assert PO4NCPAConfig.from_dict(cfg.to_dict()) == cfg
    # the additions for short budgets are off in the paper's configuration
    assert (cfg.disagreement_penalty, cfg.action_penalty, cfg.policy_start_recent) == (0, 0, None)
    assert (cfg.dyn_multiplicative, cfg.dyn_gate_channels) == (False, 0)
    assert not (cfg.policy_intensity_head or cfg.policy_demodulated_head or cfg.policy_twin_odd)
    assert PRESETS["paper"] == cfg and PRESETS["cpu-30min"] != cfg
    docs = PO4NCPAConfig.field_docs()
    assert set(docs) == set(cfg.to_dict()), "every field has a docstring"
    assert np.all([len(d) > 10 for d in docs.values()])


def test_per_member_inputs_match_shared_inputs(batch):
    """Member-wise roll-outs feed each member its own state; with equal inputs nothing changes."""
    images, prev, act = batch
    model = EnsembleDynamics(33, N, n_members=3, channels=(8, 16), hidden=32)
    shared = model(images, prev, act)
    per = model(images[:, None].expand(-1, 3, -1, -1, -1).contiguous(),
                prev[:, None].expand(-1, 3, -1), act[:, None].expand(-1, 3, -1))
    torch.testing.assert_close(per, shared, rtol=1e-5, atol=1e-5)
    # and member e really reads input e
    x = images[:, None].repeat(1, 3, 1, 1, 1)
    x[:, 1] = 0.0
    out = model(x, prev[:, None].expand(-1, 3, -1), act[:, None].expand(-1, 3, -1))
    torch.testing.assert_close(out[:, 0], shared[:, 0], rtol=1e-5, atol=1e-5)
    assert (out[:, 1] - shared[:, 1]).abs().max() > 1e-3



@pytest.mark.parametrize("size", [33, 32])
@pytest.mark.parametrize("joint_layers,multiplicative,gate", [(1, True, 0), (2, True, 0),
                                                              (2, False, 4), (2, True, 4),
                                                              (1, True, 3)])
def test_action_join_and_gate_variants_batched_equals_loop(size, joint_layers, multiplicative,
                                                           gate):
    torch.manual_seed(0)
    model = EnsembleDynamics(size, 7, n_members=3, channels=(4, 8), hidden=16,
                             joint_layers=joint_layers, multiplicative=multiplicative,
                             gate_channels=gate, gate_hidden=5)
    if gate:  # open the gate (it starts closed) so that the decoder path is compared too
        with torch.no_grad():
            model.g2_w.normal_()
            model.g2_b.normal_()
    x, a, b = torch.randn(4, 2, size, size), torch.randn(4, 7), torch.randn(4, 7)
    torch.testing.assert_close(model(x, a, b), model.forward_loop(x, a, b), rtol=1e-5, atol=1e-5)
    xe, ae, be = torch.randn(4, 3, 2, size, size), torch.randn(4, 3, 7), torch.randn(4, 3, 7)
    ref = torch.stack([model.forward_member(e, xe[:, e], ae[:, e], be[:, e]) for e in range(3)], 1)
    torch.testing.assert_close(model(xe, ae, be), ref, rtol=1e-5, atol=1e-5)


def test_gate_starts_closed_and_every_parameter_learns(batch):
    images, prev, act = batch
    model = EnsembleDynamics(33, N, n_members=2, channels=(8, 16), hidden=32, joint_layers=2,
                             multiplicative=True, gate_channels=4)
    # an untrained gated member predicts o_{t+1} = o_t: the skip alone
    torch.testing.assert_close(model(images, prev, act), images[:, :1].expand(-1, 2, -1, -1))
    with torch.no_grad():
        model.g2_w.normal_()
    images = images.clone().requires_grad_()
    act = act.clone().requires_grad_()
    model(images, prev, act).pow(2).sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert images.grad.abs().sum() > 0 and act.grad.abs().sum() > 0
