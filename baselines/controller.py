"""What the classical controllers (:mod:`baselines.fast_and_furious`, :mod:`baselines.efc`) share
around their sensing of the bench (:class:`ncpa_gym.calibration.BenchCalibration`)."""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ncpa_gym.calibration import BenchCalibration

__all__ = ["BenchController"]


class BenchController:
    """What the classical controllers share around their sensing: the DM command they have sent
    (their own history, as on a bench), the action that reaches a target command, and when an
    episode starts. Subclasses set ``name``, ``calibration`` and ``_dm`` and define ``reset``."""

    name = "controller"
    calibration: BenchCalibration
    _dm: np.ndarray
    _started = False

    def _begin(self, observation: Mapping[str, Any], episode_start: Any) -> bool:
        """Reset at a new episode: the first call, ``episode_start``, or a reset's observation
        (no previous action, ``o_{t-1} = o_t``). Returns True when it did."""
        if np.ndim(observation["prev_action"]) != 1:
            raise ValueError(f"{self.name} is bound to one env; got a batched observation")
        images = np.asarray(observation["images"])
        fresh = (not np.any(observation["prev_action"])) and np.array_equal(images[0], images[1])
        if not self._started or fresh or (episode_start is not None and np.any(episode_start)):
            self.reset()
            self._started = True
            return True
        return False

    def _send(self, target: np.ndarray) -> np.ndarray:
        """The action that moves the DM to ``target`` (nm, clipped to the stroke) as far as one
        step allows; records the command the env will apply."""
        z_max = self.calibration.z_max
        target = np.clip(target, -z_max, z_max)
        action = np.clip((target - self._dm) / z_max, -1.0, 1.0).astype(np.float32)
        self._dm = np.clip(self._dm + action.astype(np.float64) * z_max, -z_max, z_max)
        return action


def _action_space(env: Any, cal: BenchCalibration):
    """The env's action space, or Box(-1, 1, (K,)) for a controller built from a calibration."""
    if isinstance(env, BenchCalibration):
        from gymnasium import spaces

        return spaces.Box(-1.0, 1.0, (cal.num_modes,), np.float32)
    return env.action_space
