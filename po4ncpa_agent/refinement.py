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

With ``reregister=True`` (beyond the paper, and beyond the coupling above) the learnt registration
goes further: at the first episode start after the warm-up the controller rebuilds its model on it
(:func:`reregistered_model`). The DM's modes are the design's (Noll-normalised Zernike polynomials
over the D circle, each at its nominal stroke) evaluated where the registration puts each pupil
point, zero beyond the DM's circle; the latent basis is the nominal one plus the new maps' part
outside it (an orthonormal basis of that residual, most of it the step at the moved DM's rim,
which the projection on the nominal basis loses); the coupling is then exact and the command the
least-squares one on that basis. No refinement after it. On a 2 % DM shift a quarter of the moved
maps' energy lies outside the nominal basis; the same construction on the bench's true
registration recovers 74 % of the shift's loss, on the learnt one 71.5 % (60 held-out episodes;
the default refinement 41 %), and with no error or a 10 % DM gain error the rebuilt model is not
taken (it must predict the kept frames better than the nominal one): 99.531 / 99.501 % against
the unrefined 99.532 / 99.501 % (``docs/research_notes.md``, "Online refinement: the perfectly
calibrated anchor and a re-registered basis").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .optics_model import OpticsDynamics

__all__ = ["OnlineRefinement", "OnlineRefiner", "design_strokes", "registered_command_maps",
           "reregistered_model"]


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
        reregister: beyond the paper: at the first episode start after the warm-up, rebuild the
            model's DM maps and latent basis on the learnt registration (:func:`reregistered_model`;
            the module's docstring), then refine no more.
        reregister_gains: with ``reregister``, whether the rebuilt maps carry the learnt per-mode
            gains (else the registration's affine map alone; at a 2 % DM shift, seeds 0-15:
            99.395 % with them, 99.353 % without).

    With ``reregister`` the re-registered model is taken only where it predicts the kept frames
    better than the nominal model (:meth:`OnlineRefiner.observation_error`, the states held
    fixed); else the controller goes back to the nominal model's own coupling and refines no
    more. (A gate on the registered maps' part outside the nominal basis, 0.1, was tried first:
    the spurious registrations learnt with no error reach 0.15 on held-out seeds, and the
    re-registered model there cost 0.13 point.)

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
    reregister: bool = False
    reregister_gains: bool = True

    def __post_init__(self) -> None:
        for name in ("reregister", "reregister_gains"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"OnlineRefinement.{name} must be True or False, got {getattr(self, name)!r}")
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
        self.frozen = False
        """A re-registered controller's refiner: a fixed coupling, no frames kept, no refinement."""
        self.registration: dict | None = None
        """After a re-registration (on the new model's refiner): the affine map and gains used."""

    @property
    def reregistration_due(self) -> bool:
        """``settings.reregister`` and the warm-up's refinements done (and not yet re-registered)."""
        return (self.settings.reregister and not self.frozen and self.refinements > 0
                and self._seen >= self.settings.warmup)

    def freeze(self, coupling: torch.Tensor | None, command_matrix: torch.Tensor | None,
               registration: dict) -> None:
        """Fix :attr:`coupling` and :attr:`command_matrix` (a re-registered model's, or None: the
        model's own); no more learning, no frames kept."""
        self.coupling = None if coupling is None else coupling.float()
        self.command_matrix = None if command_matrix is None else command_matrix.float()
        self.frozen, self.registration = True, registration
        self._states, self._frames, self._offsets = [], [], []

    def __len__(self) -> int:
        return len(self._frames)

    @torch.no_grad()
    def observation_error(self, model: OpticsDynamics | None = None, coupling: torch.Tensor | None = None,
                          chunk: int = 64) -> float:
        """Mean squared error of the kept frames rendered by ``model`` (default: this refiner's)
        at their states (zero on any latent mode beyond them) moved by their DM offsets through
        ``coupling`` (default: the model's own, ``pad``); nan with no frames kept."""
        if not self._frames:
            return float("nan")
        model = self.model if model is None else model
        states, frames = torch.stack(self._states), torch.stack(self._frames)
        offsets = torch.stack(self._offsets)
        states = torch.nn.functional.pad(states, (0, model.n_modal - states.shape[1]))
        moves = model.pad(offsets, model.n_modal) if coupling is None else offsets @ coupling
        total = 0.0
        for i in range(0, len(frames), chunk):
            pred = model.render(states[i:i + chunk] + moves[i:i + chunk])
            total += float(((pred - frames[i:i + chunk]) ** 2).sum())
        return total / frames.numel()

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
        ``settings.batch`` frames are kept; never once frozen)."""
        if self.frozen:
            return False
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


def _zernike(first_noll: int, num_modes: int, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """(num_modes, len(x)) the design's DM modes (``ncpa_gym.optics.zernike_modes``: Noll-normalised
    over the D circle, zero beyond it) at the points (x, y), in metres."""
    import hcipy

    from ncpa_gym.optics import zernike_modes

    return zernike_modes(hcipy.CartesianGrid(hcipy.UnstructuredCoords([x, y])), first_noll, num_modes)


def _pupil_coordinates(n: int) -> tuple[np.ndarray, np.ndarray]:
    from ncpa_gym.optics import make_pupil_grid

    grid = make_pupil_grid(n)
    return np.asarray(grid.x, dtype=np.float64), np.asarray(grid.y, dtype=np.float64)


def design_strokes(model: OpticsDynamics) -> np.ndarray:
    """(K,) the scale of each of the model's command maps on its design mode (``-z_max`` rad per
    unit action, ``OpticsDynamics.from_env``'s maps); a ValueError where the maps are not scaled
    design modes (a trained or refined model, or one without ``first_noll``)."""
    if model.first_noll is None:
        raise ValueError("re-registration needs the model's first_noll (the DM modes' Noll indices)")
    n, k = model.amplitude.shape[-1], model.n_commands
    x, y = _pupil_coordinates(n)
    design = _zernike(model.first_noll, k, x, y)  # (K, n*n)
    maps = model.command_maps.detach().double().flatten(1).numpy()
    strokes = (maps * design).sum(1) / (design * design).sum(1)
    error = np.linalg.norm(maps - strokes[:, None] * design) / np.linalg.norm(maps)
    if not error < 1e-4:
        raise ValueError(f"re-registration needs command maps that are the design's DM modes times a "
                         f"stroke (OpticsDynamics.from_env); these differ by {error:.2g} (relative)")
    return strokes


def registered_command_maps(model: OpticsDynamics, affine, gains=None) -> torch.Tensor:
    """(K, n, n) the DM's command maps at a registration, as the design makes them: pupil point u
    (in ``affine_grid``'s units, the grid's half width; ``OnlineRefiner.command_maps``' convention)
    sees the DM's point ``affine[:, :2] @ u + affine[:, 2]``, where each map is its design mode
    (:func:`design_strokes`) evaluated (zero beyond the DM's circle), times ``1 + gains``."""
    from ncpa_gym.optics import TELESCOPE_DIAMETER

    n, k = model.amplitude.shape[-1], model.n_commands
    a = np.asarray(torch.as_tensor(affine).detach().double())
    if a.shape != (2, 3) or not np.isfinite(a).all():
        raise ValueError(f"affine must be a finite (2, 3) map, got shape {a.shape}")
    x, y = _pupil_coordinates(n)
    half = TELESCOPE_DIAMETER / 2  # the pupil grid spans D
    u = np.stack([x, y]) / half
    v = a[:, :2] @ u + a[:, 2:3]
    maps = design_strokes(model)[:, None] * _zernike(model.first_noll, k, half * v[0], half * v[1])
    if gains is not None:
        maps = maps * (1.0 + np.asarray(torch.as_tensor(gains).detach().double()))[:, None]
    return torch.as_tensor(maps, dtype=torch.float32).reshape(k, n, n)


def reregistered_model(model: OpticsDynamics, maps: torch.Tensor, tol: float = 1e-3,
                       ) -> tuple[OpticsDynamics, torch.Tensor, torch.Tensor, dict]:
    """The model re-based on DM maps ``maps`` (K, n, n): its latent basis the nominal one (the
    model's command and extra maps) plus an orthonormal basis of the maps' part outside it on the
    pupil (the singular directions above ``tol`` times the largest; 0.01 rad RMS per unit, as
    the extra maps), appended to the extra maps; the coupling ``G`` (K, P') that makes a command's
    pupil phase exactly (up to piston and the dropped directions), and the least-squares command
    matrix (P', K) on the new basis. Returns (model, coupling, command_matrix, info) with info's
    ``residual`` (the maps' relative part outside the nominal basis), ``added`` (maps added) and
    ``coupling_error`` (relative)."""
    n, k = model.amplitude.shape[-1], model.n_commands
    if tuple(maps.shape) != (k, n, n):
        raise ValueError(f"maps must be ({k}, {n}, {n}), got {tuple(maps.shape)}")
    inside = (model.amplitude.detach() > 0).flatten()
    nominal = torch.cat([model.command_maps, model.extra_maps]).detach().flatten(1).double()[:, inside]
    target = maps.detach().double().flatten(1)[:, inside]
    design = torch.cat([nominal, torch.ones(1, nominal.shape[1], dtype=torch.float64)])  # piston too
    coefficients = torch.linalg.lstsq(design.T, target.T).solution.T  # (K, P + 1)
    residual = target - coefficients @ design
    centred = target - target.mean(1, keepdim=True)
    info = {"residual": float(residual.norm() / centred.norm())}
    parts, added = [coefficients[:, :-1]], torch.zeros(0, n, n)
    if info["residual"] > 1e-6:
        _, sv, vh = torch.linalg.svd(residual, full_matrices=False)
        keep = sv > tol * sv[0]
        scale = 0.01 * float(inside.sum()) ** 0.5  # 0.01 rad RMS over the pupil per unit
        flat = torch.zeros(int(keep.sum()), n * n, dtype=torch.float64)
        flat[:, inside] = vh[keep] * scale
        added = flat.float().reshape(-1, n, n)
        parts.append(residual @ vh[keep].T / scale)
    info["added"] = int(added.shape[0])
    extra = torch.cat([model.extra_maps.detach(), added])
    out = OpticsDynamics(model.amplitude.detach(), model.command_maps.detach(), extra, model.m1.detach(),
                         model.m2.detach(), coronagraph=model.coronagraph, vortex_optics=model.vortex_optics,
                         iterations=model.iterations, ridge=model.ridge, floor=model.floor,
                         first_noll=model.first_noll)
    coupling = torch.cat(parts, dim=1)  # (K, P')
    basis = torch.cat([out.command_maps, out.extra_maps]).detach().flatten(1).double()[:, inside]
    error = coupling @ basis - target
    info["coupling_error"] = float((error - error.mean(1, keepdim=True)).norm() / centred.norm())
    gram = basis @ basis.T
    weighted = gram @ coupling.T  # (P', K): the DM change cancelling z best, min |z + d G|_Gram
    command_matrix = torch.linalg.solve(coupling @ weighted, weighted.T).T
    return out.eval(), coupling.float(), command_matrix.float(), info
