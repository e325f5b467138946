"""Optical model built with HCIPy: apertures, Zernike DM modes and focal-plane operators.

Everything here is computed once per configuration (and cached in-process); the per-step
physics in :mod:`ncpa_gym.core` only applies the precomputed operators. Units: pupil
coordinates in metres, focal-plane coordinates in lambda/D (D = ``TELESCOPE_DIAMETER``).

Focal plane types
-----------------
``"SI"``
    standard imaging: ``F = M1 @ E @ M2`` (a separable matrix Fourier transform).
``"PC"``
    perfect coronagraph (HCIPy's ``PerfectCoronagraph`` of order 2): the projection of the
    pupil field on the aperture is removed before imaging, ``E - A <A, E> / <A, A>``.
``"VVC"``
    charge-2 vector vortex with a Lyot stop, unpolarised light: the intensity is the mean of
    the two circular polarisations, which see scalar vortices of charge +2 and -2.
    The pupil-to-focal operator of each, ``F L V`` (HCIPy's multi-scale ``VortexCoronagraph``
    at q = 32, the Lyot stop, the focal Fourier transform), is a dense (1089, P) matrix
    built with HCIPy (``Optics.vortex_operator``, cached on disk, see ``cache_dir``; loaded
    only on first use: the calibration and the exact-model policy read it). The env applies
    it factored instead (``_vortex_factors``, also cached): its SVD truncated at
    ``VORTEX_RANK_TOL`` of the largest singular value (rank 319 of 1089 at 48 pupil pixels),
    the focal side expressed in the 24 x 24 subspace that the focal transform reaches.
    That reads 40 % of the dense matrices' bytes per image (a single env's step is bound by
    them) and is as close to plain HCIPy as the dense complex64 matrices are: both within
    a few 1e-9 of the PSF peak, 1e-6 of the brightest pixel (``tests/test_physics.py``).
    HCIPy's algorithm itself, batched as separable transforms (a 96 x 96 FFT level and two
    128 x 128 MFT levels, forward once and back for each charge), needs about 6.7 M complex
    multiply-adds and three FFTs per image, more than the dense product's 3.8 M, and timed
    no faster than it on one thread, so it is not used.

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
from collections.abc import Callable
from dataclasses import dataclass, field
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
    vortex_pixels: np.ndarray | None  # VVC only: (P,) indices of the pupil pixels the operator acts on
    # VVC only, the factored operators (``_vortex_factors``): with ``t = pupil @ vortex_left`` and
    # ``Z_c = t[:, c r:(c + 1) r] @ vortex_right[c]`` shaped (b, kv, ku), the focal fields (b, n, n)
    # of charge +2 (c = 0) and -2 (c = 1) are ``vortex_basis[0] @ Z_c @ vortex_basis[1]``.
    vortex_left: np.ndarray | None  # (P, 2 r) complex64: (S_r V_r^H)^T of the two charges side by side
    vortex_right: np.ndarray | None  # (2, r, kv ku) complex64
    vortex_basis: tuple[np.ndarray, np.ndarray] | None  # (n, kv), (ku, n) complex64
    _load_vortex_operator: Callable[[], np.ndarray] | None = field(default=None, repr=False, compare=False)

    def __reduce__(self):
        # Pickle as the recipe, not the (large) operators: unpickling rebuilds or reuses the cache.
        return (build_optics, (self.pupil_pixels, self.focal_type, self.pixels_per_lambda_d, self.field_of_view))

    @functools.cached_property
    def vortex_operator(self) -> np.ndarray | None:
        """VVC only: the dense (2, n*n, P) complex64 pupil->focal operators (charge +2, -2).

        Loaded (or built, minutes) on first access: the env itself uses ``vortex_left/right``.
        """
        if self._load_vortex_operator is None:
            return None
        return self._load_vortex_operator()

    @property
    def focal_shape(self) -> tuple[int, int]:
        n = self.focal_coords.size
        return (n, n)


VORTEX_Q = 32  # HCIPy multi-scale sampling; HCIPy documents 32 as enough for charge 2
# Singular values of the dense VVC operators kept, relative to the largest: at 1e-6 (rank 319 of
# 1089 for 48 pupil pixels) the images are as close to plain HCIPy as the dense complex64
# operators' (<= 3.2e-9 of the PSF peak against 4.3e-9 at 0-3 rad RMS of random phase); at 1e-5
# (rank 281) up to 1e-8, at 1e-4 (rank 242) 1.3e-7.
VORTEX_RANK_TOL = 1e-6
# Singular values of the focal Fourier matrices kept (24 of 33): the focal fields' subspace.
FOCAL_RANK_TOL = 1e-9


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


def _vortex_factors(operator: np.ndarray, m1: np.ndarray, m2: np.ndarray):
    """The dense VVC operators factored: ``(left, right, basis_v, basis_u)``, complex64.

    Per charge ``c`` the float64 SVD ``U S V^H`` of ``operator[c]``, truncated to one rank r for
    both charges (the largest number of singular values above ``VORTEX_RANK_TOL`` of the largest,
    over the two): ``left[c] = S_r V_r^H`` (r, P). The focal fields lie in the range of the focal
    transform, ``m1 X m2``: with orthonormal bases ``basis_v`` (m, kv) of the columns of ``m1`` and
    ``basis_u`` (m, ku) of the rows of ``m2`` (singular values above ``FOCAL_RANK_TOL``), a focal
    field is ``basis_v Z basis_u^T``, and ``right[c] = ((basis_v kron basis_u)^H U_r)^T`` (r, kv ku)
    maps ``left[c] @ pupil`` to ``Z`` (row-major).
    """
    bases = []
    for mat in (m1, m2.T):
        u, s, _ = np.linalg.svd(mat.astype(np.complex128), full_matrices=False)
        bases.append(u[:, :np.count_nonzero(s > FOCAL_RANK_TOL * s[0])])
    basis_v, basis_u = bases
    svds = [np.linalg.svd(op.astype(np.complex128), full_matrices=False) for op in operator]
    rank = max(int(np.count_nonzero(s > VORTEX_RANK_TOL * s[0])) for _, s, _ in svds)
    m = m1.shape[0]
    left = np.stack([s[:rank, None] * vh[:rank] for _, s, vh in svds])
    right = np.stack([np.einsum("va,ub,vur->rab", basis_v.conj(), basis_u.conj(),
                                u[:, :rank].reshape(m, m, rank)).reshape(rank, -1) for u, _, _ in svds])
    return tuple(a.astype(np.complex64) for a in (left, right, basis_v, basis_u))


def _disk_cached(name: str, key_parts, compute):
    """``compute()``, saved under ``cache_dir()`` by a hash of ``key_parts`` (arrays and strings).

    ``compute`` returns an array (saved as ``.npy``) or a tuple of arrays (``.npz``)."""
    key = hashlib.sha256(f"{hcipy.__version__}-q{VORTEX_Q}-ss{SUPERSAMPLING}".encode())
    for part in key_parts:
        key.update(np.ascontiguousarray(part).tobytes() if isinstance(part, np.ndarray) else str(part).encode())
    stem = f"{name}_{key.hexdigest()[:20]}"
    for suffix in (".npy", ".npz"):
        path = cache_dir() / (stem + suffix)
        if path.exists():
            if suffix == ".npy":
                return np.load(path)
            with np.load(path) as archive:
                return tuple(archive[f"arr_{i}"] for i in range(len(archive.files)))
    value = compute()
    suffix = ".npz" if isinstance(value, tuple) else ".npy"
    path = cache_dir() / (stem + suffix)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp{suffix}")
    if isinstance(value, tuple):
        np.savez(tmp, *value)
    else:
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
    load_operator = vortex_pixels = vortex_left = vortex_right = vortex_basis = None
    if focal_type == "VVC":
        vortex_pixels = np.flatnonzero(np.asarray(aperture) > 0)
        lyot_stop = make_lyot_stop(pupil_grid)
        key = (np.asarray(aperture), np.asarray(lyot_stop), m1, m2, vortex_pixels)

        def load_operator():
            return _disk_cached("vvc_operator", key,
                                lambda: _vortex_operator(pupil_grid, lyot_stop, m1, m2, vortex_pixels))

        left, vortex_right, basis_v, basis_u = _disk_cached(
            "vvc_factors", key + (f"rank-tol-{VORTEX_RANK_TOL!r}-{FOCAL_RANK_TOL!r}",),
            lambda: _vortex_factors(load_operator(), m1, m2))
        vortex_left = np.ascontiguousarray(np.concatenate(list(left), axis=0).T)  # (P, 2 r)
        vortex_basis = (basis_v, np.ascontiguousarray(basis_u.T))
        for arr in (vortex_left, vortex_right, *vortex_basis):
            arr.flags.writeable = False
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
        vortex_pixels=vortex_pixels,
        vortex_left=vortex_left,
        vortex_right=vortex_right,
        vortex_basis=vortex_basis,
        _load_vortex_operator=load_operator,
    )
