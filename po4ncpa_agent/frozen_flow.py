"""Beyond the paper: a one-frame forecast of the tracked aberration under frozen flow.

An integrator corrects the aberration of the last frame, one frame late: on ``NCPA-Dynamic*``
(10 m/s at 10 frames/s, 1.22 pupil pixels per frame) that delay is what separates fitting + delay
from fitting. Frozen flow makes the next frame predictable: the phase at ``t + 1`` is the phase at
``t`` moved by the wind, ``phi_{t+1}(x) = phi_t(x - s)``, and what enters at the pupil's edge is
predicted from the von Karman statistics. In the optics model's modes that is a linear map,
``a_{t+1} ~ a_t @ T(s)``, the least-squares (Wiener) predictor of synthetic von Karman screens
moved by ``s`` pixels. It does not depend on r0 and barely on the outer scale: on dynamic SI's
own screens (true coefficients, 1500 frames) its error on the DM modes is 1.7e-5 rad^2 at the
assumed L0 = 25 m (1.2e-5 at the env's 500 m), against 7.8e-4 for holding the last frame; a pure
shift of the modes' polynomials (no statistics for the entering edge) does worse than holding
(1.2e-3).

The wind ``s`` is given (:func:`env_wind` reads an ncpa_gym env's configured wind), as a Wiener
predictor is given its turbulence model. Fitting it to the tracked frames was measured and is
not offered: on the tracked states the fits read 0.4-1.45 pixel per frame for the true 1.22
(``docs/reproduction.md``, section 3).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["FrozenFlowForecast", "env_wind"]


class FrozenFlowForecast:
    """The linear one-frame forecast ``a @ T(s)`` of an optics model's modal state.

    Args:
        projector: (P, N) least squares of a pupil phase (N pixels, row-major n x n) on the
            model's P modes (piston and any mode the env removes from its screens kept out).
        pixel_size: pupil pixel size (m), for the outer scale.
        outer_scale: the assumed von Karman outer scale (m).
        screens: synthetic screens per transition (each gives four windows).
        grid: size (pixels) of the periodic synthetic screens.
        seed: seed of the synthetic screens (the same screens for every shift, so ``T`` is smooth
            in the shift).
    """

    def __init__(self, projector: np.ndarray, pixel_size: float, outer_scale: float = 25.0,
                 screens: int = 400, grid: int = 128, seed: int = 0):
        projector = np.asarray(projector, dtype=np.float64)
        n = int(round(np.sqrt(projector.shape[-1]))) if projector.ndim == 2 else 0
        if n == 0 or n * n != projector.shape[1]:
            raise ValueError(f"projector must be (P, n*n), got {projector.shape}")
        if not (pixel_size > 0 and outer_scale > 0) or screens < 1 or grid < 2 * n:
            raise ValueError("pixel_size and outer_scale must be > 0, screens >= 1 and grid >= "
                             f"2 x the pupil's {n} pixels")
        self.projector, self.n = projector, n
        self.pixel_size, self.outer_scale = float(pixel_size), float(outer_scale)
        self.screens, self.grid, self.seed = int(screens), int(grid), int(seed)
        f = np.fft.fftfreq(self.grid)  # cycles per pixel
        self._fx, self._fy = np.meshgrid(f, f)
        psd = (self._fx ** 2 + self._fy ** 2 + (self.pixel_size / self.outer_scale) ** 2) ** (-11 / 6)
        psd[0, 0] = 0.0
        self._amplitude = np.sqrt(psd)
        self._solve: tuple[float, np.ndarray] | None = None  # ridge, (P, W) least-squares solve

    @classmethod
    def for_model(cls, model, **kwargs) -> "FrozenFlowForecast":
        """The forecast in an :class:`OpticsDynamics`' modes (pupil of ``ncpa_gym``'s telescope).
        The env removes piston from every screen, and tip/tilt unless its DM has them: the
        projection keeps out those of Z1-Z3 that the model's modes do not span."""
        from ncpa_gym.optics import TELESCOPE_DIAMETER, make_pupil_grid, zernike_modes

        amplitude = model.amplitude.detach().double()
        n = amplitude.shape[-1]
        weights = amplitude.flatten().numpy()  # the env's projections weigh by the aperture
        maps = torch.cat([model.command_maps, model.extra_maps]).detach().double()
        maps = maps.flatten(1).numpy()
        low = zernike_modes(make_pupil_grid(n), 1, 3)
        removed = [low[0]] + [z for z in low[1:] if _residual(maps, z, weights) > 1e-3]
        basis = np.vstack(removed + [maps])
        gram = (basis * weights) @ basis.T
        projector = np.linalg.solve(gram, basis * weights)[len(removed):]
        return cls(projector, TELESCOPE_DIAMETER / n, **kwargs)

    def transition(self, shift, ridge: float = 1e-6) -> torch.Tensor:
        """(P, P) ``T`` with ``a_{t+1} ~ a_t @ T`` for a wind of ``shift`` = (x, y) pupil pixels
        per frame (ridge relative to the mean variance of the modes)."""
        shift = np.asarray(shift, dtype=np.float64)
        if shift.shape != (2,) or not np.isfinite(shift).all():
            raise ValueError(f"shift must be (x, y) pixels per frame, got {shift!r}")
        if self._solve is None or self._solve[0] != ridge:  # the shift-free half, once
            x = self._windows(None)
            gram = x.T @ x
            lam = ridge * np.trace(gram) / len(gram)
            self._solve = (ridge, np.linalg.solve(gram + lam * np.eye(len(gram)), x.T))
        t = self._solve[1] @ self._windows(shift)
        return torch.as_tensor(t, dtype=torch.float32)

    def _windows(self, shift: np.ndarray | None) -> np.ndarray:
        """Modal coefficients (W, P) of the synthetic windows, moved by ``shift`` (None: not
        moved), four windows per periodic screen."""
        rng = np.random.default_rng(self.seed)
        ramp = (1.0 if shift is None
                else np.exp(-2j * np.pi * (self._fx * shift[0] + self._fy * shift[1])))
        n, half = self.n, self.grid // 2
        out = []
        for start in range(0, self.screens, 50):
            count = min(50, self.screens - start)
            noise = rng.standard_normal((2, count, self.grid, self.grid))
            screen = np.fft.ifft2(self._amplitude * (noise[0] + 1j * noise[1]) * ramp).real
            windows = [screen[:, oy:oy + n, ox:ox + n] for oy in (0, half) for ox in (0, half)]
            out.append(np.concatenate(windows).reshape(-1, n * n) @ self.projector.T)
        return np.concatenate(out)


def _residual(maps: np.ndarray, z: np.ndarray, weights: np.ndarray) -> float:
    """Relative weighted residual of ``z``'s least squares on ``maps``' span."""
    coef = np.linalg.lstsq((maps * np.sqrt(weights)).T, z * np.sqrt(weights), rcond=None)[0]
    r = z - coef @ maps
    return float(np.sqrt((r ** 2 * weights).sum() / (z ** 2 * weights).sum()))


def env_wind(env) -> tuple[float, float]:
    """The configured wind of an ncpa_gym env, in pupil pixels per frame along (x, y): its
    screens move by ``wind_speed / frame_rate`` metres along +x every frame (0 when static)."""
    core = getattr(getattr(env, "unwrapped", env), "core", None)
    if core is None:
        raise ValueError("env_wind needs an ncpa_gym env (env.unwrapped.core)")
    from ncpa_gym.optics import TELESCOPE_DIAMETER

    cfg = core.config
    return (float(cfg.wind_speed / cfg.frame_rate / (TELESCOPE_DIAMETER / cfg.pupil_pixels)), 0.0)
