"""Reference controllers and model-free (Stable-Baselines3) agents.

- :mod:`baselines.interface`: the one agent protocol (SB3's ``predict``).
- :mod:`baselines.references`: the ``open-loop``, ``fitting`` and ``fitting-delay`` references.
- :mod:`baselines.fast_and_furious` (``fast-and-furious``, SI) and :mod:`baselines.efc` (``efc``,
  PC and VVC): the classical focal-plane controllers, which use only what a bench has calibrated
  (:class:`ncpa_gym.calibration.BenchCalibration`) and their own commands.
- :mod:`baselines.sb3`: a CNN features extractor for the NCPA Dict observation, hyper-parameters
  and training helpers for PPO, SAC, TD3, A2C, DDPG (CLI: ``ncpa-sb3``).

Every agent is scored by the one evaluation harness, :func:`ncpa_gym.evaluation.evaluate`;
:func:`benchmarks.registry.make_agent` builds any agent of the project from its name.
This package imports ``ncpa_gym`` and never ``po4ncpa_agent``.
"""

from baselines.interface import Agent, InfoConsumer, SavableAgent
from baselines.references import REFERENCES, Fitting, FittingDelay, OpenLoop

__all__ = ["Agent", "InfoConsumer", "SavableAgent", "OpenLoop", "Fitting", "FittingDelay", "REFERENCES"]
