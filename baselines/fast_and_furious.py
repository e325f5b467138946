"""Fast & Furious: sequential phase diversity for standard imaging (Keller et al. 2012;
Korkiakoski et al. 2014), written here from the papers' equations.

Small-phase model of the image, with ``a`` the (real) ideal field, ``G_m = F(A Z_m)`` the focal
field of DM mode ``m`` and ``r`` the residual's modal coefficients (``phase = sum r_m Z_m``):

    E ~ sqrt(S) a + i G r = (sqrt(S) a - y) + i v,   y = Im(G) r (odd modes), v = Re(G) r (even)
    p ~ S a^2 - 2 sqrt(S) a y + y^2 + v^2

so the odd part of the image ``p_o = (p - p(-u)) / 2 = -2 sqrt(S) a y`` is linear in the odd modes
(one frame suffices), and its even part gives only ``v^2 = p_e - S a^2 - y^2``. ``S`` is the
Strehl (the second-order term ``F(A phi^2)`` lowers the core), read off the image centre where
neither ``y`` nor ``v`` reaches (the modes have no piston). The sign of ``v`` comes from the
previous frame: the DM change between the two frames is known (the controller's own commands), so
``v_t = v_{t-1} + v_d`` with ``v_d = -Re(G) dc`` and

    v_t^2 - v_{t-1}^2 = 2 v_t v_d - v_d^2   =>   sign(v_t) = sign(v_d (v_t^2 - v_{t-1}^2 + v_d^2)).

The magnitude is taken from ``v_t^2`` and the sign from the difference, per pixel; pixels where
``|v_d|`` is small (the sign is unreliable there) are down-weighted by ``v_d^2 / (v_d^2 + eps)``.
Both parts are projected on the DM modes by regularised least squares and a leaky integrator
closes the loop, ``c_{t+1} = leak c_t + gain r_hat``.

An episode starts with no diversity (``o_{t-1} = o_t``, flat DM): the first command corrects the
odd modes and adds a known even diversity (a focus of ``diversity_nm``); the loop's own even
corrections are the diversity after that, and the focus is applied again whenever the last DM
change had (almost) no even part (with alternating sign, so that repeated probes do not add up).

Inputs, as on a bench: the two frames rebuilt from the observation (``o^3 + ideal image``, noise
included), the pupil amplitude, the DM mode maps and stroke (:class:`BenchCalibration`) and the
controller's own command history. It never reads ``info`` or the true aberration.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from baselines.controller import BenchController, _action_space
from ncpa_gym.calibration import BenchCalibration, frames_from_observation

__all__ = ["FastAndFurious"]

#: default gains, tuned with ``python -m benchmarks.research.tune_classical fast-and-furious`` on seeds from
#: 1_000_000 (never the evaluation seeds): a moving aberration wants the faster loop
STATIC_GAIN, DYNAMIC_GAIN = 0.6, 1.0

#: largest imaginary part of the ideal field, relative to its real part, that F&F accepts
ASYMMETRY_TOLERANCE = 1e-2

#: a mode is odd/even when its focal field's real/imaginary part carries less than this share
PARITY_TOLERANCE = 1e-4


class FastAndFurious(BenchController):
    """Fast & Furious focal-plane wavefront sensing + leaky integrator (SB3 ``predict`` protocol).

    Args:
        env: the (single) standard-imaging ``ncpa_gym`` env it controls, of which only the
            calibration is read (:meth:`BenchCalibration.from_env`), or a ``BenchCalibration``.
        gain: integrator gain on the estimated residual (default: :data:`STATIC_GAIN` or
            :data:`DYNAMIC_GAIN` by the env).
        leak: integrator leak (1 = none).
        regularization: Tikhonov weight of the modal least squares, relative to the mean diagonal
            of the normal matrix.
        field_epsilon: ``eps`` of the odd part's division by the ideal field, relative to the
            peak of ``a^2`` (pixels darker than that carry little weight).
        sign_epsilon: ``eps`` of the sign weights, relative to the mean ``v_d^2``.
        diversity_nm: amplitude of the focus diversity applied when the last command had no even
            part (first step of an episode).
        min_diversity: re-apply the focus when the even field change ``|v_d|^2`` of the last command
            is below this fraction of the even field power ``|v|^2``.
    """

    name = "fast-and-furious"

    def __init__(self, env: Any, gain: float | None = None, leak: float = 1.0, regularization: float = 1e-3,
                 sign_epsilon: float = 0.05, diversity_nm: float = 40.0, min_diversity: float = 1e-4,
                 field_epsilon: float = 1e-4):
        cal = BenchCalibration.from_env(env)
        if cal.focal_type != "SI":
            raise ValueError(f"fast-and-furious works on standard imaging (SI envs), not {cal.focal_type}: "
                             "use efc behind a coronagraph")
        if gain is None:
            gain = DYNAMIC_GAIN if cal.dynamic else STATIC_GAIN
        for name, value, low, high in (("gain", gain, 0.0, 2.0), ("leak", leak, 0.0, 1.0)):
            if not (low < value <= high):
                raise ValueError(f"{name} must be in ({low}, {high}], got {value}")
        if regularization < 0 or sign_epsilon < 0 or min_diversity < 0 or not field_epsilon > 0:
            raise ValueError("regularization, sign_epsilon and min_diversity must be >= 0 and "
                             "field_epsilon > 0")
        if not diversity_nm > 0:
            raise ValueError(f"diversity_nm must be > 0 (F&F needs a known even phase change to find the "
                             f"sign of the even modes), got {diversity_nm}")
        self.calibration = cal
        self.gain, self.leak = float(gain), float(leak)
        self.regularization, self.sign_epsilon = float(regularization), float(sign_epsilon)
        self.diversity_nm, self.min_diversity = float(diversity_nm), float(min_diversity)
        self.field_epsilon = float(field_epsilon)
        self.action_space = _action_space(env, cal)

        a = cal.ideal_field
        # The ELT pupil's one thicker spider breaks the point symmetry a little (imaginary part
        # 0.24 % of the real one): F&F then works with the pupil's symmetric part.
        if np.abs(a.imag).max() > ASYMMETRY_TOLERANCE * np.abs(a.real).max():
            raise ValueError("fast-and-furious needs a (nearly) point-symmetric pupil on centred grids "
                             "(the ideal focal field must be real)")
        self._a = a.real.ravel()
        n = cal.ideal_image.shape[0]
        self._centre = (n // 2) * n + n // 2 if n % 2 else int(np.argmax(self._a))
        self._a2_centre = self._a[self._centre] ** 2
        k = cal.num_modes
        # Mode parity from the maps themselves; their fields through the pupil's symmetric part.
        n_pupil = cal.aperture.shape[0]
        maps = cal.mode_maps.reshape(k, n_pupil, n_pupil)
        flipped = maps[:, ::-1, ::-1]
        odd_share = ((maps - flipped) ** 2).sum((1, 2)) / (4 * (maps ** 2).sum((1, 2)))
        self._odd = np.flatnonzero(odd_share > 1 - PARITY_TOLERANCE)
        self._even = np.flatnonzero(odd_share < PARITY_TOLERANCE)
        if self._odd.size + self._even.size != k or not self._even.size:
            raise ValueError("fast-and-furious needs DM modes of pure parity (even or odd in the pupil), "
                             "such as Zernike modes on a centred grid, and at least one even mode")
        symmetric = 0.5 * (cal.aperture + cal.aperture[::-1, ::-1])
        g = np.einsum("ij,kjl,lm->kim", cal.m1, symmetric * maps, cal.m2).reshape(k, n * n).T
        g /= np.sqrt(cal.ideal_peak)  # g[:, m] = F(A_s Z_m), the field of 1 nm of mode m
        self._g_odd = g.imag[:, self._odd]  # y = g_odd @ r_odd
        self._g_even = g.real[:, self._even]  # v = g_even @ r_even
        # Odd modes: y = -p_o / (2 sqrt(S) a), weighted by a^2 / (a^2 + eps) (Keller et al.'s
        # regularised division): least squares in the field, not in the intensity, whose a^2
        # weighting would alias the phase beyond the basis into the modes through the core.
        a2 = self._a ** 2
        w = a2 / (a2 + self.field_epsilon * a2.max())
        normal = (self._g_odd * w[:, None]).T @ self._g_odd
        with np.errstate(divide="ignore", invalid="ignore"):
            to_y = np.where(a2 > 0, -0.5 * w / self._a, 0.0)  # w * (-1 / (2 a)), finite at a = 0
        self._odd_solver = np.linalg.solve(normal + self._ridge(normal), self._g_odd.T * to_y[None, :])
        self._focus = np.zeros(cal.num_modes)
        self._focus[self._even[0]] = self.diversity_nm  # the lowest even mode: focus for Zernikes
        self._flip = np.arange(n * n)[::-1]  # point reflection u -> -u of a flattened centred image
        self._dm = np.zeros(cal.num_modes)
        self._last_change = np.zeros(cal.num_modes)
        self._probe_sign = -1.0

    # ------------------------------------------------------------------------------ helpers
    def _ridge(self, normal: np.ndarray) -> np.ndarray:
        return self.regularization * max(np.trace(normal) / len(normal), 1e-30) * np.eye(len(normal))

    def _odd_part(self, p: np.ndarray, strehl: float) -> tuple[np.ndarray, np.ndarray]:
        """Odd-mode coefficients (nm) of one frame and their field ``y`` on the pixels."""
        p_odd = 0.5 * (p - p[self._flip])
        r_odd = (self._odd_solver @ p_odd) / np.sqrt(max(strehl, 1e-3))
        return r_odd, self._g_odd @ r_odd

    def estimate(self, frames: np.ndarray, dm_change: np.ndarray | None) -> tuple[np.ndarray, bool]:
        """The residual's modal coefficients (nm) in the newest frame, and whether its even part
        was estimated (it needs a known even diversity between the two frames).

        Args:
            frames: (2, n, n) images (p_t, p_{t-1}) normalised by the ideal peak.
            dm_change: ``c_t - c_{t-1}`` in nm, the command change between the two frames, or
                ``None`` when there was none (then only the odd modes are estimated).
        """
        p2, p1 = (np.asarray(f, dtype=np.float64).ravel() for f in frames)
        s2 = p2[self._centre] / self._a2_centre
        k = self.calibration.num_modes
        r = np.zeros(k)
        r_odd, y2 = self._odd_part(p2, s2)
        r[self._odd] = r_odd
        if dm_change is None or not np.any(dm_change[self._even]):
            return r, False
        v_d = -self._g_even @ dm_change[self._even]
        s1 = p1[self._centre] / self._a2_centre
        _, y1 = self._odd_part(p1, s1)
        sym2 = 0.5 * (p2 + p2[self._flip])
        sym1 = 0.5 * (p1 + p1[self._flip])
        v2_sq = sym2 - s2 * self._a ** 2 - y2 ** 2
        v1_sq = sym1 - s1 * self._a ** 2 - y1 ** 2
        change = float(v_d @ v_d)
        if change < self.min_diversity * max(float(np.abs(v2_sq).sum()), 1e-30):
            return r, False  # no usable even diversity: odd part only
        sign = np.sign(v_d * (v2_sq - v1_sq + v_d ** 2))  # v_t^2 - v_{t-1}^2 + v_d^2 = 2 v_t v_d
        v2 = sign * np.sqrt(np.maximum(v2_sq, 0.0))
        w = v_d ** 2 / (v_d ** 2 + self.sign_epsilon * change / v_d.size)
        gw = self._g_even * w[:, None]
        normal = gw.T @ self._g_even
        r[self._even] = np.linalg.solve(normal + self._ridge(normal), gw.T @ v2)
        return r, True

    # ----------------------------------------------------------------------------- protocol
    def reset(self) -> None:
        """Forget the command history (a new episode starts from a flat DM)."""
        self._dm[:] = 0.0
        self._last_change[:] = 0.0
        self._probe_sign = -1.0

    def take_over(self, dm: np.ndarray, last_change: np.ndarray) -> None:
        """Continue an episode from the DM that another controller left: its command ``dm`` and
        the change ``last_change`` it made before the newest frame (nm; the diversity of the
        next even-sign estimate). Used by a hybrid that hands the loop back to F&F mid-episode."""
        k = self.calibration.num_modes
        dm, last_change = np.asarray(dm, dtype=np.float64), np.asarray(last_change, dtype=np.float64)
        if dm.shape != (k,) or last_change.shape != (k,):
            raise ValueError(f"take_over needs dm and last_change of shape ({k},), got {dm.shape} "
                             f"and {last_change.shape}")
        self._dm = np.clip(dm, -self.calibration.z_max, self.calibration.z_max)
        self._last_change = last_change.copy()
        self._started = True

    def predict(self, observation: Mapping[str, Any], state=None, episode_start=None, deterministic=True):
        self._begin(observation, episode_start)
        frames = frames_from_observation(self.calibration, observation)
        r, even_estimated = self.estimate(frames, self._last_change)
        target = self.leak * self._dm + self.gain * r
        if not even_estimated:  # alternate the focus's sign so that repeated probes do not add up
            self._probe_sign = -self._probe_sign
            target = target + self._probe_sign * self._focus
        before = self._dm
        action = self._send(target)
        self._last_change = self._dm - before
        return action, state
