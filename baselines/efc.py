"""Pair-wise probing + electric field conjugation (Give'on et al. 2007, 2011) behind a coronagraph.

With ``J`` the Jacobian of the focal-plane field with respect to the DM commands (from the
instrument model, :meth:`BenchCalibration.jacobian`) and ``E`` the field at the current command,
a probe pair ``+p_k, -p_k`` gives, per pixel and exactly for a field linear in the probe,

    I(+p_k) - I(-p_k) = 4 sum_ch Re(conj(E_ch) dE_ch,k),    dE_k = J p_k,

so ``K`` pairs give ``K`` linear equations per pixel in the ``2 x channels`` real unknowns of ``E``
(one channel for the perfect coronagraph, two incoherent ones for the vector vortex: at least two
pairs for PC, four for VVC), solved by least squares per pixel. EFC then cancels the estimated
field with the Tikhonov-regularised command

    dc = -gain (Re(J^H J) + alpha I)^-1 Re(J^H E),   alpha = regularization * max eig(Re(J^H J)).

Every probe frame is an env step, as on a bench: one iteration takes ``2 K`` frames, and the
correction is applied together with the next iteration's first probe. The probes are DM commands
fitted (least squares through ``J``) to focal fields of uniform amplitude with quarter-wave
relative phases (``1``, ``i sign(x)``, ``i sign(y)``, ``sign(x y)``), scaled to ``probe_nm`` of
RMS phase, so that each pixel sees probes of diverse phases.

Inputs, as on a bench: the frames rebuilt from the observation (noise included), the instrument
model (:class:`BenchCalibration`) and the controller's own commands. It never reads ``info``.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from baselines.controller import BenchController, _action_space
from ncpa_gym.calibration import BenchCalibration, frames_from_observation

__all__ = ["EFC"]

#: Tikhonov weight of the per-pixel field estimate, relative to the median probe power
ESTIMATE_RIDGE = 0.05

#: defaults per (coronagraph, dynamic), tuned with ``python -m benchmarks.research.tune_classical efc`` on
#: seeds from 1_000_000 (never the evaluation seeds). The VVC's photon noise needs larger probes
#: and a stronger regularisation. A moving screen changes the field between the probe frames by
#: more than a small probe does, and the correction lands 2 K frames late: on NCPA-DynamicPC-v0
#: (10 m/s, 10 Hz) a perfect correction 4 frames old leaves 190 nm of the screen's 289 nm in
#: control space, 8 frames old (the VVC's 4 pairs) 315 nm, more than none. So the dynamic defaults
#: are large probes and a low, leaky gain.
DEFAULTS = {
    ("PC", False): {"gain": 1.0, "regularization": 0.01, "probe_nm": 10.0, "leak": 1.0},
    ("VVC", False): {"gain": 0.8, "regularization": 0.3, "probe_nm": 30.0, "leak": 1.0},
    ("PC", True): {"gain": 0.3, "regularization": 0.01, "probe_nm": 100.0, "leak": 0.8},
    ("VVC", True): {"gain": 0.1, "regularization": 0.3, "probe_nm": 100.0, "leak": 0.8},
}


class EFC(BenchController):
    """Pair-wise probing + electric field conjugation (SB3 ``predict`` protocol).

    Args:
        env: the (single) PC or VVC ``ncpa_gym`` env it controls, of which only the calibration is
            read, or a ``BenchCalibration``.
        gain: fraction of the EFC command applied per iteration.
        regularization: Tikhonov ``alpha`` relative to the largest eigenvalue of ``Re(J^H J)``.
        probe_nm: RMS phase of each probe in nm.
        (``None`` here and for ``leak``: the tuned value of :data:`DEFAULTS` for the env.)
        probes: number of probes (pairs) per iteration (default: 2 per field channel, the least
            that determines the field).
        probing: ``"pairs"`` (the papers' pair-wise probing, ``2 K`` frames per iteration) or
            ``"single"`` (beyond the papers: one unprobed frame and one frame per probe, ``K + 1``
            frames, the probe's own intensity ``|J p|^2`` taken from the model).
        leak: the command kept from one iteration to the next (1 = none); below 1 it bounds the
            drift of the errors a moving aberration puts into the estimate.
    """

    name = "efc"

    def __init__(self, env: Any, gain: float | None = None, regularization: float | None = None,
                 probe_nm: float | None = None, probes: int | None = None, leak: float | None = None,
                 probing: str = "pairs"):
        cal = BenchCalibration.from_env(env)
        if cal.focal_type not in ("PC", "VVC"):
            raise ValueError(f"efc works behind a coronagraph (PC, VVC envs), not {cal.focal_type}: "
                             "use fast-and-furious on standard imaging")
        defaults = DEFAULTS[cal.focal_type, cal.dynamic]
        gain = defaults["gain"] if gain is None else gain
        regularization = defaults["regularization"] if regularization is None else regularization
        probe_nm = defaults["probe_nm"] if probe_nm is None else probe_nm
        leak = defaults["leak"] if leak is None else leak
        if not 0.0 < gain <= 2.0:
            raise ValueError(f"gain must be in (0, 2], got {gain}")
        if not 0.0 < leak <= 1.0:
            raise ValueError(f"leak must be in (0, 1], got {leak}")
        self.leak = float(leak)
        if probing not in ("pairs", "single"):
            raise ValueError(f"probing must be 'pairs' or 'single', got {probing!r}")
        self.probing = probing
        if not regularization >= 0:
            raise ValueError(f"regularization must be >= 0, got {regularization}")
        if not probe_nm > 0:
            raise ValueError(f"probe_nm must be > 0 (pair-wise probing needs a probe), got {probe_nm}")
        need = 2 * cal.channels
        probes = need if probes is None else probes
        if isinstance(probes, bool) or int(probes) != probes or not need <= probes <= 4 * need:
            raise ValueError(f"probes must be an integer in [{need}, {4 * need}] for {cal.focal_type} "
                             f"({cal.channels} field channel(s) need {need} pairs), got {probes!r}")
        self.calibration = cal
        self.gain, self.regularization, self.probe_nm = float(gain), float(regularization), float(probe_nm)
        self.n_probes = int(probes)
        self.action_space = _action_space(env, cal)

        jac = cal.jacobian()  # (C, n, n, K)
        self._jac = jac.reshape(-1, cal.num_modes)  # rows: channel-major pixels
        jr = np.concatenate([self._jac.real, self._jac.imag])
        normal = jr.T @ jr
        alpha = self.regularization * np.linalg.eigvalsh(normal).max()
        self._efc = np.linalg.solve(normal + alpha * np.eye(len(normal)), jr.T)
        self.probe_commands = self._design_probes(jac)
        # Probe fields per pixel: (pixels, probes, channels) complex.
        n_ch, n = cal.channels, cal.ideal_image.shape[0]
        fields = (self._jac @ self.probe_commands.T).reshape(n_ch, n * n, self.n_probes)
        self._probe_fields = np.transpose(fields, (1, 2, 0))
        h = np.concatenate([self._probe_fields.real, self._probe_fields.imag], axis=2)  # (P, K, 2C)
        # pairs: I(+p) - I(-p) = 4 Re(conj(E) dE); single: I(+p) - I(0) - |dE|^2 = 2 Re(conj(E) dE)
        self._h = (4.0 if probing == "pairs" else 2.0) * h
        self._probe_power = (np.abs(self._probe_fields) ** 2).sum(axis=2).T.reshape(self.n_probes, n, n)
        hth = np.einsum("pki,pkj->pij", self._h, self._h)
        # Pixels the probes barely reach are shrunk to zero rather than amplified.
        ridge = ESTIMATE_RIDGE * np.median(np.trace(hth, axis1=1, axis2=2)) / hth.shape[1]
        self._estimator = np.linalg.solve(hth + ridge * np.eye(hth.shape[1]), np.transpose(self._h, (0, 2, 1)))
        self._sequence = ([(k, s) for k in range(self.n_probes) for s in (1.0, -1.0)] if probing == "pairs"
                          else [(k, 1.0) for k in range(self.n_probes)] + [(0, 0.0)])  # unprobed last
        self._dm = np.zeros(cal.num_modes)

    def _design_probes(self, jac: np.ndarray) -> np.ndarray:
        """(probes, K) commands in nm whose first-channel fields approximate uniform-amplitude
        targets of quarter-wave relative phases."""
        cal = self.calibration
        u = cal.ideal_image.shape[0]
        x = np.arange(u) - (u - 1) / 2
        xx, yy = np.meshgrid(x, x)  # columns are x
        targets = [np.ones_like(xx), 1j * np.sign(xx), 1j * np.sign(yy), np.sign(xx * yy) + 0j]
        targets += [np.exp(1j * np.pi * k / 4) * t for k in (1, 2, 3) for t in list(targets)]
        j0 = jac[0].reshape(u * u, -1)
        jr = np.concatenate([j0.real, j0.imag])
        normal = jr.T @ jr
        solve = np.linalg.solve(normal + 1e-3 * np.trace(normal) / len(normal) * np.eye(len(normal)), jr.T)
        out = []
        for t in targets[: self.n_probes]:
            c = solve @ np.concatenate([t.real.ravel(), t.imag.ravel()])
            out.append(self.probe_nm * c / np.linalg.norm(c))  # Noll-normalised modes: RMS = |c|
        return np.array(out)

    # ----------------------------------------------------------------------------- sensing
    def estimate_field(self, differences: np.ndarray) -> np.ndarray:
        """The focal fields (channels, n, n) from the probe differences (probes, n, n): pairs,
        ``I(+p) - I(-p)``; single, ``I(+p) - I(0) - |J p|^2``."""
        cal = self.calibration
        n_ch, n = cal.channels, cal.ideal_image.shape[0]
        d = np.asarray(differences, dtype=np.float64).reshape(self.n_probes, -1).T  # (P, K)
        x = np.einsum("pik,pk->pi", self._estimator, d)  # (P, 2C): Re of each channel, then Im
        field = x[:, :n_ch] + 1j * x[:, n_ch:]
        return field.T.reshape(n_ch, n, n)

    def correction(self, field: np.ndarray) -> np.ndarray:
        """The EFC command change (nm) that cancels ``field`` (channels, n, n), times the gain."""
        e = np.asarray(field).reshape(-1)
        return -self.gain * (self._efc @ np.concatenate([e.real, e.imag]))

    # ----------------------------------------------------------------------------- protocol
    def reset(self) -> None:
        """Forget the command history and the probe frames (a new episode starts from a flat DM)."""
        self._dm[:] = 0.0
        self._base = np.zeros(self.calibration.num_modes)
        self._frames: list[np.ndarray] = []
        self._next = 0

    def predict(self, observation: Mapping[str, Any], state=None, episode_start=None, deterministic=True):
        if not self._begin(observation, episode_start) and self._next > 0:
            # the newest frame is the one of the probe sent last
            self._frames.append(frames_from_observation(self.calibration, observation)[0])
        z_max = self.calibration.z_max
        if len(self._frames) == len(self._sequence):
            frames = np.array(self._frames)
            if self.probing == "pairs":
                differences = frames[0::2] - frames[1::2]
            else:
                differences = frames[:-1] - frames[-1] - self._probe_power
            field = self.estimate_field(differences)
            self._base = np.clip(self.leak * self._base + self.correction(field), -z_max, z_max)
            self._frames, self._next = [], 0
        k, sign = self._sequence[self._next]
        self._next += 1
        return self._send(self._base + sign * self.probe_commands[k]), state
