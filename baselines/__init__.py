"""Reference controllers, model-free (Stable-Baselines3) agents and the evaluation harness.

- :mod:`baselines.interface`: the one agent protocol (SB3's ``predict``).
- :mod:`baselines.references`: ``open-loop``, ``fitting`` and ``fitting-delay`` references and
  :func:`make_agent`, the factory that turns a name such as ``"fitting"`` or ``"ppo:run/model.zip"``
  into an agent.
- :mod:`baselines.fast_and_furious` (``fast-and-furious``, SI) and :mod:`baselines.efc` (``efc``,
  PC and VVC): the classical focal-plane controllers, which use only what a bench has calibrated
  (:mod:`baselines.calibration`) and their own commands.
- :mod:`baselines.evaluation`: the paper's static and dynamic evaluation protocols and the metrics
  of docs/env_contract.md (:func:`evaluate`, :class:`EvaluationResult`).
- :mod:`baselines.sb3`: a CNN features extractor for the NCPA Dict observation, hyper-parameters
  and training helpers for PPO, SAC, TD3, A2C, DDPG (CLI: ``ncpa-sb3``).
"""

from baselines.interface import Agent, InfoConsumer, SavableAgent
from baselines.references import (
    AGENT_LOADERS,
    CLASSICAL,
    REFERENCES,
    Fitting,
    FittingDelay,
    OpenLoop,
    make_agent,
)
from baselines.evaluation import EvaluationResult, evaluate

__all__ = [
    "Agent",
    "InfoConsumer",
    "SavableAgent",
    "OpenLoop",
    "Fitting",
    "FittingDelay",
    "REFERENCES",
    "CLASSICAL",
    "AGENT_LOADERS",
    "make_agent",
    "EvaluationResult",
    "evaluate",
]
