"""Small evaluation helpers used by the agent, its CLI and its benchmark (static protocol).

``run_episodes`` plays ``episodes`` seeded episodes with any controller ``act(obs, info, env)``
and reports the paper's static-protocol figure: the Strehl ratio of the LAST step of each
episode, averaged over episodes. Two reference controllers come with it:

* :func:`open_loop_action` - the zero command;
* :func:`fitting_action` - the oracle that puts the DM on the true NCPA coefficients of the next
  frame (``env.unwrapped.peek_next_ncpa_coeffs()``), i.e. the fitting error.

The project's full evaluation harness lives in ``baselines``/``benchmarks``; this module only
depends on the env contract.
"""

from __future__ import annotations

from typing import Any, Callable

import gymnasium as gym
import numpy as np

Act = Callable[[dict[str, np.ndarray], dict[str, Any], gym.Env], np.ndarray]


def open_loop_action(obs: dict[str, np.ndarray], info: dict[str, Any], env: gym.Env) -> np.ndarray:
    return np.zeros(env.action_space.shape, np.float32)


def fitting_action(obs: dict[str, np.ndarray], info: dict[str, Any], env: gym.Env) -> np.ndarray:
    """Command that moves the DM onto the NCPA coefficients the next frame will see."""
    u = env.unwrapped
    target = np.asarray(u.peek_next_ncpa_coeffs(), np.float64)
    dm = np.asarray(info["dm_coeffs"], np.float64)
    return np.clip((target - dm) / np.asarray(u.z_max, np.float64), -1.0, 1.0).astype(np.float32)


def run_episodes(env: gym.Env | str, act: Act, episodes: int, seed: int = 1_000_000,
                 env_kwargs: dict[str, Any] | None = None) -> dict[str, Any]:
    """Play ``episodes`` episodes (reset seeds ``seed + i``) and summarise them."""
    own = isinstance(env, str)
    if own:
        env = gym.make(env, **(env_kwargs or {}))
    last_strehl, rewards, traces = [], [], []
    try:
        for i in range(episodes):
            obs, info = env.reset(seed=seed + i)
            total, trace = 0.0, []
            while True:
                obs, reward, terminated, truncated, info = env.step(act(obs, info, env))
                total += float(reward)
                trace.append(float(info.get("strehl", np.nan)))
                if terminated or truncated:
                    break
            last_strehl.append(trace[-1])
            rewards.append(total)
            traces.append(trace)
    finally:
        if own:
            env.close()
    ls = np.asarray(last_strehl)
    width = max(len(t) for t in traces)
    padded = np.full((len(traces), width), np.nan)
    for i, t in enumerate(traces):
        padded[i, : len(t)] = t
    return {
        "episodes": int(episodes),
        "strehl_last_mean": float(np.mean(ls)),
        "strehl_last_median": float(np.median(ls)),
        "strehl_last_min": float(np.min(ls)),
        "strehl_last_max": float(np.max(ls)),
        "episode_reward_mean": float(np.mean(rewards)),
        "strehl_last": ls,
        "strehl_trace_mean": np.nanmean(padded, axis=0),
    }
