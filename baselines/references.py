"""Reference controllers of the paper (Sect. 5.1).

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

from typing import Any, Callable, Mapping

import numpy as np

__all__ = ["OpenLoop", "Fitting", "FittingDelay", "REFERENCES"]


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
                "observe_info(info) after every env.reset()/env.step() (ncpa_gym.evaluation.evaluate "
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
