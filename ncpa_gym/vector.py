"""The native vector env: many NCPA envs stepped as one batch of the same physics core."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np
from gymnasium.utils import seeding
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space

from ._blas import single_blas_thread
from .core import PhysicsCore
from .env import PhysicsFacts, make_config, make_spaces, parse_reset_options, validate_actions
from .render import render_frame
from .reward import reward_fn as _reward_fn
from .sharded import ShardedCore


def parse_autoreset_mode(mode) -> AutoresetMode:
    """An :class:`~gymnasium.vector.AutoresetMode` from the enum, its value ("SameStep") or its
    name in any case ("same_step")."""
    if isinstance(mode, AutoresetMode):
        return mode
    if isinstance(mode, str):
        for member in AutoresetMode:
            if mode in (member.value, member.name) or mode.lower().replace("_", "") == member.value.lower():
                return member
    raise ValueError(f"autoreset_mode must be one of {[m.name for m in AutoresetMode]} "
                     f"(an AutoresetMode or its name), got {mode!r}")


class NCPAVectorEnv(PhysicsFacts, VectorEnv):
    """``num_envs`` independent NCPA envs in one :class:`~ncpa_gym.core.PhysicsCore` batch.

    Registered as the ``vector_entry_point`` of every NCPA id, so
    ``gymnasium.make_vec("NCPA-DynamicPC-v0", num_envs=64)`` returns it. Same physics, spaces and
    info keys as :class:`ncpa_gym.env.NCPAEnv`; sub-env ``i`` seeded with ``seed + i``.

    ``autoreset_mode`` (a keyword of ``gymnasium.make_vec``; also the attribute and
    ``metadata["autoreset_mode"]``) follows Gymnasium's :class:`~gymnasium.vector.SyncVectorEnv`
    step for step:

    - ``NEXT_STEP`` (default): the step after an episode ends resets that sub-env (its action is
      ignored, reward 0, not truncated).
    - ``SAME_STEP``: an ending sub-env is reset within the same step; the returned observation and
      info are the new episode's, the last ones are in ``infos["final_obs"]`` (an object array of
      per-env observations, None elsewhere) and ``infos["final_info"]``, with ``_final_obs`` /
      ``_final_info`` masks. What TorchRL's ``GymWrapper`` and SB3-style loops expect.
    - ``DISABLED``: nothing is reset by itself; reset ended sub-envs with
      ``reset(options={"reset_mask": mask})`` before stepping them again (stepping one raises).

    ``num_workers`` (as PyTorch's ``DataLoader``): 0 (default) steps the whole batch in this
    process; N > 0 splits it over N worker processes that step their shares at once, each on one
    BLAS thread, with the state in shared memory (:class:`~ncpa_gym.sharded.ShardedCore`; the
    same results up to the rounding of products over fewer rows). For a multi-core machine;
    ``close()`` stops them.

    Infos are dicts of arrays with ``_key`` masks.

    Sub-env ``i`` and a single env reset with the same seed and given the same actions agree up
    to float32 rounding, not bit for bit (batched matrix products round differently from single
    ones): the intensities to 5e-7 of the ideal PSF peak, rewards to 3e-6 relative, the Strehl to
    5e-7. The observations ``o = cbrt(I - I_ideal)`` magnify that where ``I`` is close to
    ``I_ideal`` (the cube root is steep at 0): measured up to 1e-4 on SI and PC, 5e-3 on VVC
    (the largest difference over 20 steps of 4 sub-envs and 10 steps of 16, on every id).
    """

    metadata = {"render_modes": ["rgb_array"], "autoreset_mode": AutoresetMode.NEXT_STEP}

    reward_fn = staticmethod(_reward_fn)

    SMALL_BATCH = 16
    """Below this many sub-envs the products are small: one BLAS thread, as the single env uses."""

    def __init__(self, num_envs: int = 1, preset: str = "StaticSI", max_episode_steps: int | None = 20,
                 render_mode: str | None = None, autoreset_mode: AutoresetMode | str = AutoresetMode.NEXT_STEP,
                 num_workers: int = 0, **overrides):
        if isinstance(num_envs, bool) or not isinstance(num_envs, (int, np.integer)) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if max_episode_steps is not None and (isinstance(max_episode_steps, bool)
                                              or not isinstance(max_episode_steps, (int, np.integer))
                                              or max_episode_steps < 1):
            raise ValueError(f"max_episode_steps must be a positive integer or None, got {max_episode_steps!r}")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.autoreset_mode = parse_autoreset_mode(autoreset_mode)
        self.config, self.bench_errors = make_config(preset, overrides, "NCPAVectorEnv.__init__")
        self.preset = preset
        self.num_envs = int(num_envs)
        self.max_episode_steps = max_episode_steps
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "autoreset_mode": self.autoreset_mode,
                         "render_fps": self.config.frame_rate}
        if (isinstance(num_workers, bool) or not isinstance(num_workers, (int, np.integer))
                or not 0 <= num_workers <= self.num_envs):
            raise ValueError(f"num_workers must be an integer in [0, num_envs={self.num_envs}], got {num_workers!r}")
        self.num_workers = int(num_workers)
        self.core = (PhysicsCore(self.config, batch_size=self.num_envs, bench_errors=self.bench_errors)
                     if self.num_workers == 0
                     else ShardedCore(self.config, self.num_envs, self.num_workers, self.bench_errors))
        self.single_observation_space, self.single_action_space = make_spaces(self.config, self.core.focal_shape)
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self._rngs = [seeding.np_random()[0] for _ in range(self.num_envs)]
        self._elapsed = np.zeros(self.num_envs, dtype=np.int64)
        self._needs_reset = np.zeros(self.num_envs, dtype=bool)
        self._all = np.ones(self.num_envs, dtype=bool)
        self._has_reset = False

    def peek_next_ncpa_coeffs(self) -> np.ndarray:
        """NCPA coefficients (nm) of the frames the next ``step`` observes, (num_envs, N)."""
        return self.core.peek_next_ncpa_coeffs()

    def _observations(self) -> dict[str, np.ndarray]:
        return {"images": self.core.images.copy(), "prev_action": self.core.prev_action.copy()}

    def _infos(self, mask: np.ndarray | None = None) -> dict[str, Any]:
        """The metrics as a Gymnasium vector info (``_key`` masks: ``mask``, all envs when None);
        entries outside the mask are zero, as Gymnasium's vector envs leave them."""
        infos: dict[str, Any] = {}
        mask = self._all if mask is None else mask
        partial = not mask.all()
        copies: dict[int, np.ndarray] = {}  # SI: "image" and "psf" are one array, copied once
        for key, value in self.core.metrics.items():
            if id(value) not in copies:
                copies[id(value)] = value.copy()
                if partial:
                    copies[id(value)][~mask] = 0
            infos[key] = copies[id(value)]
            infos[f"_{key}"] = mask.copy()
        return infos

    def _blas(self):
        return single_blas_thread() if self.num_envs < self.SMALL_BATCH else contextlib.nullcontext()

    def _reset_envs(self, index: np.ndarray, flatten_dm: bool = True) -> None:
        with self._blas():
            self.core.reset(index, self._rngs, flatten_dm=flatten_dm)
        self._elapsed[index] = 0
        self._needs_reset[index] = False

    def _parse_seeds(self, seed) -> list[int | None]:
        """One seed (or None) per sub-env from ``reset``'s ``seed`` (Gymnasium's convention: None,
        an int ``s`` for ``s, s + 1, ...``, or a list of ``num_envs`` ints or None); a TypeError or
        ValueError for anything else."""
        def is_int(value) -> bool:
            return isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))

        accepted = f"None, an int >= 0, or a list of {self.num_envs} ints >= 0 (or None)"
        if seed is None:
            return [None] * self.num_envs
        if is_int(seed):
            if seed < 0:
                raise ValueError(f"seed must be {accepted}; got {seed!r}")
            return [int(seed) + i for i in range(self.num_envs)]
        if not isinstance(seed, (list, tuple, np.ndarray)):
            raise TypeError(f"seed must be {accepted}; got {type(seed).__name__} {seed!r}")
        seeds = list(seed)
        if len(seeds) != self.num_envs:
            raise ValueError(f"seed must be {accepted}; got a list of {len(seeds)}")
        bad = [s for s in seeds if s is not None and not is_int(s)]
        if bad:
            raise TypeError(f"seed must be {accepted}; got {type(bad[0]).__name__} {bad[0]!r} in the list")
        if any(s is not None and s < 0 for s in seeds):
            raise ValueError(f"seed must be {accepted}; got {min(s for s in seeds if s is not None)!r} in the list")
        return [None if s is None else int(s) for s in seeds]

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        flatten = parse_reset_options(options, self.config.dynamic, vector=True)
        if options is None or options.get("reset_mask") is None:
            mask = self._all
        else:
            mask = np.asarray(options["reset_mask"])
            if mask.dtype != np.bool_:
                raise ValueError(f"reset_mask must be a bool array, got dtype {mask.dtype}")
        if mask.shape != (self.num_envs,):
            raise ValueError(f"reset_mask must have shape ({self.num_envs},), got {mask.shape}")
        if not mask.any():  # as Gymnasium's SyncVectorEnv: a reset resets at least one sub-env
            raise ValueError(f"reset_mask selects no sub-env (all False); give at least one True of "
                             f"{self.num_envs}, or reset without a mask to reset them all")
        if not flatten and not self._has_reset:
            raise ValueError("flatten_dm=False continues the previous episodes; call reset() first")
        seeds = self._parse_seeds(seed)
        for i in np.flatnonzero(mask):  # every argument checked: only now does anything change
            if seeds[i] is not None:
                self._rngs[i] = seeding.np_random(seeds[i])[0]
        self._reset_envs(np.flatnonzero(mask), flatten)
        self._has_reset = True
        return self._observations(), self._infos(mask.copy())

    def step(self, actions):
        if not self._has_reset:
            raise RuntimeError("call reset() before step()")
        actions = validate_actions(actions, self.action_space.shape)
        mode = self.autoreset_mode
        rewards = np.zeros(self.num_envs)
        done = self._needs_reset.copy()
        if mode == AutoresetMode.NEXT_STEP and done.any():
            self._reset_envs(np.flatnonzero(done))
            stepping = np.flatnonzero(~done)
        else:
            if mode == AutoresetMode.DISABLED and done.any():
                raise RuntimeError(f"sub-envs {np.flatnonzero(done).tolist()} ended and autoreset_mode is DISABLED: "
                                   "reset them with reset(options={'reset_mask': mask}) before stepping")
            stepping = np.arange(self.num_envs)
        if stepping.size:
            index = None if stepping.size == self.num_envs else stepping
            with self._blas():
                rewards[stepping] = self.core.step(actions[stepping], self._rngs, index)
            self._elapsed[stepping] += 1
        terminated = np.zeros(self.num_envs, dtype=bool)
        truncated = np.zeros(self.num_envs, dtype=bool)
        if self.max_episode_steps is not None:
            truncated[stepping] = self._elapsed[stepping] >= self.max_episode_steps
        ended = terminated | truncated
        if mode == AutoresetMode.SAME_STEP and ended.any():
            final_obs = self._observations()
            final_info = self._infos(ended)
            self._reset_envs(np.flatnonzero(ended))
            infos = self._infos()
            per_env = np.full(self.num_envs, None, dtype=object)
            for i in np.flatnonzero(ended):
                per_env[i] = {key: value[i] for key, value in final_obs.items()}
            infos["final_obs"], infos["_final_obs"] = per_env, ended.copy()
            infos["final_info"], infos["_final_info"] = final_info, ended.copy()
        else:
            self._needs_reset = ended
            infos = self._infos()
        return self._observations(), rewards, terminated, truncated, infos

    def step_envs(self, actions, env_ids) -> tuple[dict[str, np.ndarray], np.ndarray, np.ndarray, np.ndarray,
                                                   dict[str, np.ndarray]]:
        """Step only the sub-envs ``env_ids`` (the others do not move), never resetting any.

        For libraries that step a subset of a vector env and reset ended sub-envs themselves
        (Tianshou's collectors). ``actions`` has shape ``(len(env_ids), N)``; returns the
        observations, rewards, terminations, truncations and metrics (dict of arrays) of those
        sub-envs only, in that order. A sub-env whose episode ended must be reset
        (``reset(options={"reset_mask": mask})``) before it is stepped again.
        """
        if not self._has_reset:
            raise RuntimeError("call reset() before step_envs()")
        env_ids = np.asarray(env_ids, dtype=np.intp).reshape(-1)
        if env_ids.size and (env_ids.min() < 0 or env_ids.max() >= self.num_envs
                             or np.unique(env_ids).size != env_ids.size):
            raise ValueError(f"env_ids must be distinct indices in [0, {self.num_envs}), got {env_ids.tolist()}")
        actions = validate_actions(actions, (env_ids.size, *self.single_action_space.shape))
        ended = env_ids[self._needs_reset[env_ids]]
        if ended.size:
            raise RuntimeError(f"sub-envs {ended.tolist()} ended: reset them with "
                               "reset(options={'reset_mask': mask}) before stepping them")
        with self._blas():
            rewards = self.core.step(actions, self._rngs, env_ids) if env_ids.size else np.zeros(0)
        self._elapsed[env_ids] += 1
        terminated = np.zeros(env_ids.size, dtype=bool)
        truncated = np.zeros(env_ids.size, dtype=bool)
        if self.max_episode_steps is not None:
            truncated[:] = self._elapsed[env_ids] >= self.max_episode_steps
        self._needs_reset[env_ids] = terminated | truncated
        obs = {"images": self.core.images[env_ids], "prev_action": self.core.prev_action[env_ids]}
        metrics = {key: value[env_ids] for key, value in self.core.metrics.items()}
        return obs, rewards, terminated, truncated, metrics

    def close_extras(self, **kwargs) -> None:
        if isinstance(self.core, ShardedCore):
            self.core.close()

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return tuple(render_frame(self.core.metrics["image"][i], self.core.residual_phase_nm(i))
                     for i in range(self.num_envs))


def make_vec(id: str, num_envs: int = 1, vectorization_mode=None, vector_kwargs: dict | None = None,
             wrappers=None, **kwargs):
    """``gymnasium.make_vec`` that also takes ``vector_kwargs`` for the native vector env.

    Gymnasium (since 1.0) passes a ``vector_entry_point`` env its arguments through ``**kwargs``
    only and raises on ``vector_kwargs``; code written for ``SyncVectorEnv``
    (``vector_kwargs={"autoreset_mode": AutoresetMode.SAME_STEP}``) can call this instead: in the
    default (native) mode ``vector_kwargs`` become keywords of :class:`NCPAVectorEnv`
    (``autoreset_mode``; ``copy`` is accepted and ignored: observations are always fresh arrays);
    with ``vectorization_mode="sync"`` / ``"async"`` everything goes to ``gymnasium.make_vec``.
    """
    import gymnasium

    mode = None if vectorization_mode is None else gymnasium.VectorizeMode(vectorization_mode)
    if mode in (None, gymnasium.VectorizeMode.VECTOR_ENTRY_POINT) and not wrappers:
        extra = dict(vector_kwargs or {})
        extra.pop("copy", None)
        unknown = sorted(set(extra) - {"autoreset_mode"})
        if unknown:
            raise TypeError(f"NCPAVectorEnv.__init__() got an unexpected keyword argument {unknown[0]!r} "
                            "in vector_kwargs; the native vector env takes 'autoreset_mode' (and 'copy')")
        overlap = sorted(set(extra) & set(kwargs))
        if overlap:
            raise TypeError(f"{overlap[0]!r} given both in vector_kwargs and as a keyword")
        return gymnasium.make_vec(id, num_envs=num_envs, vectorization_mode=vectorization_mode, **extra, **kwargs)
    return gymnasium.make_vec(id, num_envs=num_envs, vectorization_mode=vectorization_mode,
                              vector_kwargs=vector_kwargs, wrappers=wrappers, **kwargs)
