"""An optics-structured dynamics model: ``dynamics_model="optics"`` (an option beyond the paper).

The paper's dynamics model is a CNN ensemble (``models.EnsembleDynamics``). This one has the
structure of the instrument instead: the image is the squared modulus of a Fourier transform of
the pupil field ``A exp(i phi)`` (through a perfect coronagraph on PC envs, through the two
charges of the vector vortex on VVC envs, as the env's own factored operators), with the residual
phase ``phi = sum_k z_k B_k`` carried by a latent modal state ``z``. A command moves the state
exactly, ``z_{t+1} = z_t + a_t`` on the commanded modes, so the model is non-linear in the
command to all orders (EFC's linear field response is its first-order term).

What it learns and what it is given:

- **Given (the bench calibration)**: the focal sampling (pixels per lambda/D and field of view,
  as Fourier matrices), the starting values of the pupil amplitude ``A`` and of the phase maps of
  the commanded modes (the DM's calibrated mode maps times its stroke), and ``M`` extra Zernike
  maps beyond the DM for the aberration the DM cannot reach. This is the same knowledge the
  classical focal-plane methods use.
- **Learned from the recorded transitions**: ``A`` and every map, refined by Adam on the
  prediction error (:meth:`refine_loss`).
- **Inferred, not encoded**: the state ``z`` of a transition is the damped Gauss-Newton
  least-squares fit of the model's images to the observed frames, each frame offset by the known
  command history (:meth:`infer`). With two frames and the command between them this is
  sequential phase diversity: a single frame cannot tell a phase from its twin (even part
  negated), the pair can, which is how the model knows the sign of the even modes.

The model has no reward of its own; the agent scores its images with ``env.reward_fn``.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .models import frozen

__all__ = ["OpticsDynamics", "cube_root", "episode_offsets", "fit_episode", "track_episode"]


def cube_root(x: torch.Tensor) -> torch.Tensor:
    """``sign(x) (|x| + 1e-9)^(1/3)``: the observation transform with a finite gradient at 0."""
    return torch.sign(x) * (x.abs() + 1e-9) ** (1.0 / 3.0)


class OpticsDynamics(nn.Module):
    """Images from a latent modal phase; the state fitted to frames by Gauss-Newton.

    Parameters
    ----------
    aperture:
        (n, n) starting pupil amplitude.
    command_maps:
        (K, n, n) starting phase (rad) of a unit action on each commanded mode.
    extra_maps:
        (M, n, n) starting phase maps of the uncommanded latent modes (may be empty).
    m1, m2:
        Fourier matrices, focal field ``F = m1 @ E @ m2`` for a pupil field E (n, n).
    coronagraph:
        ``"none"`` (standard imaging), ``"perfect"`` (the field's projection on the unaberrated
        pupil field is removed before imaging) or ``"vortex"`` (the charge-2 vector vortex and
        its Lyot stop: the mean of the images of the two charges, see ``vortex_optics``).
    iterations:
        Gauss-Newton iterations of :meth:`infer` from a zero state.
    ridge:
        Tikhonov weight on ``z`` in the fit, relative to the mean curvature.
    vortex_optics:
        ``"vortex"`` only: the ``ncpa_gym.optics.build_optics`` sampling of the VVC path
        (``pupil_pixels``, ``pixels_per_lambda_d``, ``field_of_view``), whose factored
        pupil-to-focal operators (fixed, the bench calibration) the model uses. They are rebuilt
        from it, not saved in ``state_dict`` (12 MB at 48 pupil pixels), so a checkpoint stays
        small.
    first_noll:
        Noll index of the first DM mode (the extra modes follow the DM's), as the env's
        ``first_noll``; None when unknown (checkpoints saved before it was kept). Only
        :meth:`radial_orders` needs it.
    """

    CORONAGRAPHS = ("none", "perfect", "vortex")
    FOCAL_PLANES = {"SI": "none", "PC": "perfect", "VVC": "vortex"}
    """The model's ``coronagraph`` for each ``ncpa_gym`` focal plane."""

    def __init__(self, aperture: torch.Tensor, command_maps: torch.Tensor,
                 extra_maps: torch.Tensor, m1: torch.Tensor, m2: torch.Tensor,
                 coronagraph: str = "none", iterations: int = 8, ridge: float = 1e-4,
                 floor: float = 1e-3, zonal_iterations: int = 0,
                 vortex_optics: dict | None = None, first_noll: int | None = None):
        super().__init__()
        if coronagraph not in self.CORONAGRAPHS:
            raise ValueError(f"coronagraph must be one of {self.CORONAGRAPHS}, got {coronagraph!r}")
        if (coronagraph == "vortex") != (vortex_optics is not None):
            raise ValueError("vortex_optics is needed by, and only by, coronagraph='vortex'")
        n = aperture.shape[-1]
        if command_maps.shape[1:] != (n, n) or extra_maps.shape[1:] != (n, n):
            raise ValueError("the maps must have the aperture's (n, n) shape")
        if iterations < 1:
            raise ValueError("iterations must be >= 1")
        if first_noll is not None and first_noll < 1:
            raise ValueError(f"first_noll must be None or >= 1, got {first_noll}")
        self.coronagraph = coronagraph
        self.first_noll = None if first_noll is None else int(first_noll)
        self.iterations = int(iterations)
        self.ridge = float(ridge)
        self.floor = float(floor)
        self.n_commands = int(command_maps.shape[0])
        self.n_extra = int(extra_maps.shape[0])
        self.n_modal = self.n_commands + self.n_extra
        self.zonal_iterations = int(zonal_iterations)
        self.n_pixels = n * n if self.zonal_iterations else 0
        self.amplitude = nn.Parameter(aperture.float().clone())
        self.command_maps = nn.Parameter(command_maps.float().clone())
        self.extra_maps = nn.Parameter(extra_maps.float().clone())
        self.register_buffer("m1", m1.to(torch.complex64).clone())
        self.register_buffer("m2", m2.to(torch.complex64).clone())
        self.vortex_optics = None if vortex_optics is None else dict(vortex_optics)
        if vortex_optics is not None:
            self._register_vortex(n)

    def _register_vortex(self, n: int) -> None:
        """The env's factored vortex operators (``ncpa_gym.optics.Optics.vortex_left``...) as
        non-persistent buffers, checked against this model's pupil and focal shapes."""
        from ncpa_gym.optics import build_optics

        keys = {"pupil_pixels", "pixels_per_lambda_d", "field_of_view"}
        if set(self.vortex_optics) != keys:
            raise ValueError(f"vortex_optics must have the keys {sorted(keys)}, got "
                             f"{sorted(self.vortex_optics)}")
        optics = build_optics(self.vortex_optics["pupil_pixels"], "VVC",
                              self.vortex_optics["pixels_per_lambda_d"],
                              self.vortex_optics["field_of_view"])
        if optics.aperture.size != n * n or optics.m1.shape != tuple(self.m1.shape):
            raise ValueError(f"vortex_optics {self.vortex_optics} do not match the model's "
                             f"{n} x {n} pupil and {tuple(self.m1.shape)} focal transform")
        basis_v, basis_u = optics.vortex_basis
        for name, value in (("vortex_pixels", optics.vortex_pixels),
                            ("vortex_left", optics.vortex_left),
                            ("vortex_right", optics.vortex_right),
                            ("vortex_basis_v", basis_v), ("vortex_basis_u", basis_u)):
            self.register_buffer(name, torch.as_tensor(np.array(value)), persistent=False)

    @property
    def n_latent(self) -> int:
        """Modal coefficients, then (with ``zonal_iterations``) a pupil phase map of n*n pixels."""
        return self.n_modal + self.n_pixels

    # ------------------------------------------------------------------------------- building
    @classmethod
    def from_env(cls, env, extra_modes: int = 50, **kwargs) -> "OpticsDynamics":
        """The model started at the calibration of an ``ncpa_gym`` env (SI, PC or VVC).

        Reads what a bench has calibrated: the pupil amplitude, the DM mode maps and stroke, the
        focal sampling and the kind of coronagraph; never the aberration.
        """
        core = getattr(env.unwrapped, "core", None)
        if core is None:
            raise ValueError("the optics model needs an ncpa_gym env (env.unwrapped.core)")
        kind = core.optics.focal_type
        if kind not in cls.FOCAL_PLANES:
            raise ValueError(f"the optics model supports the focal planes "
                             f"{sorted(cls.FOCAL_PLANES)}, not {kind}")
        if extra_modes < 0:
            raise ValueError("extra_modes must be >= 0")
        from ncpa_gym.optics import make_pupil_grid, zernike_modes

        cfg, n = core.config, core.config.pupil_pixels
        aperture = torch.as_tensor(core.optics.aperture, dtype=torch.float32).reshape(n, n)
        # phase = screen - dm @ modes and dm += a * z_max: a unit action adds -z_max * mode.
        modes = torch.as_tensor(np.array(core.dm_modes_rad), dtype=torch.float32)
        z_max = torch.as_tensor(np.array(core.z_max), dtype=torch.float32)
        command_maps = (-z_max[:, None] * modes).reshape(-1, n, n)
        # Extra maps at 10 mrad RMS per unit, the scale of the fitting error's coefficients.
        extra = (zernike_modes(make_pupil_grid(n), cfg.first_noll + cfg.num_modes, extra_modes)
                 if extra_modes else np.zeros((0, n * n)))
        extra_maps = torch.as_tensor(0.01 * extra, dtype=torch.float32).reshape(-1, n, n)
        vortex = ({"pupil_pixels": n, "pixels_per_lambda_d": cfg.pixels_per_lambda_d,
                   "field_of_view": cfg.field_of_view} if kind == "VVC" else None)
        return cls(aperture, command_maps, extra_maps, torch.as_tensor(core.optics.m1),
                   torch.as_tensor(core.optics.m2), coronagraph=cls.FOCAL_PLANES[kind],
                   vortex_optics=vortex, first_noll=cfg.first_noll, **kwargs)

    @property
    def meta(self) -> dict:
        """What :meth:`from_state_dict` needs beside the ``state_dict`` (saved with it)."""
        return {"coronagraph": self.coronagraph, "vortex_optics": self.vortex_optics,
                "first_noll": self.first_noll}

    def radial_orders(self) -> torch.Tensor:
        """(P,) Zernike radial orders of the modal state's coefficients (the DM modes from Noll
        ``first_noll`` on, then the extra modes after them, as :meth:`from_env` builds them)."""
        if self.first_noll is None:
            raise ValueError("this model does not record its modes' Noll indices (first_noll; "
                             "a checkpoint saved before it was kept): pass first_noll")
        import hcipy

        return torch.tensor([hcipy.noll_to_zernike(j)[0]
                             for j in range(self.first_noll, self.first_noll + self.n_modal)])

    @classmethod
    def from_state_dict(cls, state: dict[str, torch.Tensor], coronagraph: str,
                        vortex_optics: dict | None = None, first_noll: int | None = None,
                        **kwargs) -> "OpticsDynamics":
        """A model with the shapes and values of a saved ``state_dict`` and its :attr:`meta`
        (no env needed; metas saved before ``first_noll`` was kept leave it None)."""
        return cls(state["amplitude"], state["command_maps"], state["extra_maps"], state["m1"],
                   state["m2"], coronagraph=coronagraph, vortex_optics=vortex_optics,
                   first_noll=first_noll, **kwargs)

    # ------------------------------------------------------------------------------- imaging
    def _focal(self, field: torch.Tensor) -> torch.Tensor:
        return self.m1 @ field @ self.m2

    def _channels(self, field: torch.Tensor, ideal_focal: torch.Tensor) -> torch.Tensor:
        """Focal fields (..., C, m, m) after the coronagraph of pupil fields (..., n, n), linear
        in the field: C = 1 (none, perfect) or the vortex's two charges, whose image is the mean
        of theirs (unpolarised light)."""
        if self.coronagraph != "vortex":
            focal = self._focal(field)
            if self.coronagraph == "perfect":
                amp = self.amplitude.to(field.dtype)
                alpha = (field * amp).sum(dim=(-2, -1)) / (amp.real ** 2).sum()
                focal = focal - alpha[..., None, None] * ideal_focal
            return focal.unsqueeze(-3)
        # the env's factored operators: pupil pixels -> (2 r) -> each charge's kv x ku subspace
        pupil = field.flatten(-2)[..., self.vortex_pixels] @ self.vortex_left
        r = self.vortex_right.shape[1]
        kv, ku = self.vortex_basis_v.shape[1], self.vortex_basis_u.shape[0]
        sub = torch.stack([pupil[..., :r] @ self.vortex_right[0],
                           pupil[..., r:] @ self.vortex_right[1]], dim=-2)
        return self.vortex_basis_v @ sub.unflatten(-1, (kv, ku)) @ self.vortex_basis_u

    def _intensity(self, channels: torch.Tensor, peak: torch.Tensor) -> torch.Tensor:
        """Image (..., m, m) of focal fields (..., C, m, m), normalised by the ideal SI peak."""
        return (channels.real ** 2 + channels.imag ** 2).mean(dim=-3) / peak

    def _ideal(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Unaberrated SI focal field, its peak intensity and the ideal image of this path."""
        field = self.amplitude.to(torch.complex64)
        focal = self._focal(field)
        peak = (focal.real ** 2 + focal.imag ** 2).max()
        if self.coronagraph == "none":
            ideal_image = (focal.real ** 2 + focal.imag ** 2) / peak
        elif self.coronagraph == "perfect":
            ideal_image = torch.zeros_like(peak).expand(focal.shape)
        else:  # the vortex leaks the ELT pupil's obstruction and spiders
            ideal_image = self._intensity(self._channels(field, focal), peak)
        return focal, peak, ideal_image

    def phase(self, z: torch.Tensor) -> torch.Tensor:
        """Pupil phase (..., n, n) of latent states z (..., K + M [+ n*n]): the modal part, plus
        the zonal map where z has one."""
        k, p = self.n_commands, self.n_modal
        out = torch.einsum("...k,kij->...ij", z[..., :k], self.command_maps)
        if self.n_extra:
            out = out + torch.einsum("...k,kij->...ij", z[..., k:p], self.extra_maps)
        if z.shape[-1] > p:
            out = out + z[..., p:].reshape(out.shape)
        return out

    def _image_parts(self, phase: torch.Tensor, ideal=None):
        """(pupil field, focal fields (..., C, m, m) after the coronagraph, image / peak, ideal
        parts)."""
        ideal_focal, peak, ideal_image = self._ideal() if ideal is None else ideal
        field = torch.polar(self.amplitude.expand_as(phase), phase)
        focal = self._channels(field, ideal_focal)
        return field, focal, self._intensity(focal, peak), (ideal_focal, peak, ideal_image)

    def render(self, z: torch.Tensor) -> torch.Tensor:
        """Observation ``cbrt(image - ideal image)`` (..., m, m) of latent states z."""
        _, _, image, (_, _, ideal_image) = self._image_parts(self.phase(z))
        return cube_root(image - ideal_image)

    def pad(self, commands: torch.Tensor, size: int | None = None) -> torch.Tensor:
        """Commands (..., K) as latent offsets (..., size) (zero beyond the commanded modes;
        ``size`` defaults to the whole latent)."""
        size = self.n_latent if size is None else size
        return torch.nn.functional.pad(commands, (0, size - self.n_commands))

    # ------------------------------------------------------------------------------- inference
    def _jacobian(self, z: torch.Tensor, ideal) -> tuple[torch.Tensor, torch.Tensor]:
        """Images (B, J, m*m) and their Jacobian (B, J, m*m, P) at latent states z (B, J, P)."""
        maps = torch.cat([self.command_maps, self.extra_maps], dim=0)  # (P, n, n)
        field, focal, image, (ideal_focal, peak, _) = self._image_parts(self.phase(z), ideal)
        d_field = (1j * field).unsqueeze(2) * maps.to(field.dtype)  # (B, J, P, n, n)
        d_focal = self._channels(d_field, ideal_focal)  # (B, J, P, C, m, m)
        jac = 2 * (focal.conj().unsqueeze(2) * d_focal).real.mean(dim=-3) / peak  # (B, J, P, m, m)
        b, j = z.shape[:2]
        return image.reshape(b, j, -1), jac.reshape(b, j, self.n_modal, -1).transpose(-1, -2)

    def twin_matrix(self) -> torch.Tensor:
        """(P, P) map of a latent state to its twin's, the phase ``-phi(-x)`` (even part negated):
        the state a single frame of a symmetric pupil cannot tell from it. Solved in float64: the
        float32 solution differed by ~5e-6 from process to process (1e-14 now), one reason the
        tracked closed loops parted from run to run (``docs/reproduction.md``, section 6)."""
        maps = torch.cat([self.command_maps, self.extra_maps], dim=0).detach()
        wide = maps.double()
        twin = -wide.flip(-1, -2)
        return torch.linalg.lstsq(wide.flatten(1).T, twin.flatten(1).T).solution.T.to(maps.dtype)

    @torch.no_grad()
    def infer(self, frames: torch.Tensor, offsets: torch.Tensor, z0: torch.Tensor | None = None,
              iterations: int | None = None, twin_restart: bool = True, chunk: int = 16,
              prior: torch.Tensor | None = None, prior_weight: float = 0.0,
              chord: bool = False) -> torch.Tensor:
        """Latent state z (B, n_latent) whose images best fit observed frames.

        ``frames`` (B, J, m, m) are observations; frame j is modelled as the image of
        ``z + offsets[:, j]`` (``offsets`` (B, J, K), in action units: the known command history
        relative to the state being fitted; (B, J, K + M): offsets of the whole modal state, such
        as a forecast drift of the aberration between the frames). Damped Gauss-Newton on the
        intensity residual (Poisson-like weights) from the modal state ``z0`` (B, K + M; default zero), the damping
        adapted per sample; with
        ``twin_restart`` a second fit starts from the twin of the first solution and the lower
        cost wins (the twin is a local minimum whenever the diversity is weak); with
        ``zonal_iterations`` the zonal stage follows.

        ``prior`` (B, K + M) and ``prior_weight`` w > 0: a recursive fit, started from the prior
        and pulled towards it by ``w * c * |z - prior|^2``, c the mean curvature of the fit at the
        prior (a Kalman-like update of a state carried from the previous frames;
        ``benchmarks/research/state_fit_quality.py``). It is the prior, not a twin restart, that picks the
        even modes' sign then, so ``twin_restart`` must be False.

        ``chord=True``: the Jacobian of the first iteration is kept for the later ones (a chord
        Gauss-Newton: each step's residual is exact, its weighting is the start's Jacobian), for
        a tracked fit that starts close to its solution; it lands within the Jacobian's change
        over the fit of the full one (the same state where the frames fit exactly). Behind the
        vortex a Jacobian costs about 18 x the standard-imaging one (the operators' 1760 x 638
        and 2 x 319 x 576 products per mode and frame).
        """
        if frames.dim() != 4 or offsets.dim() != 3 or offsets.shape[:2] != frames.shape[:2] \
                or offsets.shape[-1] not in (self.n_commands, self.n_modal):
            raise ValueError(f"frames (B, J, m, m) and offsets (B, J, K) or (B, J, K + M) "
                             f"expected, got {tuple(frames.shape)} and {tuple(offsets.shape)}")
        if prior is not None:
            if not prior_weight > 0 or twin_restart or z0 is not None:
                raise ValueError("a prior needs prior_weight > 0, twin_restart=False and no z0 "
                                 "(the fit starts from the prior)")
            if prior.shape != (frames.shape[0], self.n_modal):
                raise ValueError(f"prior must be (B, {self.n_modal}), got {tuple(prior.shape)}")
        iterations = self.iterations if iterations is None else int(iterations)
        twin = self.twin_matrix() if twin_restart else None
        out = []
        for s in range(0, frames.shape[0], chunk):
            f, o = frames[s: s + chunk], offsets[s: s + chunk]
            p = None if prior is None else prior[s: s + chunk]
            start = p if p is not None else (None if z0 is None else z0[s: s + chunk])
            z, cost = self._gauss_newton(f, o, start, iterations, p, prior_weight, chord)
            if twin is not None:
                z2, cost2 = self._gauss_newton(f, o, z @ twin.T, iterations)
                z = torch.where((cost2 < cost)[:, None], z2, z)
            if self.zonal_iterations:
                z = self._zonal(f, o, z)
            out.append(z)
        return torch.cat(out, dim=0)

    def _zonal(self, frames, offsets, z):
        """Second stage: the modal state and a pupil phase map (what no mode of the basis holds:
        the high-order speckle the cube-root observation magnifies) fitted jointly by L-BFGS to
        the observations themselves, from the Gauss-Newton solution."""
        mask = (self.amplitude.detach() > 0).to(z.dtype).flatten()
        x = torch.cat([z, torch.zeros(z.shape[0], self.n_pixels, dtype=z.dtype,
                                      device=z.device)], dim=1).requires_grad_(True)
        off = torch.nn.functional.pad(offsets, (0, self.n_latent - offsets.shape[-1]))
        optimizer = torch.optim.LBFGS([x], lr=1.0, max_iter=self.zonal_iterations,
                                      history_size=20, line_search_fn="strong_wolfe")

        def closure():
            optimizer.zero_grad()
            zonal = x[:, self.n_modal:] * mask
            latent = torch.cat([x[:, :self.n_modal], zonal], dim=1)
            loss = ((self.render(latent[:, None] + off) - frames) ** 2).sum()
            loss.backward()
            return loss

        with torch.enable_grad(), frozen(self):
            optimizer.step(closure)
        x = x.detach()
        return torch.cat([x[:, :self.n_modal], x[:, self.n_modal:] * mask], dim=1)

    def _gauss_newton(self, frames, offsets, z, iterations, prior=None, prior_weight=0.0,
                      chord=False):
        ideal = self._ideal()
        target = (frames ** 3 + ideal[2]).flatten(2)  # (B, J, m*m)
        # Poisson-like weights: the faint halo, where the high-order modes show, counts too.
        weight = (target.clamp_min(0) + self.floor).rsqrt()
        off = offsets if offsets.shape[-1] == self.n_modal else self.pad(offsets, self.n_modal)
        b, p = frames.shape[0], self.n_modal
        z = torch.zeros(b, p, dtype=frames.dtype, device=frames.device) if z is None else z.clone()
        damping = torch.full((b,), 1e-3, dtype=frames.dtype, device=frames.device)
        eye = torch.eye(p, dtype=frames.dtype, device=frames.device)

        def cost(z, prior_scale=None):
            """(cost, images (B, J, m*m)) of states z."""
            image = self._image_parts(self.phase(z[:, None] + off), ideal)[2].flatten(2)
            out = (((image - target) * weight) ** 2).sum(dim=(1, 2))
            if prior_scale is not None:
                out = out + prior_weight * prior_scale * ((z - prior) ** 2).sum(dim=1)
            return out, image

        current = cost(z)[0] if prior is None else None
        prior_scale = None
        jac = None
        for _ in range(iterations):
            if jac is None or not chord:
                image, jac = self._jacobian(z[:, None] + off, ideal)
                jac = (jac * weight[..., None]).flatten(1, 2)  # (B, J*m*m, P)
                jtj_fit = jac.transpose(1, 2) @ jac
            # chord: ``image`` is z's, kept from the last iteration's trial
            residual = ((image - target) * weight).flatten(1)  # (B, J*m*m)
            jtj = jtj_fit
            grad = (jac.transpose(1, 2) @ residual[..., None])[..., 0]
            scale = jtj.diagonal(dim1=1, dim2=2).mean(dim=1).clamp_min(1e-12)
            if prior is not None:
                if prior_scale is None:  # the prior term's weight: the curvature at the start, kept
                    prior_scale = scale
                    current = cost(z, prior_scale)[0]
                grad = grad + prior_weight * prior_scale[:, None] * (z - prior)
                jtj = jtj + (prior_weight * prior_scale)[:, None, None] * eye
            lhs = jtj + (damping * scale)[:, None, None] * eye + (self.ridge * scale)[:, None, None] * eye
            step = torch.linalg.solve(lhs, -(grad + self.ridge * scale[:, None] * z))
            trial = z + step
            new, trial_image = cost(trial, prior_scale)
            better = new <= current
            if chord:
                image = torch.where(better[:, None, None], trial_image, image)
            z = torch.where(better[:, None], trial, z)
            current = torch.where(better, new, current)
            damping = torch.where(better, damping / 3, damping * 10).clamp(1e-6, 1e6)
        return z, current

    # ------------------------------------------------------------------------------- as a model
    def forward(self, images: torch.Tensor, prev_action: torch.Tensor, action: torch.Tensor
                ) -> torch.Tensor:
        """o_{t+1} (B, 1, m, m) from ``images`` (B, 2, m, m) = (o_t, o_{t-1}), a_{t-1} and a_t:
        the EnsembleDynamics signature, an ensemble of one. ``action`` (B, C, K) gives C
        candidate commands per state (B, C, m, m) for the price of one state fit. The state is
        fitted to the two frames (frame t-1 sits at ``-a_{t-1}`` from it); gradients flow
        through the command only."""
        offsets = torch.stack([torch.zeros_like(prev_action), -prev_action], dim=1)
        z = self.infer(images.detach(), offsets.detach())
        if action.dim() == 2:
            return self.render(z + self.pad(action)).unsqueeze(1)
        return self.render(z[:, None] + self.pad(action))

    def refine_loss(self, z: torch.Tensor, frames: torch.Tensor, offsets: torch.Tensor
                    ) -> torch.Tensor:
        """Mean squared observation error of frames (B, J, m, m) rendered from fitted states z
        (B, P) at ``offsets`` (B, J, K): the loss that refines the calibration (z held fixed)."""
        pred = self.render(z.detach()[:, None] + self.pad(offsets))
        return ((pred - frames) ** 2).mean()


def fit_episode(model: OpticsDynamics, frames: torch.Tensor, actions: torch.Tensor,
                max_frames: int, start: torch.Tensor | None = None, window: int = 0
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """The states of an episode from its frames o_0..o_T (``frames`` (T + 1, m, m)), each at its
    known DM position (``actions`` (T, K) as applied, from the DM position ``start`` (K,) at o_0;
    default flat). Returns the latent z_t (T, P) and the DM position d_t (T, K) of every step.

    ``window=0`` (static envs): one fit of the first ``max_frames`` frames, the aberration being
    the same in every frame. ``window=W`` (dynamic envs, where the aberration moves during the
    episode): every W consecutive frames are fitted on their own, in one batch, and a step takes
    its state from the newest window that starts at or before it (the last window ends at o_T)."""
    position = episode_offsets(actions, start=start)
    relative = position - position[0]
    if not window:
        j = min(max_frames, len(frames))
        z0 = model.infer(frames[None, :j], relative[None, :j])[0]
        return z0[None] + model.pad(relative[:-1]), position[:-1]
    if window < 2:
        raise ValueError("window must be 0 (one fit per episode) or >= 2 frames")
    n_frames = len(frames)
    w = min(window, n_frames)
    starts = list(range(0, n_frames - w + 1, w))
    if starts[-1] != n_frames - w:
        starts.append(n_frames - w)
    offsets = torch.stack([relative[s: s + w] - relative[s] for s in starts])
    z = model.infer(torch.stack([frames[s: s + w] for s in starts]), offsets)
    steps = torch.arange(n_frames - 1, device=frames.device)
    first = torch.as_tensor(starts, device=frames.device)
    owner = torch.searchsorted(first, steps, right=True) - 1
    latent = z[owner] + model.pad(relative[:-1] - relative[first[owner]])
    return latent, position[:-1]


def track_episode(model: OpticsDynamics, frames: torch.Tensor, actions: torch.Tensor,
                  prior_weight: float, frames_per_fit: int = 2, first_window: int = 7,
                  iterations: int = 6, start: torch.Tensor | None = None,
                  carry: torch.Tensor | None = None
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Beyond the paper: the states of a dynamic episode tracked frame by frame, as a recursive
    estimator carries its estimate. Arguments as ``fit_episode``; returns the latent z_t (T, P)
    and DM position d_t (T, K) of every step, and the state of the last frame o_T (P,).

    The state of o_0 is ``carry`` (the previous episode's last state, when this episode continues
    it: o_0 is then that episode's o_T) or a fit of the first ``first_window`` frames. The state
    of each later frame o_e is fitted to its last ``frames_per_fit`` frames, started from and
    pulled towards the previous state moved by the known DM change
    (``OpticsDynamics.infer(prior=..., prior_weight=...)``): the sign that one frame pair leaves
    open comes from the past, and the state follows the moving screen."""
    if frames_per_fit < 1 or first_window < 1:
        raise ValueError("frames_per_fit and first_window must be >= 1")
    if carry is not None and carry.shape != (model.n_modal,):
        raise ValueError(f"carry must be ({model.n_modal},), got {tuple(carry.shape)}")
    position = episode_offsets(actions, start=start)
    rel = position - position[0]
    if carry is None:
        w = min(first_window, len(frames))
        z = model.infer(frames[None, :w], rel[None, :w])
    else:
        z = carry[None].to(frames.dtype)
    states = [z[0]]
    for e in range(1, len(frames)):
        first = max(0, e - frames_per_fit + 1)
        prior = z + model.pad(rel[e] - rel[e - 1], model.n_modal)
        z = model.infer(frames[None, first: e + 1], (rel[first: e + 1] - rel[e])[None],
                        iterations=iterations, twin_restart=False, prior=prior,
                        prior_weight=prior_weight)
        states.append(z[0])
    states = torch.stack(states)
    return states[:-1], position[:-1], states[-1]


def episode_offsets(actions: torch.Tensor, limit: float = 1.0,
                    start: torch.Tensor | None = None) -> torch.Tensor:
    """DM positions (T + 1, K) of the frames o_0..o_T of an episode, in action units: from
    ``start`` (default a flat DM) by the commands ``actions`` (T, K) as applied, clipped at
    ``+-limit`` per step as the env clips its DM."""
    position = (torch.zeros(actions.shape[-1], dtype=actions.dtype, device=actions.device)
                if start is None else start.to(actions.dtype))
    out = [position]
    for a in actions:
        position = torch.clamp(position + a, -limit, limit)
        out.append(position)
    return torch.stack(out)
