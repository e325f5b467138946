"""Beyond the paper: the optics model's state, tracked frame by frame (a controller's estimator).

:class:`TrackedEstimator` keeps the last frames with the DM positions they were taken at and fits
the model's latent state of the newest one (:class:`~.tracked_config.EstimatorConfig`): a fit of
the last ``frames_per_fit`` frames pulled towards the prior (the last state moved by the DM's
known change, and by the frozen-flow forecast's drift with ``forecast``), from each sign
candidate the focal plane needs, the candidate whose images fit the last ``twin_frames`` frames
best kept (the twin check). On standard imaging the candidates are the state and its twin (the
even modes negated); behind a coronagraph, where at small phase the image is second order in
every mode, also their negatives; the diversity fit needs none behind the coronagraphs (the DM's
known change between frames sets the sign), and on standard imaging fits the twin on one tracked
frame in ``DIVERSITY["none"]["twin_every"]``, the state alone on the others.
"""

from __future__ import annotations

import time

import torch

from .frozen_flow import FrozenFlowForecast
from .optics_model import OpticsDynamics
from .refinement import OnlineRefinement, OnlineRefiner
from .tracked_config import DIVERSITY, LINEARISED_CURVATURE_EVERY, EstimatorConfig
from .tracking import DiversityFit, LinearisedFit

__all__ = ["ESTIMATOR_STAGES", "TrackedEstimator"]

ESTIMATOR_STAGES = ("fit", "twin check", "forecast")
"""The estimator's stages in :attr:`TrackedEstimator.stage_seconds`: the tracked fit, the comparison
of the sign candidates, the frozen-flow forecast (the priors' drift, the command state's)."""


class TrackedEstimator:
    """The tracked state of one env's frames.

    Args:
        model: the modal optics model (no zonal stage).
        config: a resolved :class:`EstimatorConfig` (``TrackedConfig.resolve``).
        keep: frames to keep at least (the supervisor's probes and the first fit's).
    """

    def __init__(self, model: OpticsDynamics, config: EstimatorConfig, keep: int = 1):
        if not isinstance(model, OpticsDynamics) or model.zonal_iterations:
            raise ValueError("the tracked controllers need the modal optics model "
                             "(dynamics_model='optics', no zonal stage)")
        if None in (config.fit, config.dither, config.iterations, config.twin_frames):
            raise ValueError("TrackedEstimator takes a resolved EstimatorConfig (TrackedConfig.resolve)")
        extra = model.n_modal - model.n_commands
        if config.extra_modes != extra:
            raise ValueError(f"the config has {config.extra_modes} extra modes, the model {extra}")
        self.model, self.config = model.eval(), config
        self.action_dim = model.n_commands
        self.twin = model.twin_matrix()
        eye = torch.eye(model.n_modal)
        if model.coronagraph in ("perfect", "vortex"):
            self._starts = [eye, self.twin, -eye, -self.twin]
            self.dithered = torch.ones(self.action_dim)
        else:
            self._starts = [eye, self.twin]
            self.dithered = (torch.diagonal(self.twin)[: self.action_dim] < 0).float()
        """The modes the dither moves: those whose sign one frame does not show (SI: the even
        modes, those the twin negates; behind a coronagraph every mode)."""
        self._keep = max(config.frames_per_fit, config.twin_frames, keep)
        self._transition = (FrozenFlowForecast.for_model(model).transition(config.wind)
                            if config.forecast else None)
        self._fit, self._twin_every = None, 1
        if config.fit == "linearised":
            self._fit = LinearisedFit(model, config.iterations, curvature_every=LINEARISED_CURVATURE_EVERY)
        elif config.fit == "diversity":
            plane = DIVERSITY[model.coronagraph]
            self._fit = DiversityFit(model, config.iterations, plane["absolute_weight"],
                                     plane["one_transform"], plane["chord"])
            self._twin_every = plane["twin_every"]
        if config.refinement is not None and not isinstance(config.refinement, OnlineRefinement):
            raise ValueError(f"refinement must be an OnlineRefinement, got {type(config.refinement).__name__}")
        self.refiner = None if config.refinement is None else OnlineRefiner(model, config.refinement)
        self.stage_seconds = dict.fromkeys(ESTIMATOR_STAGES, 0.0)
        if self.refiner is not None:
            self.stage_seconds["refinement"] = 0.0
        self.reset()

    def reset(self) -> None:
        """Forget the episode's frames and state (a refinement's learnt coupling stays)."""
        self._frames: list[torch.Tensor] = []
        self._positions: list[torch.Tensor] = []
        self.state: torch.Tensor | None = None
        """The tracked latent state of the newest frame (None before the first fit)."""
        self._hold_sign = False
        self._fits = 0  # tracked fits this episode: the sign candidates come every _twin_every
        if isinstance(self._fit, LinearisedFit):
            self._fit.reset()

    def observe(self, image: torch.Tensor, position: torch.Tensor) -> None:
        """Keep the newest frame and the DM position (action units) it was taken at."""
        self._frames = (self._frames + [image])[-self._keep:]
        self._positions = (self._positions + [position.clone()])[-self._keep:]

    def start_from_zero(self) -> None:
        """Take a zero state as the last one, the next :meth:`update` a tracked fit from it (an
        acquisition left a small residual: a free fit on its weak diversity often lands on the
        twin)."""
        self.state = torch.zeros(self.model.n_modal)

    def flip(self) -> None:
        """Replace the state by its twin (a lost lock's flip undone), the next fit keeping its sign."""
        self.state = self.state @ self.twin.T
        self._hold_sign = True

    def drop(self) -> None:
        """Forget the state (the acquisition takes the loop back)."""
        self.state = None

    @property
    def frame_position(self) -> torch.Tensor | None:
        """The DM position at the newest frame, the one :attr:`state` describes."""
        return self._positions[-1].clone() if self._positions else None

    @property
    def command_state(self) -> torch.Tensor | None:
        """The state the next command corrects: the tracked state moved one frame ahead by the
        forecast (the tracked state itself without one; None without a state)."""
        if self.state is None:
            return None
        return self.state + self.drift(self._positions[-1])

    def dm_part(self, state: torch.Tensor) -> torch.Tensor:
        """The DM modes of a state: its first K coefficients, or with a refinement's learnt
        coupling the DM change that cancels the state best in pupil phase."""
        if self.refiner is not None and self.refiner.command_matrix is not None:
            return state @ self.refiner.command_matrix
        return state[: self.action_dim]

    def dm(self, commands: torch.Tensor) -> torch.Tensor:
        """The latent offsets (..., P) of DM offsets (..., K): the model's (``pad``), or a
        refinement's learnt coupling once there is one."""
        coupling = None if self.refiner is None else self.refiner.coupling
        if coupling is None:
            return self.model.pad(commands, self.model.n_modal)
        return commands @ coupling

    def drift(self, position: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """The forecast change over one frame of the aberration of ``state`` (default: the
        tracked one) with the DM at ``position`` (zero without a forecast)."""
        if self._transition is None:
            return torch.zeros(self.model.n_modal)
        state = self.state if state is None else state
        aberration = state - self.dm(position)
        return aberration @ self._transition - aberration

    def update(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Fit the newest frame's state: the first fit (every kept frame, from a zero prior) when
        there is none, else the tracked fit. Returns the frames (J, m, m) and their DM offsets
        (J, K) from the newest frame's position."""
        model, cfg = self.model, self.config
        frames, positions = torch.stack(self._frames), torch.stack(self._positions)
        rel = positions - positions[-1]
        if self.state is None:
            if cfg.fit == "diversity":
                self.state = self._fit.fit(frames, self.dm(rel), torch.zeros(1, model.n_modal),
                                           cfg.prior_weight)[0]
            else:
                self.state = model.infer(frames[None], self.dm(rel)[None])[0]
            return frames, rel
        t0 = time.perf_counter()
        drift = self.drift(positions[-2])
        moved = self.dm(positions[-1] - positions[-2])
        # frame j sits at the known DM offset, less the aberration's forecast drift since then
        age = torch.arange(len(frames) - 1, -1, -1, dtype=rel.dtype)[:, None]
        offsets = self.dm(rel) - age * drift
        first = len(frames) - min(cfg.frames_per_fit, len(frames))
        one = not cfg.twin_frames or self._hold_sign or self._fits % self._twin_every != 0
        self._fits += 1
        starts = self._starts[:1] if one else self._starts
        self._hold_sign = False
        if cfg.twin_of == "prior":
            priors = [(self.state + moved + drift) @ m.T for m in starts]
        else:  # the sign candidates of the last estimate, each moved by the known DM change
            priors = [s + moved + self.drift(positions[-2], s)
                      for s in (self.state @ m.T for m in starts)]
        t1 = time.perf_counter()
        self.stage_seconds["forecast"] += t1 - t0
        k = len(frames) - min(cfg.twin_frames, len(frames))
        if self._fit is not None:
            if cfg.fit == "diversity":
                fit = self._fit.fit(frames[first:], offsets[first:], torch.stack(priors), cfg.prior_weight)
            else:
                fit = self._fit.fit(frames[first:], offsets[first:], torch.stack(priors),
                                    cfg.prior_weight, torch.stack(starts))
            t2 = time.perf_counter()
            self.stage_seconds["fit"] += t2 - t1
            if len(fit) > 1:
                if cfg.fit == "linearised" and k <= first:  # the fit's frames are rendered
                    seen = self._fit.observations
                    if k < first:
                        older = self._fit.render(fit[:, None] + offsets[None, k:first])
                        seen = torch.cat([older, seen], dim=1)
                else:
                    seen = self._fit.render(fit[:, None] + offsets[None, k:])
                cost = ((seen - frames[k:].flatten(1)) ** 2).sum(dim=(1, 2))
                fit = fit[int(cost.argmin())][None]
            self.state = fit[0]
            self.stage_seconds["twin check"] += time.perf_counter() - t2
            return frames, rel
        fit = [model.infer(frames[None, first:], offsets[None, first:], iterations=cfg.iterations,
                           twin_restart=False, prior=prior[None], prior_weight=cfg.prior_weight,
                           chord=cfg.chord)[0]
               for prior in priors]
        t2 = time.perf_counter()
        self.stage_seconds["fit"] += t2 - t1
        if len(fit) == 1:
            self.state = fit[0]
        else:
            cost = torch.stack([((model.render(z[None] + offsets[k:]) - frames[k:]) ** 2).sum()
                                for z in fit])
            self.state = fit[int(cost.argmin())]
        self.stage_seconds["twin check"] += time.perf_counter() - t2
        return frames, rel

    def refine(self, frames: torch.Tensor, offsets: torch.Tensor) -> None:
        """With a refinement: keep this frame's fit and refine the coupling when due."""
        t0 = time.perf_counter()
        if self.refiner.add(self.state, frames, offsets):
            self.refiner.refine()
        self.stage_seconds["refinement"] += time.perf_counter() - t0
