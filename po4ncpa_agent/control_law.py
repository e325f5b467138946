"""Beyond the paper: the control laws of a tracked controller, a command from the tracked state.

:class:`Integrator` commands ``-gain`` times the state's DM part (the estimated residual);
:class:`LatentActor` is the PO4NCPA policy on the state, trained by back-propagating the imagined
reward through the optics model (:mod:`.latent_policy`). Both take the state the command corrects
(the tracked one, or its forecast for the next frame) and the DM position at its frame, and
return the command before the known dither is added.
"""

from __future__ import annotations

from typing import Callable

import torch
from torch import nn

__all__ = ["Integrator", "LatentActor"]


class Integrator:
    """``-gain`` times the DM part of the state (``dm_part``: the estimator's)."""

    def __init__(self, gain: float, dm_part: Callable[[torch.Tensor], torch.Tensor]):
        if not 0 < gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {gain}")
        self.gain, self._dm_part = float(gain), dm_part

    def __call__(self, state: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        return -self.gain * self._dm_part(state)


class LatentActor(nn.Module):
    """Command ``a = W s + MLP(s)`` of a latent state ``s = (z, d)``: the model's modal state z
    (DM modes, then the extra ones; with ``inputs="dm"`` the DM modes only) and the DM position d
    (action units). Both output layers start at zero, so an untrained actor commands nothing."""

    INPUTS = ("all", "dm")

    def __init__(self, n_modal: int, n_commands: int, hidden: int = 256, inputs: str = "all"):
        super().__init__()
        if hidden < 1:
            raise ValueError("hidden must be >= 1")
        if inputs not in self.INPUTS:
            raise ValueError(f"inputs must be one of {self.INPUTS}, got {inputs!r}")
        self.n_modal, self.n_commands, self.hidden = int(n_modal), int(n_commands), int(hidden)
        self.inputs = inputs
        n_in = (self.n_modal if inputs == "all" else self.n_commands) + self.n_commands
        self.linear = nn.Linear(n_in, n_commands)
        self.mlp = nn.Sequential(nn.Linear(n_in, hidden), nn.Tanh(), nn.Linear(hidden, n_commands))
        for layer in (self.linear, self.mlp[-1]):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, z: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        s = torch.cat([z if self.inputs == "all" else z[..., : self.n_commands], position], dim=-1)
        return self.linear(s) + self.mlp(s)
