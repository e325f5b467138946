"""Optical model built with HCIPy: apertures, Zernike DM modes and focal-plane operators.

Everything here is computed once per configuration (and cached in-process); the per-step
physics in :mod:`ncpa_gym.core` only applies the precomputed operators. Units: pupil
coordinates in metres, focal-plane coordinates in lambda/D (D = ``TELESCOPE_DIAMETER``).

Focal plane types
-----------------
``"SI"``  standard imaging: ``F = M1 @ E @ M2`` (a separable matrix Fourier transform).
``"PC"``  perfect coronagraph (HCIPy's ``PerfectCoronagraph`` of order 2): the projection of the
          pupil field on the aperture is removed before imaging, ``E - A <A, E> / <A, A>``.
``"VVC"`` charge-2 vector vortex with a Lyot stop, unpolarised light: the intensity is the mean of
          the two circular polarisations, which see scalar vortices of charge +2 and -2.
          The pupil-to-focal operator of each is a dense matrix built with HCIPy's multi-scale
          ``VortexCoronagraph`` (q = 32), cached on disk (see ``cache_dir``).

ELT pupil and Lyot stop
-----------------------
The ELT pupil is HCIPy's segmented ``make_elt_aperture`` without its spiders, with six spiders of
0.202 m instead, the one along +y thickened to 0.386 m (the M1 crane shadow, which breaks the
pupil symmetry). The Lyot stop matched to it is a circle of 0.95 D_ELT, a central obstruction of
1.2 times the ELT inner hexagon's circumscribed diameter, and each spider widened by 0.02 D.
"""

from __future__ import annotations

import functools
import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

import hcipy
import numpy as np

TELESCOPE_DIAMETER = 39.3  # metres; also the D of lambda/D
ELT_DIAMETER = 39.14634  # HCIPy's ELT outer diameter
ELT_INNER_DIAMETER = 9.4136 * 2 / np.sqrt(3)  # circumscribed diameter of the inner hexagon
SPIDER_WIDTH = 0.202
CRANE_SPIDER_WIDTH = 0.386
CRANE_SPIDER_ANGLE = 90.0  # degrees; the other five sit at 30 + 60 k
SUPERSAMPLING = 8


def cache_dir() -> Path:
    """Where large operators are cached (``$NCPA_GYM_CACHE`` or ``~/.cache/ncpa_gym``)."""
    return Path(os.environ.get("NCPA_GYM_CACHE", Path.home() / ".cache" / "ncpa_gym"))


def make_pupil_grid(pupil_pixels: int) -> hcipy.CartesianGrid:
    return hcipy.make_pupil_grid(pupil_pixels, TELESCOPE_DIAMETER)


def make_focal_grid(pixels_per_lambda_d: float, field_of_view: float) -> hcipy.CartesianGrid:
    """Focal grid in units of lambda/D: ``field_of_view`` is the half width (5.5 -> 33 pixels at q=3)."""
    return hcipy.make_focal_grid(pixels_per_lambda_d, field_of_view, spatial_resolution=1.0)


def _spiders(widths_and_angles, grid):
    mask = grid.ones()
    for width, angle in widths_and_angles:
        mask *= hcipy.make_spider_infinite([0, 0], angle, width)(grid)
    return mask


def _elt_spider_layout(extra_width: float = 0.0):
    layout = []
    for k in range(6):
        angle = 30.0 + 60.0 * k
        width = CRANE_SPIDER_WIDTH if np.isclose(angle, CRANE_SPIDER_ANGLE) else SPIDER_WIDTH
        layout.append((width + extra_width, angle))
    return layout


def make_aperture(kind: str, grid: hcipy.CartesianGrid) -> hcipy.Field:
    """Grey-level pupil transmission: ``"circular"`` (D = 39.3 m) or ``"elt"``."""
    if kind == "circular":
        generator = hcipy.make_circular_aperture(TELESCOPE_DIAMETER)
    elif kind == "elt":
        segments = hcipy.make_elt_aperture(with_spiders=False)

        def generator(g):
            return segments(g) * _spiders(_elt_spider_layout(), g)

        # 798 hexagonal segments on a supersampled grid take seconds: cache the result on disk.
        values = _disk_cached("elt_aperture", ("elt", grid.shape, grid.delta, _elt_spider_layout()),
                              lambda: np.asarray(hcipy.evaluate_supersampled(generator, grid, SUPERSAMPLING)))
        return hcipy.Field(values, grid)
    else:
        raise ValueError(f"unknown aperture {kind!r}; expected 'circular' or 'elt'")
    return hcipy.evaluate_supersampled(generator, grid, SUPERSAMPLING)


def make_lyot_stop(grid: hcipy.CartesianGrid) -> hcipy.Field:
    """Lyot stop matched to the ELT pupil (see the module docstring)."""
    outer = hcipy.make_circular_aperture(0.95 * ELT_DIAMETER)
    inner = hcipy.make_circular_aperture(1.2 * ELT_INNER_DIAMETER)

    def generator(g):
        return outer(g) * (1 - inner(g)) * _spiders(_elt_spider_layout(0.02 * ELT_DIAMETER), g)

    return hcipy.evaluate_supersampled(generator, grid, SUPERSAMPLING)


def zernike_modes(grid: hcipy.CartesianGrid, first_noll: int, num_modes: int) -> np.ndarray:
    """Noll-normalised Zernike modes over the D = 39.3 m circle, shape (num_modes, pixels)."""
    basis = hcipy.make_zernike_basis(num_modes, TELESCOPE_DIAMETER, grid, starting_mode=first_noll)
    return np.asarray(basis.transformation_matrix).T.copy()


def mft_matrices(pupil_grid: hcipy.CartesianGrid, focal_grid: hcipy.CartesianGrid):
    """Separable Fourier matrices: focal field ``F = M1 @ E @ M2`` with E shaped (ny, nx)."""
    x, y = pupil_grid.separated_coords
    u, v = focal_grid.separated_coords
    m1 = np.exp(-2j * np.pi * np.outer(v, y) / TELESCOPE_DIAMETER)
    m2 = np.exp(-2j * np.pi * np.outer(x, u) / TELESCOPE_DIAMETER)
    return m1, m2


@dataclass(frozen=True)
class Optics:
    """Precomputed optics of one configuration (shared by all envs of a batch; read-only)."""

    pupil_pixels: int
    focal_type: str
    pixels_per_lambda_d: float
    field_of_view: float
    aperture: np.ndarray  # (N*N,) grey transmission
    focal_coords: np.ndarray  # (n,) pixel centres in lambda/D along one axis
    m1: np.ndarray  # (n, N) complex64
    m2: np.ndarray  # (N, n) complex64
    ideal_field: np.ndarray  # (n, n) complex64, SI focal field of the unaberrated pupil
    ideal_peak: float  # peak of |ideal_field|^2: every image is normalised by it
    vortex_operator: np.ndarray | None  # VVC only: (2, n*n, P) complex64, P = pupil pixels in aperture
    vortex_pixels: np.ndarray | None  # VVC only: (P,) indices of the pupil pixels the operator acts on

    def __reduce__(self):
        # Pickle as the recipe, not the (large) operators: unpickling rebuilds or reuses the cache.
        return (build_optics, (self.pupil_pixels, self.focal_type, self.pixels_per_lambda_d, self.field_of_view))

    @property
    def focal_shape(self) -> tuple[int, int]:
        n = self.focal_coords.size
        return (n, n)


VORTEX_Q = 32  # HCIPy multi-scale sampling; HCIPy documents 32 as enough for charge 2


def _vortex_operator(pupil_grid, lyot_stop, m1, m2, pixels, chunk=64):
    """Dense pupil->focal operators of the +2 and -2 scalar vortices followed by the Lyot stop.

    With ``F`` the focal Fourier transform, ``L`` the Lyot stop and ``V`` HCIPy's multi-scale
    ``VortexCoronagraph``, the operator is ``M = F L V``. Its rows are built from the adjoint,
    ``M[k] = conj(V^H (L F^H e_k))``, with ``V^H`` = HCIPy's ``backward`` (exactly the adjoint):
    one propagation per focal pixel instead of one per pupil pixel.
    """
    m = m1.shape[0]
    lyot = np.asarray(lyot_stop).reshape(pupil_grid.shape)
    ops = np.empty((2, m * m, pixels.size), dtype=np.complex64)
    rows = np.arange(m * m)
    for k, charge in enumerate((2, -2)):
        vortex = hcipy.VortexCoronagraph(pupil_grid, charge, q=VORTEX_Q)
        for start in range(0, rows.size, chunk):
            v, u = np.divmod(rows[start:start + chunk], m)
            probes = np.conj(m1[v][:, :, None] * m2[:, u].T[:, None, :]) * lyot  # (chunk, ny, nx)
            wf = hcipy.Wavefront(hcipy.Field(probes.reshape(v.size, -1), pupil_grid), 1.0)
            back = np.asarray(vortex.backward(wf).electric_field)
            ops[k, start:start + v.size] = np.conj(back[:, pixels])
    return ops


def _disk_cached(name: str, key_parts, compute) -> np.ndarray:
    """``compute()``, saved under ``cache_dir()`` by a hash of ``key_parts`` (arrays and strings)."""
    key = hashlib.sha256(f"{hcipy.__version__}-q{VORTEX_Q}-ss{SUPERSAMPLING}".encode())
    for part in key_parts:
        key.update(np.ascontiguousarray(part).tobytes() if isinstance(part, np.ndarray) else str(part).encode())
    path = cache_dir() / f"{name}_{key.hexdigest()[:20]}.npy"
    if path.exists():
        return np.load(path)
    value = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
    np.save(tmp, value)
    os.replace(tmp, path)  # atomic: parallel workers never read a half-written file
    return value


@functools.lru_cache(maxsize=16)
def build_optics(pupil_pixels: int, focal_type: str, pixels_per_lambda_d: float = 3.0,
                 field_of_view: float = 5.5) -> Optics:
    """Build (once per process and configuration) the optics of one focal-plane type."""
    if focal_type not in ("SI", "PC", "VVC"):
        raise ValueError(f"unknown focal plane {focal_type!r}; expected 'SI', 'PC' or 'VVC'")
    pupil_grid = make_pupil_grid(pupil_pixels)
    focal_grid = make_focal_grid(pixels_per_lambda_d, field_of_view)
    aperture = make_aperture("elt" if focal_type == "VVC" else "circular", pupil_grid)
    m1, m2 = mft_matrices(pupil_grid, focal_grid)
    ideal = m1 @ np.asarray(aperture).reshape(pupil_grid.shape) @ m2
    vortex_operator = vortex_pixels = None
    if focal_type == "VVC":
        vortex_pixels = np.flatnonzero(np.asarray(aperture) > 0)
        lyot_stop = make_lyot_stop(pupil_grid)
        vortex_operator = _disk_cached(
            "vvc_operator", (np.asarray(aperture), np.asarray(lyot_stop), m1, m2, vortex_pixels),
            lambda: _vortex_operator(pupil_grid, lyot_stop, m1, m2, vortex_pixels))
    for arr in (m1, m2, ideal):
        arr.flags.writeable = False
    return Optics(
        pupil_pixels=pupil_pixels,
        focal_type=focal_type,
        pixels_per_lambda_d=pixels_per_lambda_d,
        field_of_view=field_of_view,
        aperture=np.asarray(aperture, dtype=np.float64),
        focal_coords=np.asarray(focal_grid.separated_coords[0]),
        m1=m1.astype(np.complex64),
        m2=m2.astype(np.complex64),
        ideal_field=ideal.astype(np.complex64),
        ideal_peak=float(np.max(np.abs(ideal) ** 2)),
        vortex_operator=vortex_operator,
        vortex_pixels=vortex_pixels,
    )
