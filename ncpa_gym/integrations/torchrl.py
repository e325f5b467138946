"""TorchRL envs on the NCPA core: ``GymEnv`` for one env, ``GymWrapper`` around the native batch.

    from ncpa_gym.integrations.torchrl import make_torchrl_env
    env = make_torchrl_env("NCPA-DynamicSI-v0", num_envs=64)   # batch_size [64], one physics batch
    rollout = env.rollout(100, break_when_any_done=False)

TorchRL's own ``GymEnv(id, num_envs=n)`` works too, but it runs ``n`` single envs in Gymnasium's
``AsyncVectorEnv`` subprocesses; this helper wraps :class:`~ncpa_gym.NCPAVectorEnv` with
``autoreset_mode=DISABLED``, the mode TorchRL prefers (it resets ended sub-envs itself through
``reset_mask``), so ``("next", ...)`` holds the true last observation of every episode.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
from gymnasium.vector import AutoresetMode
from torchrl.envs import GymEnv, GymWrapper

__all__ = ["make_torchrl_env"]


def make_torchrl_env(env_id: str, num_envs: int | None = None, device: Any = None, **kwargs: Any):
    """A TorchRL env of ``env_id``: ``GymEnv(env_id)`` when ``num_envs`` is None, else
    ``GymWrapper`` around ``gymnasium.make_vec(env_id, num_envs, autoreset_mode=DISABLED)``.

    ``kwargs`` are env keywords (``max_episode_steps``, ``r0``, ``noise``, ...).
    """
    import ncpa_gym  # noqa: F401  (registers the ids)

    extra = {} if device is None else {"device": device}
    if num_envs is None:
        return GymEnv(env_id, **kwargs, **extra)
    venv = gym.make_vec(env_id, num_envs=num_envs, autoreset_mode=AutoresetMode.DISABLED, **kwargs)
    return GymWrapper(venv, **extra)
