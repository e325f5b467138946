"""What a focal-plane wavefront-sensing bench has calibrated, read once from an ``ncpa_gym`` env.

The classical controllers (``baselines.fast_and_furious``, ``baselines.efc``) and the tracked-state
controllers of ``po4ncpa_agent`` read the bench from here. The classical controllers use only this and their
own command history: the pupil amplitude, the phase maps of the DM modes and their stroke, the
focal-plane sampling (the Fourier matrices), the coronagraph's model and the ideal image that the
observation has subtracted. Never the aberration, never ``info``.

Field convention (shared with the env): with ``phi`` the pupil phase in radians and ``A`` the pupil
amplitude, the SI field is ``F(A exp(i phi)) / sqrt(peak)`` (``F = M1 @ . @ M2``), so that
``|field|^2`` is the image normalised by the ideal SI peak. The PC subtracts the field's pupil mean
times the ideal field; the VVC is two incoherent channels ``V_+-(A exp(i phi)) / sqrt(2 peak)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np

__all__ = ["BenchCalibration", "frames_from_observation"]


@dataclass(frozen=True)
class BenchCalibration:
    """The calibrated optics of one bench (read-only arrays).

    Attributes:
        focal_type: ``"SI"``, ``"PC"`` or ``"VVC"``.
        aperture: (N, N) pupil amplitude.
        mode_maps: (K, N*N) phase in rad of 1 nm of each DM mode.
        z_max: (K,) stroke of each mode in nm (``|c| <= z_max``; a unit action moves ``z_max``).
        m1, m2: focal Fourier matrices, ``F = m1 @ E @ m2``.
        ideal_field: (n, n) unaberrated SI field over ``sqrt(peak)`` (real for a point-symmetric
            pupil on centred grids).
        ideal_image: (n, n) the unaberrated image of this path (what the observation subtracts).
        vortex_operator, vortex_pixels: VVC only, the pupil -> focal operators of the two channels.
    """

    focal_type: str
    aperture: np.ndarray
    mode_maps: np.ndarray
    z_max: np.ndarray
    m1: np.ndarray
    m2: np.ndarray
    ideal_field: np.ndarray
    ideal_peak: float
    ideal_image: np.ndarray
    vortex_operator: np.ndarray | None
    vortex_pixels: np.ndarray | None
    dynamic: bool

    @classmethod
    def from_env(cls, env: Any) -> "BenchCalibration":
        """Read the calibration of an ``ncpa_gym`` env (single env, any wrapper); a
        :class:`BenchCalibration` is returned as it is."""
        if isinstance(env, BenchCalibration):
            return env
        if hasattr(env, "num_envs"):
            raise TypeError("a classical controller drives one env; got a vector env")
        core = getattr(getattr(env, "unwrapped", None), "core", None)
        if core is None:
            raise TypeError(f"{env!r} is not an ncpa_gym env (it has no unwrapped.core)")
        return _calibration(core)

    def with_aperture(self, aperture: np.ndarray) -> "BenchCalibration":
        """The same bench behind another pupil mask (SI and PC only): the ideal field, peak and
        image follow the new aperture; the DM maps, stroke and sampling stay."""
        if self.focal_type == "VVC":
            raise ValueError("with_aperture: the VVC's operators are built for its own pupil")
        n = self.aperture.shape[0]
        aperture = np.asarray(aperture, dtype=np.float64).reshape(n, n)
        ideal = self.m1 @ aperture @ self.m2
        peak = float(np.max(np.abs(ideal) ** 2))
        field = ideal / np.sqrt(peak)
        image = np.abs(field) ** 2 if self.focal_type == "SI" else np.zeros(field.shape)
        return dataclasses.replace(self, aperture=_read_only(aperture), ideal_field=_read_only(field),
                                   ideal_peak=peak, ideal_image=_read_only(image))

    # --------------------------------------------------------------------------------- model
    @property
    def num_modes(self) -> int:
        return self.mode_maps.shape[0]

    @property
    def channels(self) -> int:
        """Mutually incoherent focal fields whose intensities add (2 for the VVC, else 1)."""
        return 2 if self.focal_type == "VVC" else 1

    def fields(self, phase: np.ndarray) -> np.ndarray:
        """Focal fields (channels, n, n) of a pupil phase (N*N,) in rad: ``sum |.|^2`` is the image."""
        n = self.aperture.shape[0]
        pupil = self.aperture.ravel() * np.exp(1j * np.asarray(phase, dtype=np.float64).ravel())
        return self._propagate(pupil.reshape(1, n, n))[0]

    def _propagate(self, pupils: np.ndarray) -> np.ndarray:
        """Linear optics of the path: pupil fields (B, N, N) -> focal fields (B, channels, n, n)."""
        b, n = pupils.shape[0], pupils.shape[1]
        scale = 1.0 / np.sqrt(self.ideal_peak)
        if self.focal_type == "VVC":
            flat = pupils.reshape(b, -1)[:, self.vortex_pixels]
            out = np.einsum("cqp,bp->bcq", self.vortex_operator, flat) * (scale / np.sqrt(2.0))
            m = self.ideal_image.shape[0]
            return out.reshape(b, 2, m, m)
        focal = np.einsum("ij,bjk,kl->bil", self.m1, pupils, self.m2) * scale
        if self.focal_type == "PC":
            a = self.aperture.ravel()
            mean = pupils.reshape(b, -1) @ a / (a @ a)
            focal = focal - mean[:, None, None] * self.ideal_field[None]
        return focal[:, None]

    def jacobian(self) -> np.ndarray:
        """d fields / d DM command (nm) at a flat wavefront: (channels, n, n, K) complex.

        Computed once per optical configuration and cached (the phase is ``screen - maps @ c``,
        so a command's first-order field is ``-i`` times the field of its phase map).
        """
        return _jacobian(self)


def frames_from_observation(calibration: BenchCalibration, observation: Mapping[str, Any]) -> np.ndarray:
    """The two camera frames (o_t, o_{t-1}) rebuilt from an observation: ``o^3 + ideal image``."""
    images = np.asarray(observation["images"], dtype=np.float64)
    if images.ndim != 3 or images.shape[0] != 2 or images.shape[1:] != calibration.ideal_image.shape:
        raise ValueError(f"expected observation['images'] of shape (2, {calibration.ideal_image.shape[0]}, "
                         f"{calibration.ideal_image.shape[1]}) from one env, got {images.shape}")
    return images * images * images + calibration.ideal_image  # ``**3`` calls pow: 300x slower here


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.array(a)
    a.flags.writeable = False
    return a


def _calibration(core: Any) -> BenchCalibration:
    cfg, optics = core.config, core.optics
    n = cfg.pupil_pixels
    ideal_field = np.asarray(optics.ideal_field, dtype=np.complex128) / np.sqrt(optics.ideal_peak)
    return BenchCalibration(
        focal_type=optics.focal_type,
        aperture=_read_only(np.asarray(optics.aperture, dtype=np.float64).reshape(n, n)),
        mode_maps=_read_only(np.asarray(core.dm_modes_rad, dtype=np.float64)),
        z_max=_read_only(np.asarray(core.z_max, dtype=np.float64)),
        m1=_read_only(np.asarray(optics.m1, dtype=np.complex128)),
        m2=_read_only(np.asarray(optics.m2, dtype=np.complex128)),
        ideal_field=_read_only(ideal_field),
        ideal_peak=float(optics.ideal_peak),
        ideal_image=_read_only(np.asarray(core.ideal_image, dtype=np.float64)),
        vortex_operator=None if optics.vortex_operator is None else optics.vortex_operator,
        vortex_pixels=None if optics.vortex_pixels is None else optics.vortex_pixels,
        dynamic=bool(cfg.dynamic),
    )


_JACOBIANS: dict[tuple, np.ndarray] = {}


def _jacobian(cal: BenchCalibration) -> np.ndarray:
    key = (cal.focal_type, cal.aperture.shape[0], cal.ideal_image.shape[0], cal.num_modes,
           hash(cal.mode_maps.tobytes()), hash(cal.m2.tobytes()), hash(cal.aperture.tobytes()))
    jac = _JACOBIANS.get(key)
    if jac is None:
        n = cal.aperture.shape[0]
        pupils = (-1j * cal.aperture.ravel() * cal.mode_maps).reshape(-1, n, n)
        jac = np.moveaxis(cal._propagate(pupils), 0, -1)  # (channels, n, n, K)
        jac.flags.writeable = False
        _JACOBIANS[key] = jac
    return jac
