"""Beyond the paper: what commands a tracked controller's DM while its tracking does not.

From a flat DM one frame cannot tell the even modes' sign: the first ``probe_steps`` commands of
an episode are small known random probes (seeded), and the first state is fitted to all their
frames. For large aberrations (r0 <= 30 m with tip/tilt kept) the first fit from a flat DM misses
the state; with ``acquisition="fast-and-furious"`` that classical controller commands the start
instead (it closes the loop from open loop within a few frames), the tracking then starts from a
zero state, and a lost lock (the frames' ``sum(o^2)`` up by ``relock`` x the reference) hands
the loop back to it (``relock_from``), or first flips the state to its twin (``relock_twin``).
The measurements behind this design are in ``docs/research_notes.md`` ("The acquisition and the
relock").
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch

from .estimator import TrackedEstimator
from .tracked_config import SupervisorConfig

__all__ = ["TWIN_RELOCK_GRACE", "TWIN_RELOCK_WINDOW", "Supervisor"]

TWIN_RELOCK_WINDOW = 20
"""``relock_twin``: a lost lock within this many frames of a twin relock is not a flip the twin
undoes; the acquisition takes it."""

TWIN_RELOCK_GRACE = 3
"""``relock_twin``: frames after a twin relock before the lock test runs again (its median of
three frames still holds the frames of the flip)."""


class Supervisor:
    """The probes of an episode's start, or the acquisition and its relock.

    Args:
        config: a resolved :class:`SupervisorConfig` (``TrackedConfig.resolve``).
        action_dim: the DM's modes.
        calibration: the env's :class:`~ncpa_gym.calibration.BenchCalibration`, for an acquisition.
    """

    def __init__(self, config: SupervisorConfig, action_dim: int, calibration: Any = None):
        if config.probe_steps is None:
            raise ValueError("Supervisor takes a resolved SupervisorConfig (TrackedConfig.resolve)")
        self.config, self.action_dim, self.calibration = config, int(action_dim), calibration
        self.acquirer = None
        if config.acquisition is not None:
            if calibration is None:
                raise ValueError("an acquisition needs the env's calibration "
                                 "(calibration=BenchCalibration.from_env(env))")
            from ncpa_gym.calibration import BenchCalibration

            if not isinstance(calibration, BenchCalibration):
                raise ValueError(f"calibration must be a BenchCalibration, got {type(calibration).__name__}")
            from baselines.fast_and_furious import FastAndFurious

            self.acquirer = FastAndFurious(calibration)
            if calibration.num_modes != action_dim:
                raise ValueError(f"the calibration has {calibration.num_modes} DM modes, the model {action_dim}")
        self.reset()

    def reset(self) -> None:
        """A new episode: probes (or the acquisition) first."""
        self.step = 0
        self.track_from = self.config.probe_steps  # the first fit (tracking) starts at this step
        self._probes = torch.Generator().manual_seed(self.config.probe_seed)
        self._quality: list[float] = []  # sum(o^2) of the last frames, for the relock test
        self._reference = np.inf
        self._best_reference = np.inf  # relock_from="flat": the best acquisition's so far
        self.flatten = False  # relock_from="flat": the command being chosen flattens the DM
        self._twin_relock_step = -np.inf
        self.twin_relocks = 0
        self.restarts = 0  # this episode's restarts after a non-finite state
        if self.acquirer is not None:
            self.acquirer.reset()

    @property
    def tracking(self) -> bool:
        """Whether the estimator fits this step's frame (past the probes or the acquisition)."""
        return self.step >= self.track_from

    def check_lock(self, image: np.ndarray, prev: np.ndarray, estimator: TrackedEstimator,
                   position: torch.Tensor) -> None:
        """With an acquisition: while it commands, its frames set the reference quality; while
        tracking, a lost lock drops the estimator's state (or flips it, ``relock_twin``) and hands
        the loop back to the acquisition."""
        if self.acquirer is None:
            return
        cfg = self.config
        self._quality = (self._quality + [float(np.square(image, dtype=np.float64).sum())])[-10:]
        if estimator.state is None:
            self._reference = min(float(np.median(self._quality)), cfg.relock * self._best_reference)
        elif self.step < self._twin_relock_step + TWIN_RELOCK_GRACE:
            return
        elif np.median(self._quality[-3:]) > cfg.relock * self._reference:
            if cfg.relock_twin and self.step > self._twin_relock_step + TWIN_RELOCK_WINDOW:
                estimator.flip()
                self._twin_relock_step = self.step
                self.twin_relocks += 1
                return
            if cfg.relock_from == "flat":  # this step's command flattens the DM, then F&F
                estimator.drop()
                self._best_reference = min(self._best_reference, self._reference)
                self.flatten = True
                self.track_from = self.step + 1 + cfg.probe_steps
                self._quality = []
            else:
                self.restart(estimator, position, prev)

    def restart(self, estimator: TrackedEstimator, position: torch.Tensor, prev: np.ndarray) -> None:
        """Start the tracking again from where the DM is: the state dropped, then
        ``probe_steps`` frames of probes (or of the acquisition, taking over from the DM as it
        is) and a first fit. A lost lock does this (``relock_from="dm"``), and so does a fit that
        turns the state non-finite (:attr:`restarts` counts those)."""
        estimator.drop()
        self.track_from = self.step + self.config.probe_steps
        self._quality = self._quality[-1:]
        if self.acquirer is not None:
            z_max = self.acquirer.calibration.z_max
            self.acquirer.take_over(position.numpy() * z_max, prev * z_max)

    def command(self, observation: Any, position: torch.Tensor) -> torch.Tensor:
        """This step's command while the estimator has no state: the DM flattened (after a lost
        lock, ``relock_from="flat"``), the acquisition's, or the next known probe."""
        if self.flatten:
            self.flatten = False
            self.acquirer.take_over(np.zeros(self.action_dim), np.zeros(self.action_dim))  # F&F from flat next
            return -position
        if self.acquirer is not None:
            return torch.from_numpy(self.acquirer.predict(observation)[0])
        return self.config.probe_std * torch.randn(self.action_dim, generator=self._probes)
