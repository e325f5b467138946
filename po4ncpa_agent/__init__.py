"""PO4NCPA: model-based policy optimisation for focal-plane control of NCPA.

``PO4NCPA`` (the agent, Algorithm 1 of the paper), ``PO4NCPAConfig`` (its hyper-parameters, the
paper's values as defaults), ``PRESETS`` (named configurations), ``EnsembleDynamics`` and ``Policy`` (the networks), ``OpticsDynamics`` (the optics-structured model, beyond the paper), ``TrackedController`` and ``TrackedConfig`` (a controller on that model's tracked state: estimator, control law, supervisor; beyond the paper), ``LatentPolicyAgent`` and ``LatentPolicyConfig`` (the training of its policy on that state, beyond the paper), ``ReplayBuffer``.
Attributes are imported lazily so that ``po4ncpa --help`` does not pay for importing torch.
"""

from __future__ import annotations

import importlib
from typing import Any

from .config import PRESETS, LatentPolicyConfig, PO4NCPAConfig

__all__ = ["PO4NCPA", "PO4NCPAConfig", "PRESETS", "EnsembleDynamics", "OpticsDynamics", "Policy",
           "ReplayBuffer", "TrackedConfig", "TrackedController", "LatentPolicyAgent", "LatentPolicyConfig",
           "relative_loss"]
__version__ = "0.1.0"

_LAZY = {"PO4NCPA": ".agent", "ReplayBuffer": ".buffer", "EnsembleDynamics": ".models",
         "Policy": ".models", "relative_loss": ".models", "OpticsDynamics": ".optics_model",
         "TrackedController": ".controller", "TrackedConfig": ".tracked_config",
         "LatentPolicyAgent": ".latent_policy"}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name], __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
