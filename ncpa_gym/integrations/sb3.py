"""A Stable-Baselines3 ``VecEnv`` on the batched NCPA core (no Python env per worker).

    from ncpa_gym.integrations.sb3 import make_sb3_vec_env
    venv = make_sb3_vec_env("NCPA-StaticSI-v0", n_envs=16, seed=0)   # VecMonitor(NCPASB3VecEnv)
    model = stable_baselines3.PPO("MultiInputPolicy", venv)

Semantics are those of SB3's ``DummyVecEnv`` over ``Monitor``-wrapped envs: an ending sub-env is
reset within the same step, its last observation is in ``info["terminal_observation"]`` and
``info["TimeLimit.truncated"]`` tells a time limit from a termination; ``seed()`` and
``set_options()`` apply at the next ``reset()``; rewards are float32.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from stable_baselines3.common.vec_env import VecEnv, VecMonitor

from ..vector import NCPAVectorEnv

__all__ = ["NCPASB3VecEnv", "make_sb3_vec_env"]


class NCPASB3VecEnv(VecEnv):
    """SB3 ``VecEnv`` view of an :class:`~ncpa_gym.NCPAVectorEnv` (stepped with ``SAME_STEP`` autoreset).

    Args:
        venv: the native vector env; its ``autoreset_mode`` must be ``SAME_STEP``
            (``gymnasium.make_vec(id, num_envs=n, autoreset_mode="SAME_STEP")``).
    """

    def __init__(self, venv: NCPAVectorEnv):
        unwrapped = getattr(venv, "unwrapped", venv)
        if not isinstance(unwrapped, NCPAVectorEnv):
            raise TypeError(f"NCPASB3VecEnv wraps an NCPAVectorEnv, got {type(venv).__name__}")
        if unwrapped.autoreset_mode != AutoresetMode.SAME_STEP:
            raise ValueError("NCPASB3VecEnv needs autoreset_mode=SAME_STEP (SB3 resets within the step), "
                             f"got {unwrapped.autoreset_mode}")
        self.venv = venv
        super().__init__(venv.num_envs, venv.single_observation_space, venv.single_action_space)
        self._actions: np.ndarray | None = None
        self.reset_infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]

    # -- SB3 VecEnv API ---------------------------------------------------------------------
    def reset(self):
        options = self._options
        groups: dict[str, list[int]] = {}
        for i, opts in enumerate(options):
            groups.setdefault(repr(sorted((opts or {}).items())), []).append(i)
        obs = infos = None
        for members in groups.values():
            mask = np.zeros(self.num_envs, dtype=bool)
            mask[members] = True
            opts = dict(options[members[0]] or {})
            if len(groups) > 1:
                opts["reset_mask"] = mask
            obs, infos = self.venv.reset(seed=list(self._seeds), options=opts or None)
        self.reset_infos = self._split_infos(infos)
        self._reset_seeds()
        self._reset_options()
        return obs

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)

    def step_wait(self):
        obs, rewards, terminated, truncated, infos = self.venv.step(self._actions)
        dones = terminated | truncated
        per_env = self._split_infos(infos)
        if dones.any():
            final_obs = infos["final_obs"]
            final_info = self._split_infos(infos["final_info"])
            for i in np.flatnonzero(dones):
                self.reset_infos[i] = per_env[i]
                per_env[i] = final_info[i]
                per_env[i]["terminal_observation"] = final_obs[i]
                per_env[i]["TimeLimit.truncated"] = bool(truncated[i] and not terminated[i])
        for i in np.flatnonzero(~dones):
            per_env[i]["TimeLimit.truncated"] = False
        return obs, rewards.astype(np.float32), dones, per_env

    def close(self) -> None:
        self.venv.close()

    def get_images(self) -> Sequence[np.ndarray | None]:
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.num_envs

    def get_attr(self, attr_name: str, indices=None) -> list[Any]:
        value = getattr(self.venv.unwrapped, attr_name)
        return [value for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices=None) -> None:
        if list(self._get_indices(indices)) != list(range(self.num_envs)):
            raise ValueError("the sub-envs share one physics core: set attributes on all of them")
        setattr(self.venv.unwrapped, attr_name, value)

    def env_method(self, method_name: str, *method_args, indices=None, **method_kwargs) -> list[Any]:
        result = getattr(self.venv.unwrapped, method_name)(*method_args, **method_kwargs)
        return [result for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper], indices=None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    # ---------------------------------------------------------------------------------------
    def _split_infos(self, infos: dict[str, Any]) -> list[dict[str, Any]]:
        """Gymnasium's dict of arrays (``_key`` masks) -> one dict per sub-env, as DummyVecEnv gives."""
        keys = [key for key in infos if not key.startswith("_") and key not in ("final_obs", "final_info")]
        out: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for key in keys:
            values, mask = infos[key], infos.get(f"_{key}")
            scalar = values.ndim == 1
            for i in range(self.num_envs):
                if mask is None or mask[i]:
                    out[i][key] = float(values[i]) if scalar else values[i]
        return out


def make_sb3_vec_env(env_id: str, n_envs: int = 1, seed: int | None = None, monitor: bool = True,
                     **env_kwargs) -> VecEnv:
    """``n_envs`` sub-envs of ``env_id`` in one batch as an SB3 ``VecEnv``.

    Wrapped in SB3's ``VecMonitor`` (episode returns and lengths for the logger) unless
    ``monitor=False``; ``seed`` seeds sub-env i with ``seed + i`` at the first ``reset()``;
    ``env_kwargs`` are ``gymnasium.make_vec`` keywords (``max_episode_steps``, ``r0``, ...).
    """
    import ncpa_gym  # noqa: F401  (registers the ids)

    venv = gym.make_vec(env_id, num_envs=n_envs, autoreset_mode=AutoresetMode.SAME_STEP, **env_kwargs)
    sb3_env: VecEnv = NCPASB3VecEnv(venv)
    if seed is not None:
        sb3_env.seed(seed)
    return VecMonitor(sb3_env) if monitor else sb3_env
