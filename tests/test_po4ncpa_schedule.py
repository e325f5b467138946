"""The paper's continuing schedule on the dynamic envs: a flat DM at reset for the first
``flatten_dm_fraction`` of training (of the episodes, or of the time limit), then every episode
continues where the last one ended."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from po4ncpa_agent import PO4NCPA, PO4NCPAConfig

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
TINY = PO4NCPAConfig(ensemble_size=2, dynamics_iterations=2, policy_iterations=1, batch_size=8,
                     horizon_min=2, horizon_max=2, warmup_episodes=2, dyn_channels=(4, 8),
                     dyn_hidden=16, policy_channels=(4, 8), policy_hidden=(16,), device="cpu",
                     seed=5)


class ResetLog(gym.Wrapper):
    """Records what each reset was asked, and the DM at each reset and at each episode's end."""

    def __init__(self, env):
        super().__init__(env)
        self.resets: list[dict] = []

    def reset(self, *, seed=None, options=None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.resets.append({"flatten": (options or {}).get("flatten_dm", True),
                            "dm_at_reset": np.array(info["dm_coeffs"]),
                            "prev_action": np.array(obs["prev_action"]), "dm_at_end": None})
        return obs, info

    def step(self, action):
        out = self.env.step(action)
        self.resets[-1]["dm_at_end"] = np.array(out[4]["dm_coeffs"])
        return out


def dynamic_env(steps: int = 3):
    return ResetLog(gym.make("NCPA-DynamicSI-v0", max_episode_steps=steps))


@pytest.mark.training
def test_episode_schedule_flattens_then_continues():
    env = dynamic_env()
    agent = PO4NCPA(env, TINY.replace(exploration_std=0.3), verbose=0)
    agent.learn(10)  # flatten_dm_fraction 0.8 of 10 episodes
    flags = [r["flatten"] for r in env.resets]
    assert flags == [True] * 8 + [False] * 2
    assert [h["flatten_dm"] for h in agent.history] == [1.0] * 8 + [0.0] * 2
    for prev, cur in zip(env.resets, env.resets[1:]):
        if cur["flatten"]:
            assert not cur["dm_at_reset"].any() and not cur["prev_action"].any()
        else:  # the DM the last episode ended with is where the next one starts
            assert np.abs(prev["dm_at_end"]).max() > 0
            np.testing.assert_allclose(cur["dm_at_reset"], prev["dm_at_end"])


@pytest.mark.training
def test_time_limit_switches_at_the_fraction_of_the_time_budget(tmp_path):
    """Under a time limit the episode target is out of reach: the switch comes at 80 % of the
    time, training stops at the limit, and a resumed run keeps the time already trained."""
    limit = 6.0
    env = dynamic_env()
    agent = PO4NCPA(env, TINY, verbose=0)
    agent.learn(10**6, time_limit=limit)
    flags = [h["flatten_dm"] for h in agent.history]
    switch = flags.index(0.0)
    assert 0 < switch and set(flags[switch:]) == {0.0} and set(flags[:switch]) == {1.0}
    ends = [h["train_seconds"] for h in agent.history]
    episode = max(np.diff([0.0] + ends))
    # the last flat episode started before 0.8 * limit, the first continuing one after it
    start_last_flat = ends[switch - 2] if switch >= 2 else 0.0
    assert start_last_flat < 0.8 * limit <= ends[switch - 1] + 0.05
    assert limit <= agent.train_seconds < limit + episode + 0.5
    assert agent.schedule_seconds == limit
    assert [r["flatten"] for r in env.resets] == [f == 1.0 for f in flags]

    path = agent.save(tmp_path / "ck.pt")
    resumed = PO4NCPA.load(path, env=dynamic_env(), verbose=0)
    assert resumed.train_seconds == agent.train_seconds and resumed.schedule_seconds == limit
    # a further 1 s: the schedule now refers to T + 1 s (T >= 6 s trained), 80 % of which is past
    resumed.learn(10**6, time_limit=1.0)
    assert resumed.schedule_seconds == agent.train_seconds + 1.0
    # (the fresh env's first episode starts flat: its screen and DM are not in the checkpoint)
    new = [h["flatten_dm"] for h in resumed.history[len(flags):]]
    assert len(new) >= 2 and new == [1.0] + [0.0] * (len(new) - 1)


@pytest.mark.training
def test_cli_time_limit_runs_the_continuing_schedule(tmp_path):
    ck = tmp_path / "dyn.pt"
    cmd = [sys.executable, "-m", "po4ncpa_agent.cli", "train", "--env", "NCPA-DynamicSI-v0",
           "--env-kwargs", '{"max_episode_steps": 3}', "--episodes", "1000000",
           "--time-limit", "0.1", "--threads", "1", "--no-progress", "--checkpoint", str(ck),
           "--warmup-episodes", "2", "--ensemble-size", "2", "--dynamics-iterations", "2",
           "--policy-iterations", "1", "--batch-size", "8", "--dyn-hidden", "16",
           "--policy-hidden", "16", "--horizon-max", "2"]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    agent = PO4NCPA.load(ck, verbose=0)
    flags = [h["flatten_dm"] for h in agent.history]
    assert flags[0] == 1.0 and flags[-1] == 0.0, flags
    assert 6.0 <= agent.train_seconds and agent.schedule_seconds == 6.0


@pytest.mark.training
def test_learning_curve_marks_the_switch_and_plots_the_coronagraphic_light(tmp_path):
    from PIL import Image

    from po4ncpa_agent.cli import main

    agent = PO4NCPA(gym.make("NCPA-DynamicPC-v0", max_episode_steps=3), TINY, verbose=0)
    agent.learn(5)
    assert [h["flatten_dm"] for h in agent.history] == [1.0] * 4 + [0.0]
    assert all(np.isfinite(h["coronagraphic_light_last"]) for h in agent.history)
    ck = agent.save(tmp_path / "pc.pt")
    sizes = {}
    for name, extra in (("pc", ["--light-reference", "fitting-delay=0.00217"]), ("bad", None)):
        out = tmp_path / f"{name}.png"
        if extra is None:  # a malformed reference is refused
            with np.testing.assert_raises(SystemExit):
                main(["plot", "--checkpoint", str(ck), "--out", str(out),
                      "--light-reference", "fitting-delay"])
            continue
        assert main(["plot", "--checkpoint", str(ck), "--out", str(out), *extra]) == 0
        sizes[name] = Image.open(out).size
    si = PO4NCPA(gym.make("NCPA-DynamicSI-v0", max_episode_steps=3), TINY, verbose=0)
    si.learn(3)
    out = tmp_path / "si.png"
    assert main(["plot", "--checkpoint", str(si.save(tmp_path / "si.pt")), "--out", str(out)]) == 0
    # three panels (reward, Strehl, coronagraphic light) on PC, two on SI
    assert sizes["pc"][1] > 1.3 * Image.open(out).size[1]
