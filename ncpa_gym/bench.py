"""The instrument as built, when it differs from its design (:class:`~ncpa_gym.bench_errors.BenchErrors`).

:mod:`ncpa_gym.core` keeps the nominal model (what controllers calibrate from) and, with errors on,
simulates the frames through the pieces built here instead:

- :func:`true_dm_modes`: the DM's phase maps as built: HCIPy's Zernike polynomials evaluated on
  the DM's moved footprint (shift, rotation, magnification; zero outside its circle, as HCIPy's
  modes are: the pupil's rim beyond the moved circle sees a flat mirror), times each mode's gain.
- :class:`FocalPath`: pupil phase to PSF and image, at several wavelengths (the NCPA and the DM
  are optical path differences: the phase scales as lambda_0 / lambda; each wavelength carries an
  equal share of the flux and is imaged at its own lambda / D, incoherently summed), on pixels of
  the true plate scale, and, for the VVC, with the vortex and the Lyot stop off centre. HCIPy's
  scalar ``VortexCoronagraph`` (achromatic: it works in units of lambda / D) propagates the two
  circular polarisations at every step; a vortex offset by ``d`` is the centred vortex seeing the
  star at ``-d`` (a tilt of the pupil field before it, undone after it).
- :class:`Detector`: a flat-field error and read noise on top of the photon and background noise.

Images stay normalised by the nominal ideal PSF's peak (monochromatic, at the design's plate
scale), as the camera's frames are by a fixed calibration: a pixel that spans a wider angle
collects more light.
"""

from __future__ import annotations

import hcipy
import numpy as np

from .bench_errors import BenchErrors
from .config import NCPAConfig
from .optics import TELESCOPE_DIAMETER, VORTEX_Q, Optics, build_optics, make_focal_grid, make_lyot_stop, \
    make_pupil_grid, mft_matrices, zernike_modes


def moved_dm_grid(grid: hcipy.CartesianGrid, errors: BenchErrors) -> hcipy.CartesianGrid:
    """The pupil's points in the DM's own frame: the DM magnified by (1 + m), rotated by the angle,
    then shifted, so that pupil point p sees the DM's point R(-angle) (p - shift D) / (1 + m)."""
    shift = TELESCOPE_DIAMETER * np.asarray(errors.dm_shift)
    # (scaling commutes with the rotation; scaled first, while the grid is still regular)
    return (grid.shifted(-shift).scaled(1.0 / (1.0 + errors.dm_magnification))
            .rotated(-np.radians(errors.dm_rotation)))


def true_dm_modes(config: NCPAConfig, errors: BenchErrors) -> np.ndarray:
    """(K, N*N) float64 maps of the DM's modes as built (Noll-normalised Zernike values on the moved
    footprint times each mode's gain): the shape one unit of each nominal coefficient makes."""
    grid = make_pupil_grid(config.pupil_pixels)
    if errors.moves_dm_footprint:
        grid = moved_dm_grid(grid, errors)
    modes = zernike_modes(grid, config.first_noll, config.num_modes)
    return modes * errors.mode_gains(config.num_modes)[:, None]


def _add_power(out: np.ndarray, field: np.ndarray, weight: float) -> None:
    """``out += weight * |field|^2`` for a complex64 ``field``, in float32."""
    power = np.square(field.real)
    power += np.square(field.imag)
    power *= np.float32(weight)
    out += power


class FocalPath:
    """Pupil phase (rad at the science wavelength) -> (PSF, image) of the bench as built."""

    def __init__(self, config: NCPAConfig, errors: BenchErrors, optics: Optics):
        self.config, self.errors = config, errors
        n = config.pupil_pixels
        self.kind = optics.focal_type
        grid = make_pupil_grid(n)
        x, y = grid.separated_coords
        ratios = errors.wavelength_ratios()  # lambda_j / lambda_0
        self.phase_scales = (1.0 / ratios).astype(np.float32)
        # Equal flux per wavelength; a pixel of fixed angle holds (lambda_0 / lambda_j)^2 times the
        # intensity of the lambda_j / D-sampled transform (the PSF's energy spreads as lambda^2),
        # and a pixel (1 + e) times wider in angle collects (1 + e)^2 times the light.
        self.weights = ((1.0 + errors.plate_scale_error) / ratios) ** 2 / ratios.size / optics.ideal_peak
        # The design's pixels at (1 + e) / r_j times their positions in lambda_j / D.
        focal = make_focal_grid(config.pixels_per_lambda_d, config.field_of_view)
        self.fourier = [tuple(m.astype(np.complex64) for m in
                              mft_matrices(grid, focal.scaled((1.0 + errors.plate_scale_error) / r)))
                        for r in ratios]
        self.aperture = optics.aperture.astype(np.float32).reshape(n, n)
        if self.kind == "PC":
            self.ideal_fields = [m1 @ self.aperture.astype(np.complex64) @ m2 for m1, m2 in self.fourier]
            self.aperture_norm = float((optics.aperture ** 2).sum())
        if self.kind == "VVC":
            self.grid = grid
            self.vortices = [hcipy.VortexCoronagraph(grid, charge, q=VORTEX_Q) for charge in (2, -2)]
            lyot_grid = grid.shifted(-TELESCOPE_DIAMETER * np.asarray(errors.lyot_offset))
            lyot = np.asarray(make_lyot_stop(lyot_grid)).reshape(n, n)
            # The vortex offset d (lambda_0 / D) is d / r_j in lambda_j / D: the star at -d is a tilt.
            dx, dy = errors.vortex_offset
            tilt = 2 * np.pi * (dx * x[None, :] + dy * y[:, None]) / TELESCOPE_DIAMETER  # (n, n), per lambda_0/D
            self.tilts_in = [np.exp(-1j * tilt / r).astype(np.complex64) for r in ratios]
            self.lyot_masks = [(lyot * np.exp(1j * tilt / r)).astype(np.complex64) for r in ratios]

    def __reduce__(self):  # rebuilt from its recipe (HCIPy's operators need not travel)
        cfg = self.config
        return (FocalPath, (cfg, self.errors, build_optics(cfg.pupil_pixels, cfg.focal_plane,
                                                           cfg.pixels_per_lambda_d, cfg.field_of_view)))

    def images(self, phase: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(PSF, image) float32 (B, m, m), normalised by the nominal ideal peak, of phases (B, N*N)."""
        b = phase.shape[0]
        n = self.aperture.shape[0]
        m = self.fourier[0][0].shape[0]
        psf = np.zeros((b, m, m), dtype=np.float32)
        image = psf if self.kind == "SI" else np.zeros((b, m, m), dtype=np.float32)
        fields = []
        for j, (scale, (m1, m2), weight) in enumerate(zip(self.phase_scales, self.fourier, self.weights)):
            arg = (phase * scale).reshape(b, n, n)
            field = np.empty((b, n, n), dtype=np.complex64)
            np.multiply(np.cos(arg), self.aperture, out=field.real)
            np.multiply(np.sin(arg), self.aperture, out=field.imag)
            fields.append(field)
            focal = m1 @ field @ m2
            _add_power(psf, focal, weight)
            if self.kind == "PC":
                alpha = (field.reshape(b, -1) @ self.aperture.ravel()) / np.float32(self.aperture_norm)
                focal -= alpha[:, None, None] * self.ideal_fields[j]
                _add_power(image, focal, weight)
        if self.kind == "VVC":
            # One HCIPy propagation per charge for all wavelengths (the vortex is achromatic).
            pupils = np.stack([f * t for f, t in zip(fields, self.tilts_in)]).reshape(-1, n * n)
            wavefront = hcipy.Wavefront(hcipy.Field(pupils, self.grid), 1.0)
            for vortex in self.vortices:
                lyot = np.asarray(vortex.forward(wavefront).electric_field).reshape(len(fields), b, n, n)
                for j, ((m1, m2), mask, weight) in enumerate(zip(self.fourier, self.lyot_masks, self.weights)):
                    focal = m1 @ (lyot[j] * mask).astype(np.complex64) @ m2
                    _add_power(image, focal, weight / 2)
        return psf, image


class Detector:
    """Frames of a detector with a flat-field error and read noise, on top of the env's photon
    noise when ``config.noise`` (Poisson on signal + background, mean background subtracted).

    In photo-electrons per pixel: ``counts = flat * (image * peak_photons + background)`` (Poisson
    with noise on; the mean without noise, where there is no background either), plus Gaussian
    read noise; the frame is ``(counts - background) / peak_photons``.
    """

    def __init__(self, config: NCPAConfig, errors: BenchErrors, focal_shape: tuple[int, int], peak_photons: float):
        self.noise = config.noise
        self.background = config.background if config.noise else 0.0
        self.flat = errors.flat_field(focal_shape) if errors.flat_field_rms else None
        self.read_noise = errors.read_noise
        self.peak_photons = peak_photons

    def frames(self, image: np.ndarray, rngs) -> np.ndarray:
        """Measured frames (B, m, m) of the noiseless images ``image``, drawing from ``rngs`` (one per row)."""
        scale = self.peak_photons
        out = np.empty_like(image)
        for j, rng in enumerate(rngs):
            counts = image[j] * scale + self.background
            if self.flat is not None:
                counts = counts * self.flat
            if self.noise:
                counts = rng.poisson(counts).astype(np.float64)
            if self.read_noise:
                counts = counts + self.read_noise * rng.standard_normal(counts.shape)
            out[j] = (counts - self.background) / scale
        return out
