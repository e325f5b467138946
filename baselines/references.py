"""Reference controllers of the paper (Sect. 5.1) and the agent factory :func:`make_agent`.

- ``open-loop`` (:class:`OpenLoop`): zero command; the DM stays where it is (flat after reset).
- ``fitting`` (:class:`Fitting`): an oracle; the DM is set to the projection of the coming frame's
  NCPA onto its modes, ``a_t = (ncpa_{t+1} - c_t) / z_max``, with ``ncpa_{t+1}`` from
  ``env.unwrapped.peek_next_ncpa_coeffs()``. No delay: only the fitting error (the phase outside
  the DM modes) is left, plus whatever the DM stroke clip (``|c| <= z_max``) cannot reach.
- ``fitting-delay`` (:class:`FittingDelay`): an integrator with gain 0.8 on the true modal
  residual of the frame just observed, ``a_t = g (ncpa_t - c_t) / z_max``, i.e. one frame of delay.

The two oracles need privileged truth: they are bound to the env they control (constructed with
it) and read ``info["dm_coeffs"]`` / ``info["ncpa_coeffs"]`` through ``observe_info(info)``, which
the evaluation harness calls after every ``reset`` and ``step``. Their ``predict`` has the SB3
signature of :class:`baselines.interface.Agent`, so the same harness and metrics score every agent.

Commands are clipped to the action space [-1, 1]: a reference never sends an action the env would
reject, so a jump larger than ``z_max`` in one step (possible only after the DM saturates) takes
several steps, as it would for any agent.
"""

from __future__ import annotations

import importlib
import os
from typing import Any, Callable, Mapping

import numpy as np

__all__ = [
    "OpenLoop",
    "Fitting",
    "FittingDelay",
    "REFERENCES",
    "CLASSICAL",
    "AGENT_LOADERS",
    "register_agent_loader",
    "make_agent",
    "agent_names",
]


def _action_shape(env: Any) -> tuple[int, ...]:
    return tuple(env.action_space.shape)


def _is_batched(observation: Any, n_dim: int) -> bool:
    if isinstance(observation, Mapping) and "prev_action" in observation:
        return np.ndim(observation["prev_action"]) > n_dim
    return False


class OpenLoop:
    """No correction: always the zero command (the DM keeps its position).

    Args:
        env: any env (only its ``action_space`` is used); alternatively pass ``action_space``.
    """

    name = "open-loop"

    def __init__(self, env: Any = None, action_space: Any = None):
        space = action_space if action_space is not None else env.action_space
        self.action_space = space
        self._shape = tuple(space.shape)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        if _is_batched(observation, len(self._shape)):
            n = np.shape(observation["prev_action"])[0]
            return np.zeros((n,) + self._shape, dtype=np.float32), state
        return np.zeros(self._shape, dtype=np.float32), state


class _EnvBoundReference:
    """Base for references that read the env's privileged truth."""

    name = "reference"

    def __init__(self, env: Any):
        if env is None:
            raise ValueError(f"{type(self).__name__} needs the env it controls (privileged truth)")
        self.env = env
        self.unwrapped = env.unwrapped
        self.z_max = np.asarray(self.unwrapped.z_max, dtype=np.float64)
        self._shape = _action_shape(env)
        self._info: Mapping[str, Any] | None = None

    def observe_info(self, info: Mapping[str, Any]) -> None:
        """Record the ``info`` of the frame just observed (called after every reset/step)."""
        self._info = info

    def _require_info(self) -> Mapping[str, Any]:
        if self._info is None:
            raise RuntimeError(
                f"{type(self).__name__} reads the true DM/NCPA coefficients from info: call "
                "observe_info(info) after every env.reset()/env.step() (baselines.evaluation.evaluate "
                "does it for you)"
            )
        return self._info

    def _to_action(self, delta_nm: np.ndarray, observation: Any) -> np.ndarray:
        action = np.clip(delta_nm / self.z_max, -1.0, 1.0).astype(np.float32)
        if _is_batched(observation, len(self._shape)):
            raise ValueError(f"{type(self).__name__} is bound to one env; got a batched observation")
        return action


class Fitting(_EnvBoundReference):
    """Fitting-error oracle: the DM cancels the projection of the next frame's NCPA, no delay.

    ``a_t = clip((peek_next_ncpa_coeffs() - info_t["dm_coeffs"]) / z_max, -1, 1)``
    """

    name = "fitting"

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        info = self._require_info()
        target = np.asarray(self.unwrapped.peek_next_ncpa_coeffs(), dtype=np.float64)
        dm = np.asarray(info["dm_coeffs"], dtype=np.float64)
        return self._to_action(target - dm, observation), state


class FittingDelay(_EnvBoundReference):
    """Fitting error + one frame of delay: integrator on the true modal residual.

    ``a_t = clip(gain * (info_t["ncpa_coeffs"] - info_t["dm_coeffs"]) / z_max, -1, 1)``, so the
    DM follows ``c_{t+1} = c_t + gain * (ncpa_t - c_t)``.

    Args:
        env: the env it controls.
        gain: integrator gain (0.8 in the paper).
    """

    name = "fitting-delay"

    def __init__(self, env: Any, gain: float = 0.8):
        super().__init__(env)
        if not 0.0 < gain <= 2.0:
            raise ValueError(f"gain must be in (0, 2], got {gain}")
        self.gain = float(gain)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        info = self._require_info()
        residual = np.asarray(info["ncpa_coeffs"], dtype=np.float64) - np.asarray(
            info["dm_coeffs"], dtype=np.float64
        )
        return self._to_action(self.gain * residual, observation), state


#: name -> class(env) for the references
REFERENCES: dict[str, Callable[[Any], Any]] = {
    "open-loop": OpenLoop,
    "fitting": Fitting,
    "fitting-delay": FittingDelay,
}


#: name -> "module:Class" of the classical (non-oracle) focal-plane controllers, bound to their env
#: like the references (they read its calibration, never its ``info``); imported when asked for
CLASSICAL: dict[str, str] = {
    "fast-and-furious": "baselines.fast_and_furious:FastAndFurious",
    "efc": "baselines.efc:EFC",
    # beyond the paper: the optics model of the env's calibration with state feedback (SI, PC, VVC)
    "optics-feedback": "po4ncpa_agent.feedback:from_calibration",
    # beyond the paper: the same, with the frozen-flow forecast at the env's configured wind
    "optics-feedback-forecast": "po4ncpa_agent.feedback:forecast_from_calibration",
    # ... and with the Fast & Furious acquisition (large aberrations on SI)
    "optics-feedback-acquired": "po4ncpa_agent.feedback:acquired_from_calibration",
}


def _sb3_loader(algo: str) -> Callable[[str, Any], Any]:
    def load(path: str, env: Any = None) -> Any:
        import stable_baselines3 as sb3

        cls = getattr(sb3, algo)
        return cls.load(path, device="cpu")

    load.__doc__ = f"Load a Stable-Baselines3 {algo} model saved with ``model.save(path)``."
    return load


def _lazy_loader(module: str, attr: str, method: str = "load") -> Callable[[str, Any], Any]:
    def load(path: str, env: Any = None) -> Any:
        try:
            obj = getattr(importlib.import_module(module), attr)
        except (ImportError, AttributeError) as exc:
            raise ImportError(f"cannot load {module}.{attr} for agent spec: {exc}") from exc
        return getattr(obj, method)(path)

    load.__doc__ = f"``{module}.{attr}.{method}(path)``, imported lazily."
    return load


#: name -> loader(path, env) for agents with parameters (spec ``"name:PATH"``)
AGENT_LOADERS: dict[str, Callable[[str, Any], Any]] = {
    "ppo": _sb3_loader("PPO"),
    "sac": _sb3_loader("SAC"),
    "td3": _sb3_loader("TD3"),
    "a2c": _sb3_loader("A2C"),
    "ddpg": _sb3_loader("DDPG"),
    "po4ncpa": _lazy_loader("po4ncpa_agent", "PO4NCPA"),
    # beyond the paper: the checkpoint's optics model with state feedback in place of its policy
    "po4ncpa-feedback": _lazy_loader("po4ncpa_agent.feedback", "TrackedStateFeedback"),
    # beyond the paper: a PO4NCPA policy on the optics model's tracked state (po4ncpa train-latent)
    "po4ncpa-latent": _lazy_loader("po4ncpa_agent.latent_policy", "LatentPolicyAgent"),
}


def register_agent_loader(name: str, loader: Callable[[str, Any], Any], overwrite: bool = False) -> None:
    """Add a loader so that ``make_agent(f"{name}:PATH", env)`` works (``_`` in ``name`` reads as ``-``)."""
    key = name.strip().lower().replace("_", "-")
    if key in REFERENCES or key in CLASSICAL or (key in AGENT_LOADERS and not overwrite):
        raise ValueError(f"agent name {name!r} is already registered")
    AGENT_LOADERS[key] = loader


def agent_names() -> list[str]:
    """All accepted spec forms, for help texts and error messages."""
    return sorted(REFERENCES) + sorted(CLASSICAL) + [f"{k}:PATH" for k in sorted(AGENT_LOADERS)]


def make_agent(spec: str, env: Any = None, **kwargs: Any) -> Any:
    """Build an agent from a spec string.

    ``"open-loop"``, ``"fitting"``, ``"fitting-delay"`` (references, bound to ``env``; extra
    ``kwargs`` go to the constructor, e.g. ``gain=0.5``), ``"fast-and-furious"`` (SI envs) and
    ``"efc"`` (PC, VVC envs) (classical controllers, bound to ``env`` the same way; they raise a
    ``ValueError`` on an env they do not apply to), or ``"ALGO:PATH"`` with ALGO one of
    :data:`AGENT_LOADERS` (``ppo``, ``sac``, ``td3``, ``a2c``, ``ddpg``, ``po4ncpa``,
    ``po4ncpa-feedback``, ``po4ncpa-latent``; ``_`` reads as ``-``) to load saved parameters.

    Raises:
        ValueError: unknown name, or a reference given a path / a learned agent given none.
        FileNotFoundError: the parameter file does not exist.
    """
    if not isinstance(spec, str) or not spec.strip():
        raise ValueError(f"agent spec must be a non-empty string, one of {agent_names()}")
    name, sep, path = spec.strip().partition(":")
    key = name.strip().lower().replace("_", "-")
    if key in REFERENCES:
        if sep:
            raise ValueError(f"reference {key!r} takes no path (got {spec!r})")
        if key == "open-loop":
            return OpenLoop(env, **kwargs)
        return REFERENCES[key](env, **kwargs)
    if key in CLASSICAL:
        if sep:
            raise ValueError(f"classical controller {key!r} takes no path (got {spec!r})")
        if env is None:
            raise ValueError(f"{key!r} needs the env it controls (it reads the env's calibration)")
        module, _, attr = CLASSICAL[key].partition(":")
        return getattr(importlib.import_module(module), attr)(env, **kwargs)
    if key in AGENT_LOADERS:
        if not sep or not path:
            raise ValueError(f"agent {key!r} needs saved parameters: {key}:PATH (got {spec!r})")
        if not (os.path.exists(path) or os.path.exists(path + ".zip")):
            raise FileNotFoundError(f"no saved {key} agent at {path!r}")
        return AGENT_LOADERS[key](path, env)
    raise ValueError(f"unknown agent {name!r} in spec {spec!r}; known: {', '.join(agent_names())}")
