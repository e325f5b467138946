"""Beyond the paper: online refinement of a tracked controller's DM model on its own frames.

:class:`~.controller.TrackedController` builds its :class:`~.optics_model.OpticsDynamics` from
the bench's nominal calibration, and a bench is never its design (``docs/bench_errors.md``): with
a DM gain error or a shifted DM, a command does not move the pupil phase the way the model's
command maps say. The model's latent state is a residual phase on a fixed basis (the nominal DM
modes and the extra Zernike modes); what a bench error changes is how a DM command moves it.
With ``refinement=OnlineRefinement(...)`` the controller learns that: a command ``d`` moves the
state by ``d @ G``, the DM's coupling ``G`` (K x P) the least-squares projection on the latent
basis of the nominal DM maps through a registration (the maps resampled through an affine map of
the pupil: shift, rotation, magnification, shear, 6 numbers, bilinear interpolation, zero beyond
the moved DM's footprint; and a gain per mode). Nominally ``G = [I, 0]`` (``OpticsDynamics.pad``).

The controller keeps its recent frames, each with its tracked state and the DM's offset since
that state's frame, and takes ``steps`` Adam steps on the registration on their observation error
(the frame rendered at the state moved by the offset through ``G``, the states held fixed) after
each of its first ``warmup`` tracked frames, then every ``every`` tracked frames; the tracked fits
and the commands then use ``G``: the fits move the state by the DM's offsets through it, and the
command is the DM change that cancels the state best in pupil phase (least squares with the basis
maps' Gram matrix).

What did not work (a 5 % DM shift, episodes of seeds 0-15; 98.49 % Strehl without refinement):
refining the command maps themselves with the states held fixed, as the training's
``_refine_optics`` does. Free per-pixel maps gave 98.20 / 96.99 / 93.83 % at lr 3e-4 / 1e-3 /
3e-3, the same registration of the maps 87.26 %: the command maps carry the state's residual as
well as the DM's moves, so moving them to fit the DM also moves the aberration the state holds.

The frames and the learnt coupling outlive an episode: the bench's errors are the same on every
episode, so a controller on one bench learns it over a run (the static protocol's episodes are
short, 20 frames; a new episode starts the tracking again, not the learning).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .optics_model import OpticsDynamics

__all__ = ["OnlineRefinement", "OnlineRefiner"]


@dataclass(frozen=True)
class OnlineRefinement:
    """Settings of the online refinement (beyond the paper).

    Args:
        warmup: the first tracked frames (of the controller's life, not of an episode) after
            each of which it refines; 0: none.
        every: tracked frames between two refinements after the warm-up.
        steps: Adam steps per refinement.
        lr: Adam's learning rate on the registration (the affine map's coefficients, in
            units of the pupil's half width, and the modes' relative gains).
        batch: frames per Adam step, drawn at random (seeded) from the kept ones.
        capacity: frames kept, the newest (each with its state and offset).
        frames: frames stored per tracked frame, the newest and its predecessors (each frame is
            stored again with every later state while it stays in this window; the newest,
            at no DM offset from its state, says nothing of the coupling).
        seed: seed of the batches' draw.

    The defaults were chosen on episodes of seeds 0-15 of static SI (16 episodes, the runs'
    mean final Strehl): with a 5 % DM shift, 98.49 % without refinement, 98.36 % at lr 2e-3 and
    10 steps (the shift learnt, 0.038 of the pupil, then the loop lost two episodes late in the
    run as the registration wandered), 98.55 % at lr 5e-4 and 20 steps (0.033 of the pupil
    learnt); with a 2 % shift, 99.17 % without and 99.26 % at lr 2e-3 (0.019 learnt). The
    warm-up (refining after each of the first 28 tracked frames, two episodes) was chosen on the
    same seeds at a 2 % shift: 99.29 % with it, 99.25 % without (99.17 % unrefined, 99.49 % with
    no error); ``docs/research_notes.md`` has the designs measured no better.
    """

    warmup: int = 28
    every: int = 20
    steps: int = 20
    lr: float = 5e-4
    batch: int = 16
    capacity: int = 400
    frames: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        for name in ("every", "steps", "batch", "capacity", "frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"OnlineRefinement.{name} must be an integer >= 1, got {value!r}")
        if isinstance(self.warmup, bool) or not isinstance(self.warmup, int) or self.warmup < 0:
            raise ValueError(f"OnlineRefinement.warmup must be an integer >= 0, got {self.warmup!r}")
        if not (isinstance(self.lr, (int, float)) and 0 < self.lr < 1):
            raise ValueError(f"OnlineRefinement.lr must be in (0, 1), got {self.lr!r}")
        if self.batch > self.capacity:
            raise ValueError(f"OnlineRefinement.batch ({self.batch}) must not exceed its capacity "
                             f"({self.capacity})")


class OnlineRefiner:
    """The kept frames of one controller, its DM registration and the registration's Adam state;
    :attr:`coupling` and :attr:`command_matrix` are the controller's, None until a refinement."""

    def __init__(self, model: OpticsDynamics, settings: OnlineRefinement):
        if not isinstance(settings, OnlineRefinement):
            raise ValueError(f"refinement must be an OnlineRefinement, got {type(settings).__name__}")
        self.model, self.settings = model, settings
        with torch.no_grad():
            self._nominal = model.command_maps.detach().clone()[:, None]  # (K, 1, n, n)
            inside = (model.amplitude.detach() > 0).flatten().double()
            basis = torch.cat([model.command_maps, model.extra_maps]).detach().flatten(1).double()
            basis = basis * inside  # the phase counts on the pupil only
            self._gram = basis @ basis.T  # (P, P): pupil phase products of the basis maps
            self._projector = torch.linalg.solve(self._gram, basis).T.float()  # (n*n, P)
        self.affine = torch.eye(2, 3).requires_grad_(True)
        self.gains = torch.zeros(model.n_commands, requires_grad=True)
        self._optimizer = torch.optim.Adam([self.affine, self.gains], lr=settings.lr)
        self._draw = torch.Generator().manual_seed(settings.seed)
        self._states: list[torch.Tensor] = []
        self._frames: list[torch.Tensor] = []
        self._offsets: list[torch.Tensor] = []
        self._since = 0  # tracked frames since the last refinement
        self._seen = 0  # tracked frames in all
        self.coupling: torch.Tensor | None = None
        self.command_matrix: torch.Tensor | None = None
        self.refinements = 0
        self.last_loss = float("nan")

    def __len__(self) -> int:
        return len(self._frames)

    def command_maps(self) -> torch.Tensor:
        """(K, n, n) the nominal maps through the registration: sampled at the affine image of
        each pupil point (``grid_sample``'s coordinates, -1 and 1 the grid's edges) and scaled
        by ``1 + gains``."""
        k, _, n, _ = self._nominal.shape
        grid = torch.nn.functional.affine_grid(self.affine.expand(k, 2, 3), [k, 1, n, n],
                                               align_corners=False)
        moved = torch.nn.functional.grid_sample(self._nominal, grid, align_corners=False)
        return (1.0 + self.gains)[:, None, None] * moved[:, 0]

    def _coupling(self) -> torch.Tensor:
        """(K, P) the registration's DM coupling: its maps projected on the latent basis."""
        return self.command_maps().flatten(1) @ self._projector

    def add(self, state: torch.Tensor, frames: torch.Tensor, offsets: torch.Tensor) -> bool:
        """Keep the newest ``settings.frames`` of ``frames`` (J, m, m), each with its DM offset
        ``offsets`` (J, K) from ``state`` (P,), the fit's; True when a refinement is due (after
        each of the first ``settings.warmup`` tracked frames, then every ``settings.every``, once
        ``settings.batch`` frames are kept)."""
        n = min(self.settings.frames, len(frames))
        for frame, offset in zip(frames[-n:], offsets[-n:]):
            self._states.append(state.detach().clone())
            self._frames.append(frame.detach().clone())
            self._offsets.append(offset.detach().clone())
        excess = len(self._frames) - self.settings.capacity
        if excess > 0:
            del self._states[:excess], self._frames[:excess], self._offsets[:excess]
        self._since += 1
        self._seen += 1
        every = 1 if self._seen <= self.settings.warmup else self.settings.every
        return self._since >= every and len(self._frames) >= self.settings.batch

    def refine(self) -> float:
        """``settings.steps`` Adam steps on the registration, then :attr:`coupling` and
        :attr:`command_matrix` set to it; returns the last step's loss (the mean squared
        observation error of its batch, before the step)."""
        self._since = 0
        states, frames = torch.stack(self._states), torch.stack(self._frames)
        offsets = torch.stack(self._offsets)
        with torch.enable_grad():
            for _ in range(self.settings.steps):
                idx = torch.randperm(len(frames), generator=self._draw)[: self.settings.batch]
                pred = self.model.render(states[idx] + offsets[idx] @ self._coupling())
                loss = ((pred - frames[idx]) ** 2).mean()
                self._optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self._optimizer.step()
        with torch.no_grad():
            g = self._coupling().double()
            # the DM change d cancelling a state z best in pupil phase: min |(z + d G)|_Gram
            weighted = self._gram @ g.T  # (P, K)
            self.command_matrix = torch.linalg.solve(g @ weighted, weighted.T).T.float()
            self.coupling = g.float()
        self.refinements += 1
        self.last_loss = float(loss.detach())
        return self.last_loss
