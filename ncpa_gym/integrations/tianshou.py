"""A Tianshou vector env on the batched NCPA core (no worker and no Python env per sub-env).

    from ncpa_gym.integrations.tianshou import NCPATianshouVectorEnv
    envs = NCPATianshouVectorEnv("NCPA-StaticSI-v0", num_envs=16)
    collector = tianshou.data.Collector(policy, envs, VectorReplayBuffer(20_000, 16))

Tianshou's collectors step the ready sub-envs (``step(action, id)``) and reset the ended ones
themselves (``reset(env_id)``): the adapter steps only those sub-envs of one
:class:`~ncpa_gym.NCPAVectorEnv` (``autoreset_mode=DISABLED``). Observations come back as a
Tianshou ``Batch`` of arrays (``obs.images``, ``obs.prev_action``), infos as an object array of
one dict per sub-env (``strehl``, ..., ``env_id``), as its ``DummyVectorEnv`` gives them. ``reset(seed=s)`` seeds sub-env i with
``s + i`` (Gymnasium's convention; Tianshou's ``DummyVectorEnv`` would give every sub-env ``s``).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from tianshou.data import Batch
from tianshou.env import BaseVectorEnv

from ..vector import NCPAVectorEnv

__all__ = ["NCPATianshouVectorEnv"]


class NCPATianshouVectorEnv(BaseVectorEnv):
    """``num_envs`` NCPA sub-envs for Tianshou, stepped as one batch.

    Args:
        env_id: a registered NCPA id.
        num_envs: number of sub-envs.
        **kwargs: ``gymnasium.make_vec`` keywords (``max_episode_steps``, ``r0``, ``noise``, ...).
    """

    def __init__(self, env_id: str, num_envs: int = 1, **kwargs: Any):  # noqa: D107 (no workers to start)
        import ncpa_gym  # noqa: F401  (registers the ids)

        self.venv: NCPAVectorEnv = gym.make_vec(env_id, num_envs=num_envs, autoreset_mode=AutoresetMode.DISABLED,
                                                **kwargs)
        self.env_num = self.venv.num_envs
        self.wait_num = self.env_num
        self.timeout = None
        self.is_async = False
        self.waiting_conn: list = []
        self.waiting_id: list[int] = []
        self.ready_id = list(range(self.env_num))
        self.is_closed = False
        self.workers: list = []
        self._seeds: list[int | None] | None = None

    # -- attributes: Tianshou asks for the single env's spaces, one per sub-env --------------
    def get_env_attr(self, key: str, id=None) -> list[Any]:
        self._assert_is_not_closed()
        single = {"action_space": self.venv.single_action_space,
                  "observation_space": self.venv.single_observation_space,
                  "metadata": self.venv.metadata, "spec": self.venv.spec}
        value = single[key] if key in single else getattr(self.venv, key)
        return [value for _ in self._wrap_id(id)]

    def set_env_attr(self, key: str, value: Any, id=None) -> None:
        self._assert_is_not_closed()
        if list(self._wrap_id(id)) != list(range(self.env_num)):
            raise ValueError("the sub-envs share one physics core: set attributes on all of them")
        setattr(self.venv, key, value)

    # -- reset / step ------------------------------------------------------------------------
    def reset(self, env_id=None, **kwargs: Any) -> tuple[Batch, np.ndarray]:
        self._assert_is_not_closed()
        ids = np.asarray(self._wrap_id(env_id), dtype=np.intp).reshape(-1)
        seed = kwargs.pop("seed", None)
        seeds: list[int | None] = [None] * self.env_num
        if seed is not None:
            given = [seed + int(i) for i in ids] if np.isscalar(seed) else list(seed)
            if len(given) != ids.size:
                raise ValueError(f"expected {ids.size} seeds, got {len(given)}")
            for i, s in zip(ids, given):
                seeds[i] = s
        elif self._seeds is not None:
            seeds, self._seeds = self._seeds, None
        mask = np.zeros(self.env_num, dtype=bool)
        mask[ids] = True
        options = dict(kwargs.pop("options", None) or {})
        if kwargs:
            raise TypeError(f"reset() got an unexpected keyword argument {next(iter(kwargs))!r}")
        if not self.venv._has_reset:  # the first reset starts every sub-env
            mask[:] = True
        options["reset_mask"] = mask
        obs, infos = self.venv.reset(seed=seeds, options=options)
        obs = {key: value[ids] for key, value in obs.items()}
        return self._obs(obs), self._info({k: v[ids] for k, v in infos.items() if not k.startswith("_")}, ids)

    def step(self, action, id=None):
        self._assert_is_not_closed()
        if action is None:
            raise ValueError("action must be not-None for non-async")
        ids = np.asarray(self._wrap_id(id), dtype=np.intp).reshape(-1)
        action = action.detach().cpu().numpy() if hasattr(action, "detach") else np.asarray(action)
        obs, rewards, terminated, truncated, metrics = self.venv.step_envs(action, ids)
        return self._obs(obs), rewards, terminated, truncated, self._info(metrics, ids)

    def seed(self, seed: int | list[int] | None = None) -> list[list[int] | None]:
        """Seeds for the next reset: sub-env i gets ``seed + i`` (or ``seed[i]``)."""
        self._assert_is_not_closed()
        if seed is None:
            seeds: list[int | None] = [None] * self.env_num
        elif np.isscalar(seed):
            seeds = [int(seed) + i for i in range(self.env_num)]
        else:
            seeds = list(seed)
        self._seeds = seeds
        return [[s] if s is not None else None for s in seeds]

    def render(self, **kwargs: Any) -> list[Any]:
        frames = self.venv.render()
        return list(frames) if frames is not None else [None] * self.env_num

    def close(self) -> None:
        self._assert_is_not_closed()
        self.venv.close()
        self.is_closed = True

    # ---------------------------------------------------------------------------------------
    @staticmethod
    def _obs(obs: dict[str, np.ndarray]) -> Batch:
        return Batch({key: np.array(value, copy=True) for key, value in obs.items()})

    @staticmethod
    def _info(metrics: dict[str, np.ndarray], ids: np.ndarray) -> np.ndarray:
        """One dict per sub-env in an object array, the form Tianshou's collectors index and store."""
        out = np.empty(ids.size, dtype=object)
        for j, env_id in enumerate(ids):
            info = {key: (float(value[j]) if value.ndim == 1 else value[j].copy()) for key, value in metrics.items()}
            info["env_id"] = int(env_id)
            out[j] = info
        return out
