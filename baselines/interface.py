"""The agent protocol shared by every controller in the project (docs/agents.md).

Any object with Stable-Baselines3's ``predict`` signature is an agent; SB3 models satisfy
:class:`Agent` unchanged, and so do the references of :mod:`baselines.references` and
``po4ncpa_agent.PO4NCPA``.

References that need privileged truth (the true NCPA and DM coefficients) also implement the
optional :class:`InfoConsumer` protocol: the evaluation harness hands them the ``info`` dict of
every ``reset`` and ``step`` through ``observe_info`` before asking for the next action.
"""

from __future__ import annotations

from typing import Any, Mapping, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Agent(Protocol):
    """A controller: maps an observation to an action, SB3 style.

    ``predict(observation, state=None, episode_start=None, deterministic=True) -> (action, state)``

    - ``observation``: the env's observation (for NCPA envs a dict with ``"images"`` (2, 33, 33)
      and ``"prev_action"`` (N,)), unbatched for a single env or batched for a vector env.
    - ``state``: recurrent state (``None`` for stateless agents), returned updated.
    - ``episode_start``: bool array marking observations that start an episode (recurrent agents).
    - ``deterministic``: whether to return the mean/greedy action.

    Returns the action (a ``numpy`` array in the action space) and the new state.
    """

    def predict(
        self,
        observation: Any,
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[np.ndarray, Any]: ...


@runtime_checkable
class SavableAgent(Agent, Protocol):
    """An agent with parameters: ``save(path)`` and a class-level ``load(path, ...)``.

    SB3 models (``model.save(path)``, ``PPO.load(path)``) and ``po4ncpa_agent.PO4NCPA`` satisfy it.
    """

    def save(self, path: Any, *args: Any, **kwargs: Any) -> Any: ...

    @classmethod
    def load(cls, path: Any, *args: Any, **kwargs: Any) -> Any: ...


@runtime_checkable
class InfoConsumer(Protocol):
    """Optional extension for agents that read the env's privileged ``info``.

    The evaluation harness calls ``observe_info(info)`` after every ``reset`` and ``step``, before
    the next ``predict``. Env-bound references use it to read the true residual of the frame
    just observed.
    """

    def observe_info(self, info: Mapping[str, Any]) -> None: ...


def is_agent(obj: Any) -> bool:
    """True if ``obj`` has a callable ``predict`` (the structural check of :class:`Agent`)."""
    return callable(getattr(obj, "predict", None))
