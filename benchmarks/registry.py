"""Every agent the project can build from a name: :func:`make_agent` turns a spec such as
``"fitting"``, ``"efc"`` or ``"ppo:run/model.zip"`` into an agent.

It sits above ``baselines`` and ``po4ncpa_agent``, which do not import each other: the
references (:data:`REFERENCES`, from :mod:`baselines.references`), the controllers built from the
env's calibration (:data:`CLASSICAL`: the classical ones of ``baselines`` and the tracked-state
ones of ``po4ncpa_agent``, beyond the paper) and the agents loaded from saved parameters
(:data:`AGENT_LOADERS`: SB3 models and the PO4NCPA checkpoints). Modules are imported when an
agent of theirs is asked for, so that listing the names stays cheap.
"""

from __future__ import annotations

import importlib
import os
from typing import Any, Callable

from baselines.references import REFERENCES, OpenLoop

__all__ = ["REFERENCES", "CLASSICAL", "AGENT_LOADERS", "register_agent_loader", "make_agent", "agent_names"]


#: name -> "module:Class" of the classical (non-oracle) focal-plane controllers, bound to their env
#: like the references (they read its calibration, never its ``info``); imported when asked for
CLASSICAL: dict[str, str] = {
    "fast-and-furious": "baselines.fast_and_furious:FastAndFurious",
    "efc": "baselines.efc:EFC",
    # beyond the paper: the tracked-state controller (po4ncpa_agent.controller.TrackedController),
    # the integrator on the optics model of the env's calibration, the env's defaults
    "optics-feedback": "po4ncpa_agent.controller:optics_feedback",
    # ... whose model refines the DM's coupling online on its frames (bench errors)
    "optics-feedback-refined": "po4ncpa_agent.controller:optics_feedback_refined",
    # ... with the Fast & Furious acquisition (large aberrations on SI)
    "optics-feedback-acquired": "po4ncpa_agent.controller:optics_feedback_acquired",
}


def _sb3_loader(algo: str) -> Callable[[str, Any], Any]:
    def load(path: str, env: Any = None) -> Any:
        from baselines.sb3 import load_model

        return load_model(algo, path)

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
    # beyond the paper: a saved tracked-state controller, the PO4NCPA policy on the optics model's
    # tracked state (po4ncpa train-latent) or the integrator (po4ncpa train-latent --law integrator)
    "po4ncpa-tracked": _lazy_loader("po4ncpa_agent.controller", "TrackedController"),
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
    ``po4ncpa-tracked``; ``_`` reads as ``-``) to load saved parameters.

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
