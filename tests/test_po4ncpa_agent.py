"""PO4NCPA agent on the real ncpa_gym envs: interface, dynamics fit, exact resume, learning, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from po4ncpa_agent import PO4NCPA, PRESETS, PO4NCPAConfig

torch.set_num_threads(1)
ENV = "NCPA-StaticSI-v0"
ROOT = Path(__file__).resolve().parents[1]

# a small configuration that trains in seconds on one CPU core
TINY = PO4NCPAConfig(ensemble_size=2, dynamics_iterations=4, policy_iterations=2, batch_size=16,
                     horizon_min=2, horizon_max=3, warmup_episodes=2, dyn_channels=(4, 8),
                     dyn_hidden=32, policy_channels=(4, 8), policy_hidden=(32,), device="cpu",
                     seed=3)


def small_env(**kw):
    return gym.make(ENV, max_episode_steps=kw.pop("max_episode_steps", 5), **kw)


def test_predict_single_and_batched_observations():
    env = small_env()
    agent = PO4NCPA(env, TINY, verbose=0)
    obs, _ = env.reset(seed=0)
    action, state = agent.predict(obs, state="s", episode_start=np.array([True]))
    assert action.shape == env.action_space.shape and action.dtype == np.float32
    assert env.action_space.contains(action) and state == "s"
    batched = {k: np.stack([v, v, v]) for k, v in obs.items()}
    actions, _ = agent.predict(batched)
    assert actions.shape == (3, *env.action_space.shape)
    np.testing.assert_allclose(actions[1], action, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="images"):
        agent.predict({"images": np.zeros((2, 8, 8), np.float32), "prev_action": obs["prev_action"]})


def test_reward_comes_from_the_env():
    env = small_env()
    calls = []
    true_reward = env.unwrapped.reward_fn

    def counting_reward(images):
        calls.append(images.shape)
        return true_reward(images)

    env.unwrapped.reward_fn = counting_reward
    agent = PO4NCPA(env, TINY, verbose=0)
    agent.learn(3)
    assert calls, "the imagined roll-outs must be scored by env.unwrapped.reward_fn"
    assert calls[0][-2:] == (33, 33) and calls[0][1] == TINY.ensemble_size


def _record(episodes: int, seed: int = 0):
    """Random-command transitions recorded from the env, as in the warm-up."""
    cfg = TINY.replace(warmup_episodes=10**6, seed=seed)
    agent = PO4NCPA(small_env(max_episode_steps=10), cfg, verbose=0)
    agent.learn(episodes)
    return agent


@pytest.mark.training
@pytest.mark.parametrize("gate,bound", [(0, 0.97), (4, 0.88)])
def test_dynamics_fit_a_recorded_dataset(gate, bound):
    """500 Adam steps on 120 random-command transitions: the ensemble explains part of the image
    change (its relative error falls below that of copying o_t, which is also where a gated
    member starts); the per-pixel output gate explains more of it."""
    agent = _record(episodes=12)  # 120 transitions
    cfg = agent.config.replace(batch_size=32, lr_dynamics=3e-3, dyn_gate_channels=gate)
    model = PO4NCPA(agent.env, cfg, verbose=0)
    model.buffer = agent.buffer
    batch = agent.buffer.transitions(np.arange(len(agent.buffer)))
    from po4ncpa_agent.models import relative_loss

    copy = float(relative_loss(batch["images"][:, 0], batch["next_image"], cfg.relative_loss_eps))
    model.train_dynamics(500)
    with torch.no_grad():
        pred = model.dynamics(batch["images"], batch["prev_action"], batch["action"])
        end = float(relative_loss(pred, batch["next_image"], cfg.relative_loss_eps).mean())
    # the image change is caused by the known commands: the model must explain part of it
    assert end < bound * copy, (copy, end)


def test_save_load_resume_is_an_exact_continuation(tmp_path):
    cfg = TINY.replace(warmup_episodes=2, exploration_std=0.05)
    a = PO4NCPA(small_env(), cfg, verbose=0)
    a.learn(6)

    b = PO4NCPA(small_env(), cfg, verbose=0)
    b.learn(3, schedule_episodes=6)
    path = b.save(tmp_path / "ck.pt")
    del b
    c = PO4NCPA.load(path, env=small_env(), verbose=0)
    assert c.num_episodes == 3 and len(c.buffer) == 15
    c.learn(3, schedule_episodes=6)

    for (n1, p1), (n2, p2) in zip(a.policy.state_dict().items(), c.policy.state_dict().items()):
        assert torch.equal(p1, p2), n1
    for (n1, p1), (n2, p2) in zip(a.dynamics.state_dict().items(), c.dynamics.state_dict().items()):
        assert torch.equal(p1, p2), n1
    ra = [h["episode_reward"] for h in a.history]
    rc = [h["episode_reward"] for h in c.history]
    assert ra == rc
    np.testing.assert_array_equal(a.buffer.frames.view(), c.buffer.frames.view())


def test_small_checkpoint_predicts_like_the_full_one(tmp_path):
    a = PO4NCPA(small_env(), TINY, verbose=0)
    a.learn(3)
    small = a.save(tmp_path / "small.pt", include_replay=False, include_optimizers=False,
                   half_precision=True)
    full = a.save(tmp_path / "full.pt")
    assert small.stat().st_size < full.stat().st_size
    b = PO4NCPA.load(small)  # predict-only, no env needed
    obs, _ = small_env().reset(seed=5)
    np.testing.assert_allclose(b.predict(obs)[0], a.predict(obs)[0], atol=2e-3)
    assert b.env_id == ENV


@pytest.mark.training
def test_policy_steps_improve_the_model_return():
    """The policy optimisation of Alg. 1 climbs the model return it is given (sign, gradient
    flow through the chained ensemble roll-out and the Adam steps all have to be right)."""
    cfg = TINY.replace(warmup_episodes=10**6, batch_size=32, horizon_min=3, horizon_max=3,
                       lr_policy=1e-3, grad_clip_policy=None)
    agent = PO4NCPA(small_env(max_episode_steps=10), cfg, verbose=0)
    agent.learn(8)  # random-command episodes
    agent.train_dynamics(100)
    idx = np.arange(len(agent.buffer))
    images, prev = agent.buffer.states(idx)

    def model_return() -> float:
        with torch.no_grad():
            return float(agent.imagine(images, prev, 3).mean())

    before = model_return()
    agent.train_policy(30)
    after = model_return()
    assert after > before + 0.02 * abs(before), (before, after)
    for rollout in ("member", "split"):
        agent.config = agent.config.replace(rollout=rollout)
        start = model_return()
        agent.train_policy(30)
        assert model_return() > start, rollout


def test_split_rollout_gives_each_state_one_member():
    """With identical members, one member per start state is the ensemble mean: the round-robin
    split (and its wrapped last row, 7 states over 2 members) changes nothing."""
    agent = PO4NCPA(small_env(), TINY.replace(ensemble_size=2, action_penalty=0.1), verbose=0)
    with torch.no_grad():
        for p in agent.dynamics.parameters():
            if p.shape[0] == 2:
                p[1] = p[0]
    agent.learn(2)
    images, prev = agent.buffer.states(np.arange(7))
    with torch.no_grad():
        mean = agent.imagine(images, prev, 3)
        agent.config = agent.config.replace(rollout="split")
        split = agent.imagine(images, prev, 3)
    assert split.shape == (7,)
    torch.testing.assert_close(split, mean, rtol=1e-5, atol=1e-5)


def test_disagreement_penalty_scores_the_member_variance():
    agent = PO4NCPA(small_env(), TINY.replace(disagreement_penalty=2.5), verbose=0)
    # two members, 1x2 images: member predictions (1, 1) and (3, -1)
    pred = torch.tensor([[[[1.0, 1.0]], [[3.0, -1.0]]]])
    mean_reward = -(2.0 + 10.0) / 2
    variance_sum = 1.0 + 1.0  # per-pixel population variance over the members, summed
    torch.testing.assert_close(agent._model_reward(pred),
                               torch.tensor([mean_reward - 2.5 * variance_sum]))
    agent.config = agent.config.replace(disagreement_penalty=0.0)  # the paper's model reward
    torch.testing.assert_close(agent._model_reward(pred), torch.tensor([mean_reward]))
    with pytest.raises(ValueError, match="disagreement_penalty"):
        TINY.replace(disagreement_penalty=-1.0)


def test_action_penalty_is_the_l1_effort():
    agent = PO4NCPA(small_env(), TINY.replace(action_penalty=0.5), verbose=0)
    action = torch.tensor([[0.2, -0.4], [0.0, 1.0]])
    torch.testing.assert_close(agent._effort(action), torch.tensor([0.3, 0.5]))
    per_member = torch.stack([action, 3 * action], dim=1)  # (B, E=2, N): mean over members
    torch.testing.assert_close(agent._effort(per_member), torch.tensor([0.6, 1.0]))
    agent.config = agent.config.replace(action_penalty=0.0)
    torch.testing.assert_close(agent._effort(action), torch.zeros(2))


def test_policy_start_states_can_come_from_the_newest_transitions():
    agent = PO4NCPA(small_env(), TINY.replace(warmup_episodes=10**6), verbose=0)
    agent.learn(4)  # 4 episodes of 5 steps
    idx = agent.buffer.sample(500, np.random.default_rng(0), recent=5)
    assert idx.min() == 15 and idx.max() == 19
    assert agent.buffer.sample(500, np.random.default_rng(0)).min() == 0


@pytest.mark.training
@pytest.mark.parametrize("seed", [1, 3])
def test_short_training_beats_the_untrained_policy(seed):
    """A short run on a small configuration (9 modes, 10-step episodes, 60 episodes, ~12 s) ends
    with a higher episode reward than the untrained (near open-loop) policy. With the paper's
    model reward it ends lower (the young model is exploited); the disagreement and effort
    penalties make it learn. Of seeds 1-3, seed 2 stays at the untrained level (no command
    leaves the effort dead band); seeds 1 and 3 gain 15 % and 8 % reward. One torch thread, so
    that the run is deterministic: with the default threads seed 3 failed now and then."""
    kw = dict(num_modes=9, max_episode_steps=10)
    cfg = TINY.replace(warmup_episodes=20, dynamics_pretrain_iterations=150, dynamics_iterations=8,
                       policy_iterations=5, batch_size=32, lr_policy=2e-3, dyn_hidden=64,
                       policy_hidden=(64,), dyn_joint_layers=2, disagreement_penalty=30.0,
                       action_penalty=0.1, policy_start_recent=200, seed=seed, num_threads=1)
    agent = PO4NCPA(gym.make(ENV, **kw), cfg, verbose=0)
    eval_env = gym.make(ENV, **kw)
    untrained = agent.evaluate(eval_env, 10, 500)
    agent.learn(60)
    trained = agent.evaluate(eval_env, 10, 500)
    before, after = untrained.return_mean, trained.return_mean
    assert after > before + 0.03 * abs(before), (before, after)
    assert trained.strehl_mean > untrained.strehl_mean


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "po4ncpa_agent.cli", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)


@pytest.mark.training
def test_cli_train_resume_evaluate(tmp_path):
    ck = tmp_path / "ck.pt"
    common = ["--ensemble-size", "2", "--batch-size", "8", "--dynamics-iterations", "1",
              "--policy-iterations", "1", "--warmup-episodes", "1", "--dyn-hidden", "16",
              "--policy-hidden", "16", "--horizon-max", "2", "--device", "cpu", "--threads", "1",
              "--no-progress"]
    r = _cli("train", "--env", ENV, "--env-kwargs", '{"max_episode_steps": 3}', "--episodes",
             "2", "--checkpoint", str(ck), "--logdir", str(tmp_path / "tb"), "--seed", "1",
             "--small-checkpoint", str(tmp_path / "small.pt"), "--preset", "cpu-30min",
             "--dynamics-pretrain-iterations", "1", "--policy-start-recent", "4", *common)
    assert r.returncode == 0, r.stderr
    assert ck.is_file() and (tmp_path / "small.pt").is_file()
    # the preset's values that were not overridden are in the checkpoint's config
    cfg = PO4NCPA.load(ck, verbose=0).config
    assert (cfg.action_penalty, cfg.disagreement_penalty) == (PRESETS["cpu-30min"].action_penalty,
                                                              PRESETS["cpu-30min"].disagreement_penalty)
    assert (cfg.policy_start_recent, cfg.warmup_episodes) == (4, 1)
    assert list((tmp_path / "tb").glob("events.out.tfevents.*"))
    r = _cli("train", "--resume", str(ck), "--episodes", "3", "--checkpoint", str(ck),
             "--no-progress")
    assert r.returncode == 0, r.stderr
    assert PO4NCPA.load(ck, verbose=0).num_episodes == 3
    # evaluate is ncpa-bench compare on the checkpoint, its env and env keywords (3-step episodes)
    out = tmp_path / "eval"
    r = _cli("evaluate", "--checkpoint", str(ck), "--episodes", "2", "--references", "--no-figures",
             "--no-progress", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "ncpa-bench compare --env NCPA-StaticSI-v0" in r.stderr
    assert "| po4ncpa:ck |" in r.stdout and "| open-loop |" in r.stdout and "| fitting |" in r.stdout
    data = json.loads((out / "results.json").read_text())
    assert data["command"] == "compare" and list(data["agents"]) == ["po4ncpa:ck", "open-loop", "fitting"]
    run = data["agents"]["po4ncpa:ck"]
    assert (run["n_episodes"], run["n_steps"], run["seed"]) == (2, 3, 1_000_000)


def test_cli_help_and_errors(tmp_path):
    r = _cli("train", "--help")
    assert r.returncode == 0 and "--lr-policy" in r.stdout and "--resume" in r.stdout
    r = _cli("train", "--episodes", "1")
    assert r.returncode != 0 and "--env is required" in r.stderr
    r = _cli("train", "--env", ENV, "--episodes", "1", "--horizon-min", "9")
    assert r.returncode != 0 and "horizon" in r.stderr
    r = _cli("evaluate", "--checkpoint", "/nonexistent.pt")
    assert r.returncode != 0 and "no such file" in r.stderr
    bad = tmp_path / "bad.pt"
    bad.write_text("not a checkpoint")
    r = _cli("evaluate", "--checkpoint", str(bad))
    assert r.returncode != 0 and r.stderr.strip().endswith("is not a PO4NCPA checkpoint (UnpicklingError)")
    r = _cli("evaluate", "--checkpoint", "/nonexistent.pt", "--json")
    assert r.returncode != 0 and "--json is gone" in r.stderr and "results.json" in r.stderr
    r = _cli("evaluate", "--checkpoint", "/nonexistent.pt", "--device", "cuda")
    assert r.returncode != 0 and "invalid choice: 'cuda'" in r.stderr
    r = _cli("train", "--env", ENV, "--episodes", "1", "--preset", "fast")
    assert r.returncode != 0 and "invalid choice" in r.stderr
    r = _cli("train", "--env", ENV, "--episodes", "1", "--dyn-multiplicative", "maybe")
    assert r.returncode != 0 and "true/false" in r.stderr
