"""Stable-Baselines3 agents: the features extractor, a short training run per env family, the
harness on their ``predict``, and the ``ncpa-sb3`` command in a subprocess (tiny budgets)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401
from ncpa_gym.evaluation import EvaluationResult, evaluate, make_eval_env
from baselines.interface import Agent, SavableAgent
from benchmarks.registry import make_agent
from baselines.sb3 import HYPERPARAMS, NCPAFeaturesExtractor, TrainConfig, make_model, make_vec_env, train

torch.set_num_threads(1)

TINY = {
    "ppo": dict(n_steps=32, batch_size=32, n_epochs=1),
    "a2c": dict(n_steps=8),
    "sac": dict(learning_starts=64, batch_size=16, buffer_size=500),
    "td3": dict(learning_starts=64, batch_size=16, buffer_size=500),
    "ddpg": dict(learning_starts=64, batch_size=16, buffer_size=500),
}


def test_features_extractor_shapes_and_gradients():
    env = gym.make("NCPA-StaticSI-v0")
    ext = NCPAFeaturesExtractor(env.observation_space, features_dim=64)
    obs, _ = env.reset(seed=0)
    batch = {k: torch.as_tensor(np.stack([v, v, v])) for k, v in obs.items()}
    out = ext(batch)
    assert out.shape == (3, 64) and torch.isfinite(out).all()
    out.sum().backward()
    assert all(p.grad is not None for p in ext.parameters())
    with pytest.raises(ValueError):
        NCPAFeaturesExtractor(gym.spaces.Box(-1, 1, (3,)))


@pytest.mark.training
@pytest.mark.parametrize(
    "algo,env_id",
    [
        ("ppo", "NCPA-StaticSI-v0"),
        ("sac", "NCPA-DynamicPC-v0"),
        ("td3", "NCPA-StaticVVC-v0"),
        ("a2c", "NCPA-DynamicSI-v0"),
        ("ddpg", "NCPA-StaticPC-v0"),
    ],
)
def test_sb3_trains_and_passes_through_the_harness(algo, env_id):
    n_envs = 2 if algo in ("ppo", "a2c") else 1
    steps = 96 if "VVC" in env_id else (256 if n_envs > 1 else 160)
    venv = make_vec_env(env_id, n_envs=n_envs, seed=0)
    model = make_model(algo, venv, seed=0, **TINY[algo])
    model.learn(steps)
    assert model.num_timesteps >= steps
    assert isinstance(model, Agent) and isinstance(model, SavableAgent)
    venv.close()
    env = make_eval_env(env_id, n_steps=6)
    res = evaluate(model, env, n_episodes=None if "Dynamic" in env_id else 2, n_steps=6, discard=2,
                   progress=False)
    assert np.isfinite(res.strehl_mean) and 0 < res.strehl_mean <= 1.0 + 1e-6
    assert EvaluationResult.from_json(res.to_json()) == res


def test_hyperparams_are_complete():
    for algo, params in HYPERPARAMS.items():
        assert params["policy_kwargs"]["features_extractor_class"] is NCPAFeaturesExtractor
        assert params["gamma"] < 1


@pytest.mark.training
def test_train_writes_logs_checkpoints_and_loads(tmp_path):
    logdir = str(tmp_path / "ppo")
    cfg = TrainConfig(env_id="NCPA-StaticSI-v0", algo="ppo", timesteps=64, logdir=logdir, n_envs=2,
                      checkpoint_freq=32, hyperparams=TINY["ppo"], progress_bar=False)
    train(cfg)
    assert os.path.exists(os.path.join(logdir, "final_model.zip"))
    assert os.listdir(os.path.join(logdir, "checkpoints"))
    assert os.listdir(os.path.join(logdir, "tb"))
    summary = json.load(open(os.path.join(logdir, "train_summary.json")))
    assert summary["timesteps_done"] >= 64
    env = gym.make("NCPA-StaticSI-v0")
    agent = make_agent(f"ppo:{logdir}/final_model.zip", env)
    obs, _ = env.reset(seed=0)
    action, _ = agent.predict(obs, deterministic=True)
    assert action.shape == env.action_space.shape


@pytest.mark.training
def test_cli_train_and_evaluate(tmp_path):
    logdir = str(tmp_path / "cli")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "baselines.sb3_cli"]
    subprocess.run(cmd + ["train", "--env", "NCPA-StaticSI-v0", "--algo", "ppo", "--timesteps", "64",
                          "--logdir", logdir, "--n-envs", "2", "--num-workers", "2", "--threads", "1",
                          "--no-progress", "--hp", "n_steps=32", "batch_size=32", "n_epochs=1"],
                   check=True, env=env, capture_output=True, timeout=300)
    with open(f"{logdir}/config.json") as f:  # the batched physics ran over two worker processes
        assert json.load(f)["config"]["num_workers"] == 2
    out_json = str(tmp_path / "eval.json")
    proc = subprocess.run(cmd + ["evaluate", "--algo", "ppo", "--checkpoint", f"{logdir}/final_model.zip",
                                 "--env", "NCPA-StaticSI-v0", "--episodes", "2", "--steps", "4",
                                 "--json", out_json, "--no-progress", "--threads", "1"],
                          check=True, env=env, capture_output=True, text=True, timeout=300)
    assert "Strehl" in proc.stdout
    res = EvaluationResult.from_json(out_json)
    assert res.n_episodes == 2 and res.n_steps == 4
    bad = subprocess.run(cmd + ["train", "--env", "NCPA-StaticSI-v0", "--algo", "dqn", "--timesteps", "1",
                                "--logdir", logdir], env=env, capture_output=True, timeout=300)
    assert bad.returncode != 0


def test_subproc_and_workers_are_exclusive():
    with pytest.raises(ValueError, match="choose one"):
        make_vec_env("NCPA-StaticSI-v0", n_envs=2, subproc=True, num_workers=2)
