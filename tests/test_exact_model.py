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


def test_the_probe_option_sets_a_known_alternating_probe_on_every_mode():
    env = gym.make("NCPA-StaticPC-v0")
    trainer = ExactModelTrainer(env, PO4NCPAConfig(batch_size=4), bank_size=8, probe=0.02)
    probe = trainer.policy.probe
    assert torch.allclose(probe.abs(), torch.full_like(probe, 0.02))
    paper = ExactModelTrainer(env, PO4NCPAConfig(batch_size=4), bank_size=8)
    assert not paper.policy.probe.any()  # the paper's policy: none
    with pytest.raises(SystemExit):
        main(["--env", "NCPA-StaticPC-v0", "--probe", "0.9"])
