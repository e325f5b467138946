"""Bench errors: how the simulated instrument differs from its nominal design.

Every field of :class:`BenchErrors` is a keyword of ``gymnasium.make`` (and ``make_vec``). All are
zero (off) by default, and then the envs are bit for bit the error-free ones. With errors on, the
env simulates the perturbed instrument, while what a controller calibrates from
(``env.unwrapped.core.optics``, ``core.dm_modes_rad``, ``core.z_max``, ``core.config``,
``core.ideal_image``) stays the nominal design: the errors are in ``core.bench_errors`` only.

Seeded draws (the per-mode DM gains, the flat field) come from ``bench_seed``: one bench, the same
for every env of a batch and every episode.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

LYOT_OFFSET_LIMIT = 0.0268
"""Largest Lyot-stop offset (fraction of the 39.3 m grid): the Lyot plane is sampled on the pupil's
grid, whose margin outside the 0.95 D_ELT stop is 2.69 % of it; a stop moved further would cut
the light that the grid does not hold."""
MAX_DELAY = 10
MAX_BANDWIDTH_SAMPLES = 21


def _number(name: str, value) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) \
            or not math.isfinite(value):
        raise ValueError(f"{name} must be a finite number, got {value!r}")
    return float(value)


def _pair(name: str, value) -> tuple[float, float]:
    if isinstance(value, (str, bytes)) or not hasattr(value, "__len__") or len(value) != 2:
        raise ValueError(f"{name} must be a pair of finite numbers (x, y), got {value!r}")
    return (_number(name, value[0]), _number(name, value[1]))


def _integer(name: str, value, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in [{low}, {high}], got {value!r}")
    return int(value)


def _within(name: str, value: float, low: float, high: float, unit: str, why: str,
            low_open: bool = False, high_open: bool = False) -> None:
    if value > high or value < low or (low_open and value == low) or (high_open and value == high):
        interval = f"{'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
        raise ValueError(f"{name} must be in {interval} {unit}, got {value!r}: {why}")


@dataclass(frozen=True)
class BenchErrors:
    """The perturbed instrument. Defaults: no error."""

    dm_gain_error: float = 0.0
    """Global DM gain error: the DM moves (1 + dm_gain_error) times the commanded shape. In (-1, 1]."""
    dm_mode_gain_rms: float = 0.0
    """RMS of per-mode gain errors, a seeded Gaussian draw truncated at 3 sigma: mode k moves
    (1 + dm_gain_error) (1 + g_k). In [0, 0.3] (every gain stays positive)."""
    dm_shift: tuple[float, float] = (0.0, 0.0)
    """Lateral shift (x, y) of the DM against the pupil, in fractions of the pupil diameter; its
    length below 0.5 (the DM's centre stays in the pupil)."""
    dm_rotation: float = 0.0
    """Rotation of the DM against the pupil, in degrees (counter-clockwise), in [-180, 180]."""
    dm_magnification: float = 0.0
    """DM footprint scale error: its modes span a circle of (1 + dm_magnification) D. In (-0.5, 0.5]."""
    plate_scale_error: float = 0.0
    """Focal plate-scale error: a pixel spans (1 + plate_scale_error) times its nominal angle
    (nominal 1 / pixels_per_lambda_d lambda/D). In (-0.5, 0.5]."""
    read_noise: float = 0.0
    """Detector read noise, RMS in photo-electrons per pixel per frame (Gaussian), >= 0."""
    flat_field_rms: float = 0.0
    """Residual flat-field error: a seeded per-pixel gain map 1 + f (Gaussian, truncated at 4 sigma),
    RMS in [0, 0.2]."""
    vortex_offset: tuple[float, float] = (0.0, 0.0)
    """VVC only: offset (x, y) of the vortex from the star, in lambda/D at the science wavelength;
    its length at most 1."""
    lyot_offset: tuple[float, float] = (0.0, 0.0)
    """VVC only: offset (x, y) of the Lyot stop, in fractions of the 39.3 m pupil grid; its length
    at most ``LYOT_OFFSET_LIMIT`` (the grid's margin around the stop)."""
    bandwidth: float = 0.0
    """Spectral bandwidth, full width over the science wavelength (0.1: 10 %): the image is the
    incoherent sum over ``bandwidth_samples`` wavelengths of equal flux, the centres of equal
    sub-bands. In [0, 0.5]."""
    bandwidth_samples: int = 5
    """Wavelengths across the band when ``bandwidth`` > 0, in [2, 21]."""
    extra_delay: int = 0
    """Frames of loop delay beyond the env's own: a command reaches the DM that many frames later.
    In [0, 10]."""
    bench_seed: int = 0
    """Seed of the per-mode gains and of the flat field (one bench for all envs and episodes), >= 0."""

    def __post_init__(self):
        def put(name, value):
            object.__setattr__(self, name, value)

        for name in ("dm_gain_error", "dm_mode_gain_rms", "dm_rotation", "dm_magnification",
                     "plate_scale_error", "read_noise", "flat_field_rms", "bandwidth"):
            put(name, _number(name, getattr(self, name)))
        for name in ("dm_shift", "vortex_offset", "lyot_offset"):
            put(name, _pair(name, getattr(self, name)))
        put("bandwidth_samples", _integer("bandwidth_samples", self.bandwidth_samples, 2, MAX_BANDWIDTH_SAMPLES))
        put("extra_delay", _integer("extra_delay", self.extra_delay, 0, MAX_DELAY))
        if isinstance(self.bench_seed, bool) or not isinstance(self.bench_seed, (int, np.integer)) \
                or self.bench_seed < 0:
            raise ValueError(f"bench_seed must be an integer >= 0, got {self.bench_seed!r}")
        put("bench_seed", int(self.bench_seed))

        _within("dm_gain_error", self.dm_gain_error, -1.0, 1.0, "(fraction)",
                "a gain of 1 + dm_gain_error <= 0 is a DM that does not move or moves backwards", low_open=True)
        _within("dm_mode_gain_rms", self.dm_mode_gain_rms, 0.0, 0.3, "(fraction)",
                "an RMS, >= 0, and small enough that no mode's gain (3 sigma) turns negative")
        _within("|dm_shift|", math.hypot(*self.dm_shift), 0.0, 0.5, "of the pupil diameter",
                "a shift of half the pupil or more moves the DM's centre out of the pupil", high_open=True)
        _within("dm_rotation", self.dm_rotation, -180.0, 180.0, "degrees", "an angle")
        _within("dm_magnification", self.dm_magnification, -0.5, 0.5, "(fraction)",
                "the DM's footprint must stay a sizeable part of the pupil", low_open=True)
        _within("plate_scale_error", self.plate_scale_error, -0.5, 0.5, "(fraction)",
                "the pixel scale must stay positive and near its design", low_open=True)
        _within("read_noise", self.read_noise, 0.0, math.inf, "photo-electrons", "an RMS")
        _within("flat_field_rms", self.flat_field_rms, 0.0, 0.2, "(fraction)",
                "an RMS, >= 0; at 0.2 the 4-sigma pixel gains stay positive")
        _within("|vortex_offset|", math.hypot(*self.vortex_offset), 0.0, 1.0, "lambda/D",
                "beyond 1 lambda/D the star misses the vortex: not a centring error")
        _within("|lyot_offset|", math.hypot(*self.lyot_offset), 0.0, LYOT_OFFSET_LIMIT, "of the pupil grid",
                "the Lyot plane is sampled on the pupil's grid; a stop moved beyond its margin leaves it")
        _within("bandwidth", self.bandwidth, 0.0, 0.5, "(fraction of the wavelength)",
                "a full width over the central wavelength, >= 0")

    # ------------------------------------------------------------------------------ construction
    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in dataclasses.fields(cls))

    def check_focal_plane(self, focal_plane: str) -> None:
        """Refuse the coronagraph errors on a path that has no vortex or Lyot stop."""
        if focal_plane != "VVC":
            for name in ("vortex_offset", "lyot_offset"):
                if getattr(self, name) != (0.0, 0.0):
                    raise ValueError(f"{name} applies to the vector vortex envs (VVC); the {focal_plane} "
                                     "path has no vortex or Lyot stop to move")

    # ------------------------------------------------------------------------------ what is on
    @property
    def moves_dm(self) -> bool:
        """The DM's true phase maps differ from the nominal ones."""
        return (self.dm_gain_error != 0 or self.dm_mode_gain_rms != 0 or self.dm_shift != (0.0, 0.0)
                or self.dm_rotation != 0 or self.dm_magnification != 0)

    @property
    def moves_dm_footprint(self) -> bool:
        return self.dm_shift != (0.0, 0.0) or self.dm_rotation != 0 or self.dm_magnification != 0

    @property
    def changes_focal_path(self) -> bool:
        """The pupil-to-detector optics differ from the nominal ones."""
        return (self.plate_scale_error != 0 or self.bandwidth != 0 or self.vortex_offset != (0.0, 0.0)
                or self.lyot_offset != (0.0, 0.0))

    @property
    def changes_detector(self) -> bool:
        return self.read_noise != 0 or self.flat_field_rms != 0

    # ------------------------------------------------------------------------------ seeded draws
    def mode_gains(self, num_modes: int) -> np.ndarray:
        """(num_modes,) true gain of each DM mode: (1 + dm_gain_error) (1 + g_k)."""
        draw = np.random.default_rng([self.bench_seed, 0]).standard_normal(num_modes)
        return (1.0 + self.dm_gain_error) * (1.0 + self.dm_mode_gain_rms * np.clip(draw, -3.0, 3.0))

    def flat_field(self, shape: tuple[int, int]) -> np.ndarray:
        """Per-pixel detector gain map 1 + f, float32."""
        draw = np.random.default_rng([self.bench_seed, 1]).standard_normal(shape)
        return (1.0 + self.flat_field_rms * np.clip(draw, -4.0, 4.0)).astype(np.float32)

    def wavelength_ratios(self) -> np.ndarray:
        """lambda_j / lambda_0 of the wavelengths simulated: the centres of ``bandwidth_samples``
        equal sub-bands of the band, or [1] for monochromatic light."""
        if self.bandwidth == 0:
            return np.ones(1)
        n = self.bandwidth_samples
        return 1.0 + self.bandwidth * ((np.arange(n) + 0.5) / n - 0.5)
