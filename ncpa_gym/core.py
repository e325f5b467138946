"""The batched physics core: NCPA screens, modal DM, optics and detector for B envs at once.

Knows nothing of Gymnasium. :class:`ncpa_gym.env.NCPAEnv` is a view of a batch of one and
:class:`ncpa_gym.vector.NCPAVectorEnv` drives a batch of many; both call the same methods.

Per step, for every env of the batch (``a`` in [-1, 1]^K, ``c`` the DM command in nm)::

    c      <- clip(c + a * z_max, -z_max, z_max)
    phase  =  screen (piston[/tip/tilt] removed) - Z @ c        (radians at the science wavelength)
    E      =  aperture * exp(i phase)
    image  =  |focal(E)|^2 / peak(|SI(aperture)|^2)           (then noise, if enabled)
    obs    =  cbrt(image - image_ideal)

With bench errors (:mod:`ncpa_gym.bench_errors`) the frames are those of the instrument as built
(:mod:`ncpa_gym.bench`: the true DM maps ``Z'``, focal path and detector, and the command ``c``
reaching the DM ``extra_delay`` frames late), while ``optics``, ``dm_modes_rad``, ``z_max``,
``config`` and ``ideal_image`` stay the nominal design that controllers calibrate from.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from .bench import Detector, FocalPath, true_dm_modes
from .bench_errors import BenchErrors
from .config import NCPAConfig
from .fastmath import cbrt32
from .optics import TELESCOPE_DIAMETER, build_optics, make_pupil_grid, zernike_modes
from .screens import FrozenFlowBatch

SIGMA_SAMPLES = 400  # screens drawn (with a fixed seed) to estimate each mode's NCPA std


def _weighted_projector(modes: np.ndarray, weights: np.ndarray) -> np.ndarray:
    """Least-squares projector P with coeffs = P @ phase, weighted by the aperture."""
    gram = (modes * weights) @ modes.T
    return np.linalg.solve(gram, modes * weights)


@functools.lru_cache(maxsize=16)
def _mode_std_nm(pupil_pixels: int, focal_type: str, first_noll: int, num_modes: int,
                 outer_scale: float, wavelength: float) -> np.ndarray:
    """Std (nm) of each DM mode's coefficient in screens of r0 = 1 m (it scales as r0^(-5/6)).

    Estimated from SIGMA_SAMPLES screens with a fixed seed, after the same piston/tip/tilt
    removal as the env applies, so z_max = 3 std follows the env's own screens.
    """
    optics = build_optics(pupil_pixels, focal_type)
    grid = make_pupil_grid(pupil_pixels)
    weights = optics.aperture
    removed = zernike_modes(grid, 1, first_noll - 1)
    modes = zernike_modes(grid, first_noll, num_modes)
    project_removed = _weighted_projector(removed, weights)
    project = _weighted_projector(np.vstack([np.ones_like(weights), modes]), weights)[1:]
    flow = FrozenFlowBatch(pupil_pixels, TELESCOPE_DIAMETER / pupil_pixels, 1.0, outer_scale, 0.0)
    rngs = [np.random.default_rng(12345)]
    coeffs = np.empty((SIGMA_SAMPLES, num_modes))
    for k in range(SIGMA_SAMPLES):
        flow.reset(np.array([0]), rngs)
        phase = flow.pupil_view(np.array([0]))[0].ravel().astype(np.float64)
        phase = phase - removed.T @ (project_removed @ phase)
        coeffs[k] = project @ phase
    return coeffs.std(axis=0) * wavelength / (2 * np.pi) * 1e9


def _power(field: np.ndarray, norm: float) -> np.ndarray:
    """(re^2 + im^2) / norm of a C-contiguous complex64 array, as float32 of the same shape."""
    parts = np.square(field.view(np.float32))
    power = np.add(parts[..., 0::2], parts[..., 1::2])
    power /= np.float32(norm)
    return power


@dataclasses.dataclass(frozen=True)
class BatchState:
    """What a batch of envs shows the outside, one row per env: the DM command (nm), the last
    action, the last two observations and the truth of the last observed frame (``info``)."""

    dm: np.ndarray
    prev_action: np.ndarray
    images: np.ndarray
    metrics: dict[str, np.ndarray]

    @classmethod
    def allocate(cls, config: NCPAConfig, focal_shape: tuple[int, int], b: int) -> "BatchState":
        k = config.num_modes
        metrics = {
            "strehl": np.zeros(b), "residual_rms_nm": np.zeros(b), "residual_rms_control_nm": np.zeros(b),
            "ncpa_coeffs": np.zeros((b, k)), "dm_coeffs": np.zeros((b, k)),
            "image": np.zeros((b, *focal_shape), dtype=np.float32),
            "psf": np.zeros((b, *focal_shape), dtype=np.float32),
        }
        if config.focal_plane == "SI":
            metrics["image"] = metrics["psf"]  # no coronagraph: the image is the PSF
        else:
            metrics["coronagraphic_light"] = np.zeros(b)
        return cls(np.zeros((b, k)), np.zeros((b, k), dtype=np.float32),
                   np.zeros((b, 2, *focal_shape), dtype=np.float32), metrics)

    def rows(self, lo: int, hi: int) -> "BatchState":
        """Views of rows ``lo:hi`` (writes go to this state; the SI image stays the PSF)."""
        views = {id(v): v[lo:hi] for v in self.metrics.values()}
        return BatchState(self.dm[lo:hi], self.prev_action[lo:hi], self.images[lo:hi],
                          {key: views[id(v)] for key, v in self.metrics.items()})


class PhysicsCore:
    """B NCPA envs sharing one configuration; all state arrays have a leading batch axis."""

    def __init__(self, config: NCPAConfig, batch_size: int, state: "BatchState | None" = None,
                 bench_errors: BenchErrors | None = None):
        """``state``: arrays to keep the batch's state in (rows of a shared block, for
        :class:`~ncpa_gym.sharded.ShardedCore`); new ones when None. ``bench_errors``: how the
        simulated instrument differs from ``config``'s design (none when None)."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        errors = BenchErrors() if bench_errors is None else bench_errors
        errors.check_focal_plane(config.focal_plane)
        self.config = config
        self.bench_errors = errors
        self.batch_size = batch_size
        cfg = config
        n = cfg.pupil_pixels
        self.optics = optics = build_optics(n, cfg.focal_plane, cfg.pixels_per_lambda_d, cfg.field_of_view)
        grid = make_pupil_grid(n)
        weights = optics.aperture
        self.rad_per_nm = 2 * np.pi / (cfg.wavelength * 1e9)

        # Modes removed from every screen (piston, and tip/tilt unless kept) and the DM modes.
        removed = zernike_modes(grid, 1, cfg.first_noll - 1)
        self._project_removed = _weighted_projector(removed, weights).astype(np.float32)
        self._project_removed_t = self._project_removed.T
        self._removed_modes = removed.astype(np.float32)
        modes = zernike_modes(grid, cfg.first_noll, cfg.num_modes)
        self.mode_indices = np.arange(cfg.first_noll, cfg.first_noll + cfg.num_modes)
        # Least squares of the screen on [piston, DM modes]; the DM-mode rows are the coefficients.
        self._project_dm = _weighted_projector(np.vstack([np.ones_like(weights), modes]), weights)[1:]
        self._dm_modes = (modes * self.rad_per_nm).astype(np.float32)  # nm coefficients -> rad of phase
        # Gram matrix of the piston-removed modes: control-space RMS^2 = r^T G r (r in nm).
        w = weights / weights.sum()
        centred = modes - (modes @ w)[:, None]
        self._control_gram = (centred * w) @ centred.T
        self._screen_functionals = np.vstack([self._project_dm, w]).T.astype(np.float32)
        self._weights = w
        self._weights32 = w.astype(np.float32)

        std = _mode_std_nm(n, cfg.focal_plane, cfg.first_noll, cfg.num_modes, cfg.outer_scale, cfg.wavelength)
        self.z_max = 3.0 * std * cfg.r0 ** (-5.0 / 6.0)
        self.z_max.flags.writeable = False
        self._minus_z_max = -self.z_max

        self.flow = FrozenFlowBatch(n, TELESCOPE_DIAMETER / n, cfg.r0, cfg.outer_scale,
                                    cfg.wind_speed * cfg.dt / (TELESCOPE_DIAMETER / n) if cfg.dynamic else 0.0)

        self._aperture32 = weights.astype(np.float32).reshape(n, n)
        self._aperture_norm = float((weights**2).sum())
        self._aperture_flat = self._aperture32.ravel()
        self._aperture_flat_c64 = self._aperture_flat.astype(np.complex64)
        self._ideal_psf_sum = float((np.abs(optics.ideal_field) ** 2).sum() / optics.ideal_peak)
        self._m1_t = np.ascontiguousarray(optics.m1.T)
        self._ideal_field_t = np.ascontiguousarray(optics.ideal_field.T)
        if cfg.focal_plane == "VVC":
            self._vortex_left = optics.vortex_left  # (P, 2 r)
            self._vortex_right = optics.vortex_right  # (2, r, kv ku)
            self._vortex_basis = optics.vortex_basis  # (m, kv), (ku, m)
        self.ideal_image = self._ideal_image()
        # Photon counts: photons per pixel = image (normalised by the ideal peak) * peak_photons.
        q = cfg.pixels_per_lambda_d
        self.peak_photons = cfg.star_flux * optics.ideal_peak / (q * q * n * n * self._aperture_norm)
        self.focal_shape = optics.focal_shape

        b = batch_size
        k = cfg.num_modes
        if state is None:
            state = BatchState.allocate(cfg, self.focal_shape, b)
        elif state.dm.shape[0] != b:
            raise ValueError(f"state holds {state.dm.shape[0]} envs, the batch {b}")
        self.dm, self.prev_action, self.images, self.metrics = (state.dm, state.prev_action,
                                                               state.images, state.metrics)
        self._next_phase = np.zeros((b, n * n), dtype=np.float32)
        self._next_coeffs = np.zeros((b, k))
        self._next_fitting_var = np.zeros(b)
        self._last_residual = np.zeros((b, n * n), dtype=np.float32)

        # The instrument as built: each piece is the nominal one (the same object) when exact.
        self._true_dm_modes = self._dm_modes
        if errors.moves_dm:
            self._true_dm_modes = (true_dm_modes(cfg, errors) * self.rad_per_nm).astype(np.float32)
        self._focal_path = FocalPath(cfg, errors, optics) if errors.changes_focal_path else None
        # The metrics compare with the bench's own unaberrated frame: on any bench a flat wavefront
        # scores a Strehl of 1 and no coronagraphic light (the observation keeps the design's).
        self._bench_peak, self._bench_ideal_image, self._bench_psf_sum = 1.0, self.ideal_image, self._ideal_psf_sum
        if self._focal_path is not None:
            psf, image = self._focal_path.images(np.zeros((1, n * n), dtype=np.float32))
            self._bench_peak, self._bench_psf_sum = float(psf.max()), float(psf.sum())
            self._bench_ideal_image = image[0]
        self._detector = (Detector(cfg, errors, self.focal_shape, self.peak_photons)
                          if errors.changes_detector else None)
        # Commands on their way to the DM, oldest first: (extra_delay, B, K).
        self._delay_line = np.zeros((errors.extra_delay, b, k)) if errors.extra_delay else None

    # ----------------------------------------------------------------------------------------
    def _ideal_image(self) -> np.ndarray:
        """The unaberrated image of this optical path (normalised by the ideal SI peak)."""
        n = self.config.pupil_pixels
        e = np.broadcast_to(self._aperture32.astype(np.complex64), (1, n, n))
        _, image = self._images_from_field(e)
        return image[0]

    def _prepare_next(self, sel) -> None:
        """Screen (piston[/tip/tilt] removed) of the coming frame, and what the metrics need of it."""
        n = self.config.pupil_pixels
        if isinstance(sel, slice):  # the whole batch: the screens are written in place
            view = self._next_phase
            self.flow.pupil_view(None, out=view.reshape(self.batch_size, n, n))
        else:
            view = self.flow.pupil_view(sel).reshape(len(sel), -1)
        view -= (view @ self._project_removed_t) @ self._removed_modes
        if not isinstance(sel, slice):
            self._next_phase[sel] = view
        # One GEMV-sized product gives the DM-mode coefficients (least squares jointly with piston),
        # the mean and the second moment; the fitting error then follows without a pixel loop:
        # var(phase) = c^T G c + fitting^2, as the LS remainder is orthogonal to piston and modes.
        k = self.config.num_modes
        projected = view @ self._screen_functionals
        if isinstance(sel, slice):
            coeffs = np.divide(projected[:, :k], self.rad_per_nm, out=self._next_coeffs)
        else:
            coeffs = projected[:, :k] / self.rad_per_nm
            self._next_coeffs[sel] = coeffs
        var = ((view * view) @ self._weights32 - projected[:, k] ** 2) / self.rad_per_nm**2
        self._next_fitting_var[sel] = var - np.add.reduce((coeffs @ self._control_gram) * coeffs, axis=1)

    def _images_from_field(self, field: np.ndarray):
        """(PSF, post-coronagraph image) of pupil fields (B, N, N), normalised by the ideal peak.

        The focal planes are computed transposed, F^T = (E M2)^T M1^T, as two single large GEMMs
        over the batch; the images come back as (B, m, m) views of those contiguous arrays.
        """
        optics = self.optics
        b, n, _ = field.shape
        m = self._m1_t.shape[1]
        half = (field.reshape(b * n, n) @ optics.m2).reshape(b, n, m)
        kind = optics.focal_type
        if kind == "PC":  # both focal fields in one array: one power computation for the two images
            fields_t = np.empty((2, b, m, m), dtype=np.complex64)
            focal_t = fields_t[0]
            np.matmul(half.transpose(0, 2, 1).reshape(b * m, n), self._m1_t, out=focal_t.reshape(b * m, m))
            alpha = (field.reshape(b, -1) @ self._aperture_flat_c64) / self._aperture_norm
            np.subtract(focal_t, alpha[:, None, None] * self._ideal_field_t, out=fields_t[1])
            powers = _power(fields_t, optics.ideal_peak).transpose(0, 1, 3, 2)
            return powers[0], powers[1]
        focal_t = (half.transpose(0, 2, 1).reshape(b * m, n) @ self._m1_t).reshape(b, m, m)
        psf = _power(focal_t, optics.ideal_peak).transpose(0, 2, 1)
        if kind == "SI":
            return psf, psf
        # The two vortex operators, factored (``optics.vortex_left/right/basis``): 40 % of the bytes
        # of the dense matrices, which a single env's step is bound by.
        pupil = field.reshape(b, -1)[:, optics.vortex_pixels]
        reduced = pupil @ self._vortex_left  # (b, 2 r)
        right = self._vortex_right
        r = right.shape[1]
        basis_v, basis_u = self._vortex_basis
        kv, ku = basis_v.shape[1], basis_u.shape[0]
        z = np.empty((2, b, kv * ku), dtype=np.complex64)
        np.matmul(reduced[:, :r], right[0], out=z[0])
        np.matmul(reduced[:, r:], right[1], out=z[1])
        half = (z.reshape(2 * b * kv, ku) @ basis_u).reshape(2 * b, kv, m)
        fields = np.matmul(basis_v, half).reshape(2, b, m, m)
        powers = _power(fields, 2.0 * optics.ideal_peak)
        return psf, np.add(powers[0], powers[1], out=powers[0])

    def _observe(self, sel, rngs, dm=None) -> np.ndarray:
        """Image the frames prepared for ``sel`` (slice or indices) with the DM at ``dm`` (the
        command ``self.dm[sel]`` when None): returns o and fills ``metrics``."""
        cfg = self.config
        n = cfg.pupil_pixels
        if dm is None:
            dm = self.dm[sel]
        phase = dm.astype(np.float32) @ self._true_dm_modes
        np.subtract(self._next_phase[sel], phase, out=phase)
        if self._focal_path is None:
            field = np.empty(phase.shape, dtype=np.complex64)
            trig = np.cos(phase)
            np.multiply(trig, self._aperture_flat, out=field.real)
            np.multiply(np.sin(phase, out=trig), self._aperture_flat, out=field.imag)
            psf, image = self._images_from_field(field.reshape(-1, n, n))
        else:
            psf, image = self._focal_path.images(phase)
        measured = image
        if self._detector is not None:
            measured = self._detector.frames(image, [rngs[i] for i in np.arange(self.batch_size)[sel]])
        elif cfg.noise:
            measured = np.empty_like(image)
            scale = self.peak_photons
            for j, i in enumerate(np.arange(self.batch_size)[sel]):
                counts = rngs[i].poisson(image[j] * scale + cfg.background)
                measured[j] = (counts - cfg.background) / scale
        difference = measured - self.ideal_image
        obs = cbrt32(difference)

        if isinstance(sel, slice):
            self._last_residual = phase  # a fresh array each step: keep it, no copy
        else:
            self._last_residual[sel] = phase
        m = self.metrics
        ncpa = self._next_coeffs[sel]
        gram = self._control_gram
        if self._true_dm_modes is self._dm_modes:
            residual = ncpa - dm
            control2 = np.add.reduce((residual @ gram) * residual, axis=1)
            total2 = self._next_fitting_var[sel] + control2
        else:  # the DM's true shape is not its command's nominal one: measure the residual phase itself
            projected = phase @ self._screen_functionals
            k = cfg.num_modes
            residual = projected[:, :k] / self.rad_per_nm
            control2 = np.add.reduce((residual @ gram) * residual, axis=1)
            total2 = ((phase * phase) @ self._weights32 - projected[:, k] ** 2) / self.rad_per_nm**2
        strehl = np.maximum.reduce(psf, axis=(1, 2))
        m["strehl"][sel] = strehl if self._focal_path is None else strehl / self._bench_peak
        m["residual_rms_nm"][sel] = np.sqrt(np.maximum(total2, 0.0))
        m["residual_rms_control_nm"][sel] = np.sqrt(np.maximum(control2, 0.0))
        m["ncpa_coeffs"][sel] = ncpa
        m["dm_coeffs"][sel] = dm
        m["psf"][sel] = psf
        if m["image"] is not m["psf"]:  # SI: the image is the PSF, one array for both
            m["image"][sel] = image
        if "coronagraphic_light" in m:
            if measured is not image or self._focal_path is not None:
                difference = image - self._bench_ideal_image
            light = np.add.reduce(difference.reshape(image.shape[0], -1), axis=1)
            m["coronagraphic_light"][sel] = light / self._bench_psf_sum
        return obs

    def _selection(self, index):
        """A slice when ``index`` covers the whole batch in order (cheaper views), else indices."""
        if index is None:
            return slice(None)
        index = np.asarray(index, dtype=np.intp)
        if index.size == self.batch_size and np.array_equal(index, np.arange(self.batch_size)):
            return slice(None)
        return index

    # ----------------------------------------------------------------------------------------
    def reset(self, index=None, rngs=None, flatten_dm: bool = True) -> None:
        """Start new episodes for the envs in ``index`` (all when None), drawing from ``rngs``.

        ``flatten_dm=True``: a fresh screen, a flat DM and o_{t-1} = o_t.
        ``flatten_dm=False`` (dynamic envs): keep the DM, the evolving screen and the last images.
        """
        if flatten_dm or not self.config.dynamic:
            sel = self._selection(index)
            self.flow.reset(np.arange(self.batch_size)[sel], rngs)
            self.dm[sel] = 0.0
            if self._delay_line is not None:
                self._delay_line[:, sel] = 0.0
            self.prev_action[sel] = 0.0
            self._prepare_next(sel)
            obs = self._observe(sel, rngs)
            self.images[sel, 0] = obs
            self.images[sel, 1] = obs
            self._advance(sel, rngs)

    def _advance(self, sel, rngs) -> None:
        if self.config.dynamic:
            self.flow.advance(None if isinstance(sel, slice) else sel, rngs)
            self._prepare_next(sel)

    def step(self, actions: np.ndarray, rngs, index=None) -> np.ndarray:
        """Apply validated ``actions`` (len(index), K) in [-1, 1] to the envs in ``index`` (all when
        None); returns their rewards ``-sum(o_{t+1}^2)``."""
        sel = self._selection(index)
        command = actions * self.z_max
        command += self.dm[sel]
        np.minimum(command, self.z_max, out=command)
        if isinstance(sel, slice):
            np.maximum(command, self._minus_z_max, out=self.dm)
        else:
            self.dm[sel] = np.maximum(command, self._minus_z_max, out=command)
        applied = None
        if self._delay_line is not None:  # the DM takes the oldest command; the new one queues
            line = self._delay_line
            applied = line[0, sel].copy()
            line[:-1, sel] = line[1:, sel]
            line[-1, sel] = self.dm[sel]
        obs = self._observe(sel, rngs, applied)
        self.images[sel, 1] = self.images[sel, 0]
        self.images[sel, 0] = obs
        self.prev_action[sel] = actions
        # -sum(o^2) over the C-ordered copy just stored (the same sum as over obs, without a copy)
        reward = np.add.reduce(np.square(self.images[sel, 0], dtype=np.float64).reshape(obs.shape[0], -1), axis=1)
        self._advance(sel, rngs)
        return np.negative(reward, out=reward)

    @property
    def dm_modes_rad(self) -> np.ndarray:
        """(K, N*N) phase in rad of 1 nm of each DM mode over the pupil grid (read-only view)."""
        view = self._dm_modes.view()
        view.flags.writeable = False
        return view

    @property
    def screen_rad(self) -> np.ndarray:
        """(B, N*N) NCPA phase in rad that the next observation sees (read-only view)."""
        view = self._next_phase.view()
        view.flags.writeable = False
        return view

    def peek_next_ncpa_coeffs(self) -> np.ndarray:
        """NCPA DM-mode coefficients (nm) of the frame the next step will observe, (B, K)."""
        return self._next_coeffs.copy()

    def residual_phase_nm(self, i: int) -> np.ndarray:
        """Residual phase (nm, N x N, NaN outside the pupil) of env i's last observed frame."""
        n = self.config.pupil_pixels
        phase = (self._last_residual[i] - self._last_residual[i] @ self._weights) / self.rad_per_nm
        return np.where(self.optics.aperture > 0, phase, np.nan).reshape(n, n)
