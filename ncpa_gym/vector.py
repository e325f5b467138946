"""The native vector env: many NCPA envs stepped as one batch of the same physics core."""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from .core import PhysicsCore
from .env import PhysicsFacts, make_config, make_spaces, parse_reset_options, validate_actions
from .render import render_frame
from .reward import reward_fn as _reward_fn


class NCPAVectorEnv(PhysicsFacts, VectorEnv):
    """``num_envs`` independent NCPA envs in one :class:`~ncpa_gym.core.PhysicsCore` batch.

    Registered as the ``vector_entry_point`` of every NCPA id, so
    ``gymnasium.make_vec("NCPA-DynamicPC-v0", num_envs=64)`` returns it. Same physics, spaces and
    info keys as :class:`ncpa_gym.env.NCPAEnv`; sub-env ``i`` seeded with ``seed + i``.
    Autoreset follows Gymnasium's default (``NEXT_STEP``): the step after an episode ends resets
    that sub-env (its action is ignored, reward 0). Infos are dicts of arrays with ``_key`` masks.
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    reward_fn = staticmethod(_reward_fn)

    def __init__(self, num_envs: int = 1, preset: str = "StaticSI", max_episode_steps: int | None = 20,
                 render_mode: str | None = None, **overrides):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if max_episode_steps is not None and (not isinstance(max_episode_steps, (int, np.integer))
                                              or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.config = make_config(preset, overrides)
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.core = PhysicsCore(self.config, batch_size=self.num_envs)
        self.single_observation_space, self.single_action_space = make_spaces(self.config, self.core.focal_shape)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._has_reset = False

    def peek_next_ncpa_coeffs(self) -> np.ndarray:
        """NCPA coefficients (nm) of the frames the next ``step`` observes, (num_envs, N)."""
        return self.core.peek_next_ncpa_coeffs()

    def _observations(self) -> dict[str, np.ndarray]:
        return {"images": self.core.images.copy(), "prev_action": self.core.prev_action.copy()}

    def _infos(self) -> dict[str, Any]:
        infos: dict[str, Any] = {}
        mask = np.ones(self.num_envs, dtype=bool)
        for key, value in self.core.metrics.items():
            infos[key] = value.copy()
            infos[f"_{key}"] = mask
        return infos

    def reset(self, *, seed: int | list[int] | None = None, options: dict | None = None):
        flatten = parse_reset_options(options, self.config.dynamic)
        mask = np.ones(self.num_envs, dtype=bool) if options is None or "reset_mask" not in options \
            else np.asarray(options["reset_mask"], dtype=bool)
        if mask.shape != (self.num_envs,):
            raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
        if not flatten and not self._has_reset:
            raise ValueError("flatten_dm=False continues the previous episodes; call reset() first")
        if seed is not None:
            seeds = [seed + i for i in range(self.num_envs)] if isinstance(seed, (int, np.integer)) else list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f"expected {self.num_envs} seeds, got {len(seeds)}")
            for i in np.flatnonzero(mask):
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        index = np.flatnonzero(mask)
        self.core.reset(index, self._rngs, flatten_dm=flatten)
        self._elapsed[index] = 0
        self._needs_reset[index] = False
        self._has_reset = True
        return self._observations(), self._infos()

    def step(self, actions):
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        actions = validate_actions(actions, self.action_space.shape)
        rewards = np.zeros(self.num_envs)
        done = self._needs_reset
        if done.any():
            index = np.flatnonzero(done)
            self.core.reset(index, self._rngs)
            self._elapsed[index] = 0
        stepping = np.flatnonzero(~done)
        if stepping.size:
            index = None if stepping.size == self.num_envs else stepping
            rewards[stepping] = self.core.step(actions[stepping], self._rngs, index)
            self._elapsed[stepping] += 1
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        if self.max_episode_steps is not None:
            truncated[stepping] = self._elapsed[stepping] >= self.max_episode_steps
        self._needs_reset = terminated | truncated
        return self._observations(), rewards, terminated, truncated, self._infos()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return tuple(render_frame(self.core.metrics["image"][i], self.core.residual_phase_nm(i))
                     for i in range(self.num_envs))
