"""The differentiable copy of the optics in benchmarks/research/exact_model_policy.py."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from benchmarks.research.exact_model_policy import ExactModelTrainer, ExactOptics, main
from po4ncpa_agent import PO4NCPAConfig


@pytest.mark.parametrize("env_id", ["NCPA-StaticSI-v0", "NCPA-StaticPC-v0"])
def test_exact_optics_reproduce_the_env(env_id):
    env = gym.make(env_id)
    optics = ExactOptics(env)
    actions = np.random.default_rng(0).normal(0, 0.3, (2, 55)).astype(np.float32)
    screen = optics.screens([11])
    env.reset(seed=11)
    dm = torch.zeros(1, 55)
    for action in actions:
        obs, reward, _, _, info = env.step(action)
        dm = optics.step_dm(dm, torch.as_tensor(action)[None])
        o, strehl = optics.observe(screen, dm)
        np.testing.assert_allclose(o[0].numpy(), obs["images"][0], atol=2e-3)
        assert float(strehl[0]) == pytest.approx(info["strehl"], rel=1e-5)
        assert float(env.unwrapped.reward_fn(o)[0]) == pytest.approx(reward, rel=1e-3)


def test_exact_optics_refuse_dynamic_and_noisy_envs():
    with pytest.raises(ValueError, match="static, noiseless"):
        ExactOptics(gym.make("NCPA-DynamicSI-v0"))
    with pytest.raises(ValueError, match="static, noiseless"):
        ExactOptics(gym.make("NCPA-StaticSI-v0", noise=True))


@pytest.mark.training
def test_policy_learns_through_the_exact_optics():
    torch.manual_seed(0)
    trainer = ExactModelTrainer(gym.make("NCPA-StaticSI-v0"),
                                PO4NCPAConfig(lr_policy=1e-3, batch_size=16), bank_size=200)
    losses = [trainer.update() for _ in range(150)]
    assert np.isfinite(losses).all()
    assert np.mean(losses[-30:]) < 0.9 * np.mean(losses[:30])  # measured: 6.5 -> 5.3
    strehl, reward = trainer.evaluate(trainer.optics.screens([1_000_000, 1_000_001]))
    assert 0.0 < strehl <= 1.0 and reward < 0.0


@pytest.mark.training
def test_the_twin_odd_policy_learns_behind_the_perfect_coronagraph_where_the_paper_one_does_not():
    """Behind PC the paper's update chases the noise of the command's constant part (its loss
    does not fall); the policy made odd under the sign twin learns. Measured, 150 steps at the
    paper's batch of 64: 3.21 -> 3.22 against 3.22 -> 2.87 (seed 0), 3.14 -> 3.19 against
    3.14 -> 2.79 (seed 1)."""
    env = gym.make("NCPA-StaticPC-v0")

    def loss_ratio(twin_odd: bool) -> float:
        trainer = ExactModelTrainer(env, PO4NCPAConfig(lr_policy=1e-3, policy_twin_odd=twin_odd),
                                    bank_size=500)
        losses = [trainer.update() for _ in range(150)]
        assert np.isfinite(losses).all()
        return np.mean(losses[-30:]) / np.mean(losses[:30])

    assert loss_ratio(twin_odd=False) > 0.97  # measured 1.00 / 1.02
    assert loss_ratio(twin_odd=True) < 0.95  # measured 0.89 / 0.89


def test_the_twin_odd_policy_is_odd_under_the_sign_twin():
    env = gym.make("NCPA-StaticPC-v0")
    optics = ExactOptics(env)
    trainer = ExactModelTrainer(env, PO4NCPAConfig(batch_size=4, policy_twin_odd=True), bank_size=8)
    screen, dm = optics.screens([5, 6]), torch.randn(2, 55) * 30
    prev = torch.randn(2, 55) * 0.1
    o, _ = optics.observe(screen, dm)
    o_twin, _ = optics.observe(-screen, -dm)  # the aberration -phi: the frame rotated by 180 deg
    torch.testing.assert_close(o_twin, o.flip(-2, -1), atol=1e-6, rtol=0)
    with torch.no_grad():  # a trained-looking policy: the output layer no longer near zero
        trainer.policy.out.weight.normal_(0, 0.1)
        trainer.policy.out.bias.normal_(0, 0.1)
        command = trainer.policy(torch.stack([o, o], 1), prev)
        twin = trainer.policy(torch.stack([o_twin, o_twin], 1), -prev)
    torch.testing.assert_close(twin, -command, atol=1e-6, rtol=0)
    assert command.abs().max() > 1e-2
    paper = ExactModelTrainer(env, PO4NCPAConfig(batch_size=4), bank_size=8).policy
    assert not paper.twin_odd and not PO4NCPAConfig().policy_twin_odd  # the paper's: off


def test_the_probe_option_sets_a_known_alternating_probe_on_every_mode():
    env = gym.make("NCPA-StaticPC-v0")
    trainer = ExactModelTrainer(env, PO4NCPAConfig(batch_size=4), bank_size=8, probe=0.02)
    probe = trainer.policy.probe
    assert torch.allclose(probe.abs(), torch.full_like(probe, 0.02))
    paper = ExactModelTrainer(env, PO4NCPAConfig(batch_size=4), bank_size=8)
    assert not paper.policy.probe.any()  # the paper's policy: none
    with pytest.raises(SystemExit):
        main(["--env", "NCPA-StaticPC-v0", "--probe", "0.9"])
