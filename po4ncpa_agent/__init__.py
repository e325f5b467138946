"""PO4NCPA: model-based policy optimisation for focal-plane control of NCPA.

``PO4NCPA`` (the agent, Algorithm 1 of the paper), ``PO4NCPAConfig`` (its hyper-parameters, the
paper's values as defaults), ``EnsembleDynamics`` and ``Policy`` (the networks).
"""

from .agent import PO4NCPA
from .buffer import ReplayBuffer
from .config import PO4NCPAConfig
from .models import EnsembleDynamics, Policy, relative_loss

__all__ = ["PO4NCPA", "PO4NCPAConfig", "EnsembleDynamics", "Policy", "ReplayBuffer",
           "relative_loss"]
__version__ = "0.1.0"
