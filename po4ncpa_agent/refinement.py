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
that state's frame, and every ``every`` tracked frames takes ``steps`` Adam steps on the
registration on their observation error (the frame rendered at the state moved by the offset
through ``G``, the states held fixed); the tracked fits and the commands then use ``G``: the
fits move the state by the DM's offsets through it, and the command is the DM change that cancels
the state best in pupil phase (least squares with the basis maps' Gram matrix).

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
        every: tracked frames between two refinements.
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
    learnt); with a 2 % shift, 99.17 % without and 99.26 % at lr 2e-3 (0.019 learnt).
    """

    every: int = 20
    steps: int = 20
    lr: float = 5e-4
    batch: int = 16
    capacity: int = 400
    frames: int = 4
    seed: int = 0
    solver: str = "adam"
    warmup: int = 0
    refit: int = 0
    command: str = "projected"

    def __post_init__(self) -> None:
        for name in ("every", "steps", "batch", "capacity", "frames"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"OnlineRefinement.{name} must be an integer >= 1, got {value!r}")
        if not (isinstance(self.lr, (int, float)) and 0 < self.lr < 1):
            raise ValueError(f"OnlineRefinement.lr must be in (0, 1), got {self.lr!r}")
        if self.solver not in ("adam", "lbfgs", "gauss-newton"):
            raise ValueError(f"OnlineRefinement.solver must be 'adam' or 'lbfgs', got {self.solver!r}")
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
            self._inside, self._basis = inside, basis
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
        self._groups: list[tuple[int, torch.Tensor, torch.Tensor]] = []  # (first index, frames, offsets)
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

    @torch.no_grad()
    def set_coupling(self) -> None:
        """:attr:`coupling` and :attr:`command_matrix` from the current registration."""
        g = self._coupling().double()
        if self.settings.command == "pupil":
            # the DM change whose moved maps cancel the state's phase best on the pupil
            maps = self.command_maps().flatten(1).double() * self._inside
            cross = self._basis @ maps.T  # (P, K)
            self.command_matrix = torch.linalg.solve(maps @ maps.T, cross.T).T.float()
        else:
            # the DM change d cancelling a state z best in pupil phase: min |(z + d G)|_Gram
            weighted = self._gram @ g.T  # (P, K)
            self.command_matrix = torch.linalg.solve(g @ weighted, weighted.T).T.float()
        self.coupling = g.float()

    def _coupling(self) -> torch.Tensor:
        """(K, P) the registration's DM coupling: its maps projected on the latent basis."""
        return self.command_maps().flatten(1) @ self._projector

    def add(self, state: torch.Tensor, frames: torch.Tensor, offsets: torch.Tensor) -> bool:
        """Keep the newest ``settings.frames`` of ``frames`` (J, m, m), each with its DM offset
        ``offsets`` (J, K) from ``state`` (P,), the fit's; True when a refinement is due."""
        n = min(self.settings.frames, len(frames))
        self._groups.append((len(self._frames), frames[-n:].detach().clone(), offsets[-n:].detach().clone()))
        for frame, offset in zip(frames[-n:], offsets[-n:]):
            self._states.append(state.detach().clone())
            self._frames.append(frame.detach().clone())
            self._offsets.append(offset.detach().clone())
        excess = len(self._frames) - self.settings.capacity
        if excess > 0:
            del self._states[:excess], self._frames[:excess], self._offsets[:excess]
            self._groups = [(i - excess, f, o) for i, f, o in self._groups if i - excess >= 0]
        self._since += 1
        self._seen += 1
        every = 1 if self._seen <= self.settings.warmup else self.settings.every
        return self._since >= every and len(self._frames) >= self.settings.batch

    def _refit(self) -> None:
        """Re-fit the newest ``settings.refit`` kept states with the current coupling (from each
        state, pulled towards it), on the frames of its tracked fit."""
        if self.coupling is None:
            return
        groups = self._groups[-self.settings.refit:]
        g = self.coupling
        with torch.no_grad():
            idx = [i for i, _, _ in groups]
            frames = torch.stack([f[-2:] for _, f, _ in groups if len(f) >= 2])
            offsets = torch.stack([o[-2:] for _, _, o in groups if len(o) >= 2]) @ g
            states = torch.stack([self._states[i] for i in idx])
            new = self.model.infer(frames, offsets, iterations=2, twin_restart=False,
                                   prior=states, prior_weight=0.003)
            for (i, f, _), z in zip(groups, new):
                for j in range(len(f)):
                    if i + j < len(self._states):
                        self._states[i + j] = z.clone()

    def _gn_cost(self, states, offsets, target, weight, ideal, g):
        image = self.model._image_parts(self.model.phase(states + offsets @ g), ideal)[2].flatten(1)
        return (((image - target) * weight) ** 2).sum()

    @torch.no_grad()
    def _gauss_newton(self, states, frames, offsets) -> torch.Tensor:
        """Levenberg-Marquardt on the registration (6 affine numbers and K gains) over up to
        ``batch`` kept frames at a DM offset from their state, on the state fit's cost (the
        intensity residual, Poisson-like weights); ``steps`` iterations."""
        model = self.model
        moving = offsets.abs().sum(dim=1) > 0
        pool = torch.nonzero(moving)[:, 0]
        pick = pool[torch.randperm(len(pool), generator=self._draw)[: self.settings.batch]]
        states, frames, offsets = states[pick], frames[pick], offsets[pick]
        ideal = model._ideal()
        target = (frames ** 3 + ideal[2]).flatten(1)
        weight = (target.clamp_min(0) + model.floor).rsqrt()
        if not hasattr(self, "_damping"):
            self._damping = 1e-2
        k = model.n_commands
        first = None
        for _ in range(self.settings.steps):
            g = self._coupling()
            current = self._gn_cost(states, offsets, target, weight, ideal, g)
            first = current if first is None else first
            # d G / d affine by central differences, d G / d gain_k = row k of G / (1 + gain_k)
            h, base = 1e-3, self.affine.detach().clone()
            d_aff = []
            for a in range(6):
                self.affine.view(-1)[a] += h
                up = self._coupling()
                self.affine.view(-1)[a] -= 2 * h
                d_aff.append((up - self._coupling()) / (2 * h))
                self.affine.copy_(base)
            d_aff = torch.stack(d_aff)  # (6, K, P)
            unit = g / (1.0 + self.gains)[:, None]  # (K, P)
            v = torch.cat([torch.einsum("nk,akp->npa", offsets, d_aff),
                           (offsets[:, :, None] * unit[None]).transpose(1, 2)], dim=2)  # (N, P, 6+K)
            # the images' derivatives along each parameter's latent direction (N, 6+K, m*m)
            ideal_focal, peak, _ = ideal
            field, focal, image, _ = model._image_parts(model.phase(states + offsets @ g), ideal)
            d_field = (1j * field)[:, None] * model.phase(v.transpose(1, 2)).to(field.dtype)
            d_focal = model._channels(d_field, ideal_focal)  # (N, Q, C, m, m)
            jt = 2 * (focal.conj()[:, None] * d_focal).real.mean(dim=-3) / peak
            jt = jt.flatten(2).transpose(1, 2) * weight[..., None]  # (N, m*m, 6+K)
            residual = (image.flatten(1) - target) * weight
            hess = torch.einsum("nmq,nmr->qr", jt, jt).double()
            grad = torch.einsum("nmq,nm->q", jt, residual).double()
            diag = hess.diagonal().clamp_min(1e-12)
            for _ in range(6):
                step = -torch.linalg.solve(hess + self._damping * torch.diag(diag), grad).float()
                trial_a, trial_g = base + step[:6].view(2, 3), self.gains.detach() + step[6:]
                old_a, old_g = base, self.gains.detach().clone()
                self.affine.copy_(trial_a)
                self.gains.copy_(trial_g)
                new = self._gn_cost(states, offsets, target, weight, ideal, self._coupling())
                if new <= current:
                    self._damping = max(self._damping / 3, 1e-6)
                    break
                self.affine.copy_(old_a)
                self.gains.copy_(old_g)
                self._damping = min(self._damping * 10, 1e6)
        return first / max(1, frames.numel())

    def refine(self) -> float:
        """``settings.steps`` Adam steps on the registration, then :attr:`coupling` and
        :attr:`command_matrix` set to it; returns the last step's loss (the mean squared
        observation error of its batch, before the step)."""
        self._since = 0
        if self.settings.refit:
            self._refit()
        states, frames = torch.stack(self._states), torch.stack(self._frames)
        offsets = torch.stack(self._offsets)
        if self.settings.solver == "gauss-newton":
            loss = self._gauss_newton(states, frames, offsets)
        elif self.settings.solver == "lbfgs":
            idx = torch.randperm(len(frames), generator=self._draw)[: self.settings.batch]
            if not hasattr(self, "_lbfgs"):
                self._lbfgs = torch.optim.LBFGS([self.affine, self.gains], lr=1.0,
                                                max_iter=self.settings.steps, history_size=20,
                                                line_search_fn="strong_wolfe")
            holder = {}

            def closure():
                self._lbfgs.zero_grad(set_to_none=True)
                pred = self.model.render(states[idx] + offsets[idx] @ self._coupling())
                out = ((pred - frames[idx]) ** 2).mean()
                out.backward()
                holder.setdefault("first", out.detach())
                return out

            with torch.enable_grad():
                self._lbfgs.step(closure)
            loss = holder["first"]
        else:
          with torch.enable_grad():
            for _ in range(self.settings.steps):
                idx = torch.randperm(len(frames), generator=self._draw)[: self.settings.batch]
                pred = self.model.render(states[idx] + offsets[idx] @ self._coupling())
                loss = ((pred - frames[idx]) ** 2).mean()
                self._optimizer.zero_grad(set_to_none=True)
                loss.backward()
                self._optimizer.step()
        self.set_coupling()
        self.refinements += 1
        self.last_loss = float(loss.detach())
        return self.last_loss
