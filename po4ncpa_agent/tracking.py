"""Beyond the paper: real-time fits of the tracked optics-model state.

:meth:`OpticsDynamics.infer` fits a state by damped Gauss-Newton with the exact Jacobian of the
images, rebuilt at every iteration: one focal transform per mode and frame (155 modes and two
frames: ~25 ms on one core of the 2-core reference machine), six iterations per fit and one fit
per sign candidate, 150-900 ms per frame. Both fits here fix the focal field's derivative
``dF/dz`` at the unaberrated pupil (:class:`FocalDerivative`, computed once; its relative error
is first order in the residual phase) and keep every image exact.

:class:`DiversityFit` (the default behind the coronagraphs and with an acquisition) fits the
*differences* of consecutive frames. With the field affine in the state, the quadratic term of
every frame's image is the same and cancels in a difference, which is linear in the state
through the DM's known change of the field: one linear least-squares solve per fit, and no sign
candidate behind the coronagraphs, since the known change sets the sign that one frame leaves
open. Where a reference field makes the image itself linear (standard imaging, the vortex's leak)
the newest frame's image joins the solve. Measured over 300 steps of seed 7 with the shipped
policies (``DIVERSITY`` in :mod:`.tracked_config` has the settings): 0.159 % coronagraphic light on
dynamic PC against Gauss-Newton's 0.208 %, at 5.4 against 848 ms per frame. On standard imaging
its second pass keeps the first one's curvature (``chord``), and the twin candidate is fitted on
one frame in three (``TrackedEstimator``): the r0 sweep's ``predict`` at x0.44-0.67 the time.

:class:`LinearisedFit` (the default on standard imaging with the forecast) is damped
Gauss-Newton on the images themselves:

- every trial's images, residual and cost are the model's own (the full non-linear image);
- the image's Jacobian ``2 Re(conj(F) dF/dz) / peak`` takes the exact focal field ``F`` of the
  iterate and the fixed ``dF/dz``: a gradient costs one product with the fixed derivative;
- the curvature ``J^T W J`` is built from the newest frame at the first candidate's prior
  (times the number of frames), and serves every iteration, every sign candidate and the next
  ``curvature_every - 1`` fits (the twin of a state has the same image, so its curvature is the twin map's
  congruence of the first one's: for the Zernike twin of a symmetric pupil, a sign map, one
  Cholesky factor serves all);
- a heavy Levenberg damping (``damping`` times the mean curvature) keeps the steps short;
  trials that raise the exact cost are refused.

The sign candidates are all fitted, in one batch, and compared by their fit of the last frames
(``EstimatorConfig(fit="linearised")``). Measured (300 steps of dynamic SI, seed 7,
mean Strehl over steps 20..; one thread, the machine shared): the shipped latent-state policy
99.54 % against 99.51 % with Gauss-Newton, the state feedback 99.54 % against 99.50 %; over 5000
steps of the held-out seeds, see ``docs/research_notes.md``. A damping of 0.01 / 0.1 / 1 gave the
policy 92.1 / 99.09 / 99.54 %; comparing the candidates' priors instead of their fits lost the
lock (81 %). Behind the perfect coronagraph, where the image is second order in the phase and
its curvature moves with the state, the same fit lost the lock (7-11 % coronagraphic light
against 0.21 %).
"""

from __future__ import annotations

import torch

from ncpa_gym._blas import single_blas_thread

from .optics_model import OpticsDynamics, cube_root

__all__ = ["DiversityFit", "FocalDerivative", "LinearisedFit"]


class FocalDerivative:
    """The images of an optics model's modal states with the focal field's derivative fixed at
    the unaberrated pupil: what :class:`LinearisedFit` and :class:`DiversityFit` share.

    Args:
        model: the modal optics model (no zonal stage); its parameters are read once, so build a
            new fit after changing them.
    """

    def __init__(self, model: OpticsDynamics):
        self.model = model
        with torch.no_grad():
            p, n = model.n_modal, model.amplitude.shape[-1]
            self.maps = torch.cat([model.command_maps, model.extra_maps]).reshape(p, n * n).clone()
            self.ideal = model._ideal()
            field = model.amplitude.to(torch.complex64)
            d_field = 1j * field * self.maps.reshape(p, n, n)  # (P, n, n)
            d_focal = model._channels(d_field, self.ideal[0])  # (P, C, m, m)
            self.channels = d_focal.shape[1]
            # dF/dz as real and imaginary parts (C, m*m, P), and the image Jacobian's factor
            d_focal = d_focal.flatten(2).permute(1, 2, 0)
            self.d_real, self.d_imag = d_focal.real.contiguous(), d_focal.imag.contiguous()
            # the same as (C * m*m * 2, P), interleaved as torch.view_as_real lays out a field
            self.d_pairs = torch.stack([self.d_real, self.d_imag], dim=-2).flatten(0, 2)
            self.d_pairs_t = self.d_pairs.T.contiguous()
            self.scale = 2.0 / (float(self.ideal[1]) * self.channels)

    @torch.no_grad()
    def fields(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Focal fields (..., C * m * m) and images (..., m * m) of modal states x (..., P)."""
        return self.fields_of_phase(x @ self.maps)

    @torch.no_grad()
    def fields_of_phase(self, phase: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`fields` of the pupil phases (..., n * n) ``x @ maps`` of modal states."""
        model, n = self.model, self.model.amplitude.shape[-1]
        phase = phase.unflatten(-1, (n, n))
        field = torch.polar(model.amplitude.expand_as(phase), phase)
        focal = model._channels(field, self.ideal[0])  # (..., C, m, m)
        image = model._intensity(focal, self.ideal[1])
        return focal.flatten(-3), image.flatten(-2)

    @torch.no_grad()
    def render(self, x: torch.Tensor) -> torch.Tensor:
        """Observations ``cbrt(image - ideal image)`` (..., m * m) of modal states x (..., P), as
        :meth:`OpticsDynamics.render`."""
        return cube_root(self.fields(x)[1] - self.ideal[2].flatten())

    def jacobian(self, focal: torch.Tensor, weight: torch.Tensor,
                 out: torch.Tensor | None = None) -> torch.Tensor:
        """The image's Jacobian ``2 Re(conj(F) dF/dz) / (peak C)`` (..., m*m, P) at focal fields
        ``focal`` (..., C, m*m), with ``dF/dz`` the unaberrated pupil's, each pixel's row times
        its ``weight`` (..., m*m), written into ``out`` when given. A field's change ``F1 - F0``
        in place of ``F`` gives the Jacobian of the images' difference."""
        f = focal * (self.scale * weight)[..., None, :]
        real, imag = f.real[..., None], f.imag[..., None]
        # accumulated in place: no (C, m*m, P) temporaries
        jac = torch.mul(real[..., 0, :, :], self.d_real[0], out=out)
        jac.addcmul_(imag[..., 0, :, :], self.d_imag[0])
        for c in range(1, self.channels):
            jac.addcmul_(real[..., c, :, :], self.d_real[c])
            jac.addcmul_(imag[..., c, :, :], self.d_imag[c])
        return jac

    def transpose(self, g: torch.Tensor) -> torch.Tensor:
        """``Re(conj(D) g)`` summed over the pixels, times the Jacobian's factor (..., P), of
        complex ``g`` (..., C, m*m): ``J^T r`` for the Jacobian of :meth:`jacobian` at fields
        ``F`` with unit weights when ``g = F r``, without forming ``J`` (one product with the
        fixed derivative)."""
        return (torch.view_as_real(g).flatten(-3) @ self.d_pairs) * self.scale

    def moved(self, focal: torch.Tensor, step: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Focal fields (..., C, m*m) moved by state changes ``step`` (..., P; broadcast against
        the fields' leading dimensions) through the fixed derivative (``F + D step``: no focal
        transform), and their images (..., m*m)."""
        shift = torch.view_as_complex((step @ self.d_pairs_t).unflatten(-1, (-1, 2)))
        focal = focal + shift.unflatten(-1, focal.shape[-2:])
        return focal, (focal.real ** 2 + focal.imag ** 2).mean(dim=-2) / self.ideal[1]


class LinearisedFit(FocalDerivative):
    """Damped Gauss-Newton fit of an optics model's modal state to a few frames, with the focal
    field's derivative fixed at the unaberrated pupil and one curvature for several frames.

    Args:
        model: the modal optics model (no zonal stage); its parameters are read once, so build a
            new fit after changing them.
        iterations: iterations per fit.
        damping: the steps' Levenberg damping, relative to the mean curvature.
        curvature_every: fits between two rebuilds of the curvature (1: every fit), kept in
            between with its Cholesky factor (:meth:`reset` forgets it).

    Attributes:
        observations: the model's observations (B, J, m*m) of the frames at the states the last
            :meth:`fit` returned, as :meth:`render` gives them (kept for the twin check).
    """

    def __init__(self, model: OpticsDynamics, iterations: int, damping: float = 1.0,
                 curvature_every: int = 1):
        if iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {iterations}")
        if not damping >= 0:
            raise ValueError(f"damping must be >= 0, got {damping}")
        if curvature_every < 1:
            raise ValueError(f"curvature_every must be >= 1, got {curvature_every}")
        super().__init__(model)
        self.iterations, self.damping = int(iterations), float(damping)
        self.curvature_every = int(curvature_every)
        self.reset()

    def reset(self) -> None:
        """Forget the kept curvature (a new episode)."""
        self._kept, self._fits = None, 0

    def _curvature(self, focal: torch.Tensor, weight: torch.Tensor, frames: int) -> torch.Tensor:
        """The weighted curvature ``J^T W J`` (P, P) of ``frames`` frames, each taken as the one
        of focal fields ``focal`` (C, m*m) with weights ``weight`` (m*m,), the focal field's
        derivative fixed at the unaberrated pupil."""
        return gram(self.jacobian(focal, weight)) * frames

    @torch.no_grad()
    def fit(self, frames: torch.Tensor, offsets: torch.Tensor, priors: torch.Tensor,
            prior_weight: float, starts: torch.Tensor) -> torch.Tensor:
        """States (B, P) of the newest of ``frames`` (J, m, m), one per prior of ``priors`` (B, P)
        (the sign candidates: ``priors[c]`` is the last estimate mapped by ``starts[c]`` (B, P, P)
        and moved), frame j being the image of ``z + offsets[j]`` (``offsets`` (J, P)). Each fit
        starts from its prior and is pulled towards it by ``prior_weight * c * |z - prior|^2``
        (c the mean curvature). The curvature is built once, at the first prior, and mapped to the
        other candidates by their ``starts`` (the twin of a state has the same image, so its
        curvature is the twin map's congruence of it)."""
        model = self.model
        target = (frames ** 3 + self.ideal[2]).flatten(1)  # (J, m*m)
        weight = (target.clamp_min(0) + model.floor).rsqrt()
        w2 = weight ** 2
        shape = (self.channels, target.shape[1])

        moves = offsets @ self.maps  # the frames' pupil phases beside the state's

        def evaluate(z):
            """Focal fields (B, J, C, m*m), residuals (B, J, m*m) and fit costs (B,) of z."""
            focal, image = self.fields_of_phase((z @ self.maps)[:, None] + moves)
            residual = image - target
            return focal.unflatten(-1, shape), residual, (residual ** 2 * w2).sum(dim=(1, 2))

        z = priors.clone()
        focal, residual, current = evaluate(z)
        # the image's Jacobian 2 Re(conj(F) dF/dz) / (peak C) of the newest frame at the first
        # prior, weighted; the curvature of all the frames is its own times their number
        if self._fits % self.curvature_every == 0 or self._kept is None or self._kept[1] != prior_weight:
            # kept with the Cholesky factor of the sign-map case, built when first needed
            self._kept = [self._curvature(focal[0, -1], weight[-1], len(frames)), prior_weight, None]
        self._fits += 1
        jtj = self._kept[0]
        scale = jtj.diagonal().mean().clamp_min(1e-12)
        pull = prior_weight * scale
        eye = torch.eye(z.shape[1], dtype=z.dtype)
        shift = ((self.damping + model.ridge) * scale + pull) * eye
        signs = starts.diagonal(dim1=1, dim2=2)
        if (starts - torch.diag_embed(signs)).abs().max() < 1e-6:  # sign maps: S (H + mu) S
            if self._kept[2] is None:
                self._kept[2] = torch.linalg.cholesky(jtj + shift)
            factor = self._kept[2]

            def solve(v):
                return signs * torch.cholesky_solve((signs * v)[..., None], factor)[..., 0]
        else:
            factor = torch.linalg.cholesky(starts @ jtj @ starts.transpose(1, 2) + shift)

            def solve(v):
                return torch.cholesky_solve(v[..., None], factor)[..., 0]
        for _ in range(self.iterations):
            grad = self.transpose((focal * (w2 * residual)[:, :, None]).sum(1))
            grad = grad + pull * (z - priors) + model.ridge * scale * z
            trial = z + solve(-grad)
            t_focal, t_residual, t_fit = evaluate(trial)
            new = t_fit + pull * ((trial - priors) ** 2).sum(dim=1)
            better = new <= current
            z = torch.where(better[:, None], trial, z)
            focal = torch.where(better[:, None, None, None], t_focal, focal)
            residual = torch.where(better[:, None, None], t_residual, residual)
            current = torch.where(better, new, current)
        self.observations = cube_root(residual + target - self.ideal[2].flatten())
        return z



class DiversityFit(FocalDerivative):
    """Fit of an optics model's modal state to the differences of consecutive frames: sequential
    phase diversity solved as a linear problem (beyond the paper).

    With the focal field affine in the state around a linearisation point ``x``
    (``F_j(z) = F_j(x) + D (z - x)``, ``D`` the unaberrated pupil's derivative, the same for every
    frame), the image of frame j is ``|F_j(x) + D d|^2`` and the quadratic term ``|D d|^2`` is
    common to all frames. The difference of two consecutive frames' images is therefore linear
    in ``d = z - x``, through the known change of the focal field between them (the DM's):
    ``I_j - I_k = |F_j(x)|^2 - |F_k(x)|^2 + 2 Re(conj(F_j(x) - F_k(x)) D d) / (peak C)``. Its
    weighted least squares, pulled towards the prior, is one linear solve with no sign
    candidates: the DM's known change sets the sign that a single frame leaves open.

    Behind the perfect coronagraph the image is second order in the phase, and the differences
    alone are the whole fit (``absolute_weight=0``). Where a reference field makes each image
    linear in the state (standard imaging; the vector vortex's leak of the obstructed pupil), and
    where photon noise makes differences noisier than the frames, the newest frame's own image
    joins the solve with ``absolute_weight`` (its Jacobian at the linearisation point).
    ``passes`` solves are made, each relinearised at the last one's state. With ``one_transform``
    (where the focal transform is dear: behind the vortex) a fit makes one transform, the newest
    frame's field at the prior; the other frames' fields and the later passes' are moved from it
    by the fixed derivative (``F + D d``), which is exact to first order in the move. The moved
    fields' differences are then the DM's ``D (o_j - o_k)`` at every pass, and so is their part
    of the curvature: it is built once per fit.

    With ``chord`` the first pass's curvature (built per sign candidate, kept with its LU
    factor) serves the later passes as well: they relinearise the residuals only.

    Args:
        model: the modal optics model (no zonal stage), read once.
        passes: linear solves per fit, each relinearised at the previous one's state.
        absolute_weight: the weight of the newest frame's image beside the differences (0: the
            differences alone).
        one_transform: one focal transform per fit, the other fields moved from it (else
            every frame's field by the transform at every pass).
        chord: the first pass's curvature for every pass (else each pass builds its own).
    """

    def __init__(self, model: OpticsDynamics, passes: int, absolute_weight: float,
                 one_transform: bool = False, chord: bool = False):
        if passes < 1:
            raise ValueError(f"passes must be >= 1, got {passes}")
        if not absolute_weight >= 0:
            raise ValueError(f"absolute_weight must be >= 0, got {absolute_weight}")
        super().__init__(model)
        self.passes, self.absolute_weight = int(passes), float(absolute_weight)
        self.one_transform, self.chord = bool(one_transform), bool(chord)

    @torch.no_grad()
    def fit(self, frames: torch.Tensor, offsets: torch.Tensor, priors: torch.Tensor,
            prior_weight: float) -> torch.Tensor:
        """States (B, P) of the newest of ``frames`` (J >= 2, m, m), one per prior of ``priors``
        (B, P; the sign candidates, each solved on its own), frame j being the image of
        ``z + offsets[j]`` (``offsets`` (J, P)), each started at its prior and pulled towards it
        by ``prior_weight * c * |z - prior|^2`` (c the mean curvature of its first solve)."""
        if len(frames) < 2:
            raise ValueError(f"a diversity fit needs at least two frames, got {len(frames)}")
        model = self.model
        target = (frames ** 3 + self.ideal[2]).flatten(1)  # (J, m*m)
        shape = (self.channels, target.shape[1])
        # differences of consecutive frames; photon-like weights (the variance of a difference
        # is the sum of its frames')
        positive = target.clamp_min(0)
        w2 = (positive[1:] + positive[:-1] + 2 * model.floor).reciprocal()
        newest = (positive[-1] + model.floor).reciprocal() * self.absolute_weight
        n, p = priors.shape
        eye = torch.eye(p, dtype=priors.dtype)
        z, diff = priors.clone(), None
        for k in range(self.passes):
            if not self.one_transform:  # (B, J, C*m*m), (B, J, m*m)
                focal, image = self.fields_of_phase((z @ self.maps)[:, None] + offsets @ self.maps)
                focal = focal.unflatten(-1, shape)
            elif k == 0:
                focal, image = self.fields(z[:, None] + offsets[-1:])
                focal, image = self.moved(focal.unflatten(-1, shape), offsets - offsets[-1])
            else:
                focal, image = self.moved(focal, step[:, None])
            change = focal[:, 1:] - focal[:, :-1]
            residual = target[1:] - target[:-1] - image[:, 1:] + image[:, :-1]
            if k == 0 or not self.chord:
                if diff is None or not self.one_transform:  # moved fields keep their differences
                    diff = self.jacobian(change, w2.sqrt()).flatten(1, 2)
                    diff_normal = gram(diff)
                lhs = diff_normal
                rhs = ((residual * w2.sqrt()).flatten(1)[:, None] @ diff)[:, 0]
                if self.absolute_weight:
                    # the newest image's weighted Jacobian beside its weighted residual: one Gram
                    # matrix holds both sides of its normal equations
                    system = torch.empty(n, target.shape[1], p + 1)
                    self.jacobian(focal[:, -1], newest.sqrt(), out=system[..., :p])
                    system[..., p] = (target[-1] - image[:, -1]) * newest.sqrt()
                    normal = gram(system)
                    lhs, rhs = lhs + normal[:, :p, :p], rhs + normal[:, :p, p]
                scale = lhs.diagonal(dim1=1, dim2=2).mean(dim=1).clamp_min(1e-12)[:, None]
                pull = prior_weight * scale if k == 0 else pull
                factor = torch.linalg.lu_factor(lhs + (pull + model.ridge * scale)[..., None] * eye)
            else:  # the first pass's curvature; J^T W r through the fixed derivative, one product
                g = (change * (residual * w2)[:, :, None]).sum(dim=1)
                if self.absolute_weight:
                    g = g + focal[:, -1] * ((target[-1] - image[:, -1]) * newest)[:, None]
                rhs = self.transpose(g)
            rhs = rhs - pull * (z - priors) - model.ridge * scale * z
            step = torch.linalg.lu_solve(*factor, rhs[..., None])[..., 0]
            z = z + step
        return z


def gram(rows: torch.Tensor) -> torch.Tensor:
    """``A^T A`` (..., P, P) of matrices ``rows`` (..., R, P), float32 on the CPU, by NumPy's GEMM
    on one BLAS thread: on the 2-core reference CPU it took 0.55-0.6 x torch's one-thread time
    for 1089 x 155 and 2178 x 155 (2.3 / 4.5 against 4.1 / 7.8 ms, the machine shared)."""
    a = rows.numpy()
    with single_blas_thread():
        return torch.from_numpy(a.swapaxes(-1, -2) @ a)
