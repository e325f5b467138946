"""Beyond the paper: the configuration of a tracked-state controller, and its defaults per focal plane.

A :class:`~.controller.TrackedController` has three parts, each configured by a small frozen
dataclass:

- :class:`EstimatorConfig`, the optics model's tracked state (:class:`~.estimator.TrackedEstimator`):
  the fit, its twin check, the frozen-flow forecast, the model's extra modes and the known dither
  the fit needs;
- :class:`ControlConfig`, the control law: the integrator's gain (a learned policy on the state,
  :class:`~.control_law.LatentActor`, replaces the integrator when the controller is given one);
- :class:`SupervisorConfig`, what commands when the tracking does not
  (:class:`~.supervisor.Supervisor`): the known probes of an episode's start, or the Fast &
  Furious acquisition and its relock for large aberrations.

:class:`TrackedConfig` holds the three. A field left None takes the default of the focal plane
(``DEFAULTS``, ``FORECAST_DEFAULTS``, ``DIVERSITY``, :func:`default_estimator`), chosen from
measurements (``docs/research_notes.md``); :meth:`TrackedConfig.resolve` fills them, and a
checkpoint stores the resolved config. This module imports neither torch nor the optics, so that
the CLI's help stays cheap.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

__all__ = ["ACQUIRE_STEPS", "ACQUISITIONS", "ControlConfig", "DEFAULTS", "DIVERSITY", "ESTIMATORS",
           "EstimatorConfig", "FOCAL_PLANES", "FORECAST_DEFAULTS", "LINEARISED_CURVATURE_EVERY",
           "LINEARISED_ITERATIONS", "PRIOR_WEIGHT", "RELOCK_FROM", "STATIC_DIVERSITY_DITHER",
           "SupervisorConfig", "TWIN_OF", "TrackedConfig", "default_estimator"]

FOCAL_PLANES = ("none", "perfect", "vortex")
"""The focal planes of the optics model: standard imaging, the perfect coronagraph, the vector vortex."""

ESTIMATORS = ("gauss-newton", "linearised", "diversity")
"""How a tracked state is fitted each frame. ``"gauss-newton"``: :meth:`OpticsDynamics.infer`, the
exact Jacobian at every iteration; ``"linearised"`` (:class:`~.tracking.LinearisedFit`): the sign
candidates in one batch, the focal field's derivative fixed at the unaberrated pupil and one
curvature per frame; ``"diversity"`` (:class:`~.tracking.DiversityFit`): one linear solve on the
differences of consecutive frames, the DM's known change between them setting the sign (behind the
coronagraphs no sign candidate is needed; on standard imaging the twin is kept)."""

ACQUISITIONS = ("fast-and-furious",)
"""Controllers an episode's start (and a lost lock) can be handed to (``SupervisorConfig.acquisition``)."""

RELOCK_FROM = ("dm", "flat")
"""What the acquisition takes a lost lock back from: the DM the tracker left, or a flattened DM."""

TWIN_OF = ("prior", "state")
"""What the twin check negates: the prior (the last state moved by the DM's change, the first
design) or the last state, then moved by that change."""

DEFAULTS = {
    "none": {"gain": 1.0, "dither": 0.06, "extra_modes": 100, "iterations": 6, "chord": False},
    "perfect": {"gain": 1.0, "dither": 0.08, "extra_modes": 50, "iterations": 6, "chord": False},
    "vortex": {"gain": 1.0, "dither": 0.05, "extra_modes": 50, "iterations": 3, "chord": True},
}
"""Per focal plane: the integrator's gain, the dither, the calibration model's extra Zernike modes
and the Gauss-Newton fit's iterations (``chord``: its first Jacobian kept). Chosen on the first
300-1000 steps of seed 0 of each dynamic env (the figures: ``docs/research_notes.md``, "Tracked
state feedback: the defaults")."""

FORECAST_DEFAULTS = {"perfect": {"dither": 0.05, "extra_modes": 100, "twin_of": "state"}}
"""Where the frozen-flow forecast's defaults depart from ``DEFAULTS``: behind the perfect
coronagraph the aberration beyond the DM moves with the flow like the rest, so 100 extra modes
pay (0.221 against 0.257 % coronagraphic light with 50, 300 steps of seed 0), and these settings
need the twin check of the last state (with the prior's the loop lost its lock after ~800 steps)."""

DIVERSITY = {
    "none": {"passes": 2, "absolute_weight": 1.0, "candidates": True, "prior_weight": 0.003,
             "one_transform": False, "chord": True, "twin_every": 3},
    "perfect": {"passes": 1, "absolute_weight": 0.0, "candidates": False, "prior_weight": 0.003,
                "one_transform": False, "chord": False, "twin_every": 1},
    "vortex": {"passes": 2, "absolute_weight": 1.0, "candidates": False, "prior_weight": 0.03,
               "one_transform": True, "chord": False, "twin_every": 1}}
"""The diversity fit per focal plane: its passes (relinearisations), the weight of the newest
frame's image beside the differences, whether the sign candidates are fitted, the prior weight,
whether a fit makes one focal transform only (the other fields moved from it by the fixed
derivative), whether its later passes keep the first one's curvature (``chord``) and how often
the sign candidates are fitted (``twin_every`` tracked fits). Behind the perfect coronagraph the differences alone (0.150 % light against
Gauss-Newton's 0.208 %, 300 steps of dynamic PC, seed 7); behind the vortex the newest image
beside them, two passes and a prior weight of 0.03 (0.083 %; 0.003 lost the lock over 5000 steps
of seed 100), with one transform per fit (0.0801 % against 0.0793 % with a transform of every
frame at every pass, 1000 steps of seed 7, at 0.5 x the time); on standard imaging the newest
image with two passes and the twin candidate (the differences alone lost the lock), every field
transformed (the second pass's fields moved lost 0.8 point of Strehl at r0 = 20 m, 1000 steps of
seed 7). ``chord``: the first pass's curvature serves the second (standard imaging: 94.57 / 93.19 %
against 94.67 / 92.61 % at r0 = 20 m, 97.15 / 96.74 against 97.08 / 96.57 % at 30 m, 1000 steps of
seeds 7 / 8; behind the vortex the state diverged within 110 frames of seed 7; a curvature kept
over 2 or 8 fits lost the lock at 20 m, 84.8 / 71.5 % on seed 7). ``twin_every``: the sign
candidates on one tracked fit in that many, the state alone on the others (a flipped sign lasts
at most that many frames); with the chord, on seeds 7 / 8: 94.38 / 93.38 % at 20 m, 97.11 / 96.77 %
at 30 m, 99.55 / 99.44 % at 95 m with 3 (every fit: 94.57 / 93.19, 97.15 / 96.74, 99.54 / 99.44 %;
with 2: 94.36 / 91.68, 96.95 / 96.79, 99.55 / 99.44 %)."""

PRIOR_WEIGHT = 0.003
"""The pull of the Gauss-Newton and linearised fits towards the prior, relative to the fit's mean
curvature (the diversity fit's is ``DIVERSITY``'s)."""

LINEARISED_ITERATIONS = 3
"""Iterations of the linearised fit."""

LINEARISED_CURVATURE_EVERY = 8
"""Fits between two rebuilds of the linearised fit's curvature (the newest frame's ``J^T W J``),
kept in between with its Cholesky factor: its heavy damping makes it a metric for steps that the
exact cost accepts or refuses, so a curvature some frames old changes little: on dynamic SI, 300
steps of seed 7, 99.539 % mean Strehl at 8 (99.539 % at 4, 99.537 % rebuilt every frame) at x0.75
the time of `predict`; 5000 steps of the held-out seeds 100 / 101, 99.46 / 99.48 % (rebuilt
every frame: 99.46 / 99.49 %)."""

STATIC_DIVERSITY_DITHER = 0.0
"""The dither of the diversity fit on a static env: the screen does not move, the probes and the
first corrections give the differences their diversity, and a dither left on lights the last
frame (20 episodes of static PC: the shipped latent-state policy 0.199 / 0.093 % at dither 0.08 /
0). On the dynamic envs the dither stays."""

ACQUIRE_STEPS = 20
"""The probe steps with an acquisition: Fast & Furious's steps before the tracking starts (at
r0 = 20 m its frames reach their level within ~5 steps; 20 is a margin, not a tuned value)."""

DEFAULT_TWIN_FRAMES = 4
"""The frames of the twin check where the fit has sign candidates."""

DEFAULT_PROBE_STEPS = 6
"""The known random probes of an episode's start without an acquisition."""


def default_estimator(focal_plane: str, forecast: bool, acquisition: bool) -> str:
    """The tracked fit of a controller (measured on 300 steps of seed 7 of each dynamic env with the
    shipped policies): ``"diversity"`` behind the coronagraphs, and on standard imaging with an
    acquisition's large aberrations (r0 = 20 m: 94.70 % mean Strehl against Gauss-Newton's
    94.15 %, where the linearised fit lost the lock); ``"linearised"`` on standard imaging with
    the forecast (the diversity fit the same Strehl at 1.7 x its time); ``"gauss-newton"`` on
    standard imaging without the forecast, whose priors lag the moving screen (the linearised
    fit there: 97.37 % against 99.21 %)."""
    _check_focal_plane(focal_plane)
    if focal_plane != "none" or acquisition:
        return "diversity"
    return "linearised" if forecast else "gauss-newton"


def _check_focal_plane(focal_plane: str) -> None:
    if focal_plane not in FOCAL_PLANES:
        raise ValueError(f"focal plane must be one of {FOCAL_PLANES}, got {focal_plane!r}")


def _choice(name: str, value: Any, allowed: tuple, optional: bool = False) -> None:
    if (value is None and optional) or value in allowed:
        return
    raise ValueError(f"{name} must be {'None or ' if optional else ''}one of {allowed}, got {value!r}")


@dataclass(frozen=True)
class EstimatorConfig:
    """The tracked state: how it is fitted to the frames, checked for its twin and moved between
    frames. None takes the focal plane's default (:meth:`TrackedConfig.resolve`)."""

    fit: str | None = None
    """The fit, one of ``ESTIMATORS`` (None: :func:`default_estimator`)."""
    frames_per_fit: int = 2
    """Frames per tracked fit (the newest and its past; the diversity fit needs >= 2)."""
    twin_frames: int | None = None
    """Frames whose images choose between the sign candidates (0: no twin check; None: 0 where the diversity fit needs no candidate, ``DIVERSITY``, else 4)."""
    twin_of: str | None = None
    """``"prior"`` or ``"state"`` (``TWIN_OF``; None: ``"state"`` where ``FORECAST_DEFAULTS`` says so, else ``"prior"``)."""
    prior_weight: float | None = None
    """Pull of the fit towards the prior (None: ``PRIOR_WEIGHT``, the diversity fit's ``DIVERSITY``)."""
    iterations: int | None = None
    """Iterations of the fit: Gauss-Newton's (``DEFAULTS``), the linearised fit's (3), the diversity fit's passes (``DIVERSITY``)."""
    chord: bool | None = None
    """Gauss-Newton keeps its first Jacobian for its later iterations (None: ``DEFAULTS``)."""
    forecast: bool | None = None
    """Move the tracked aberration between frames by the frozen-flow forecast (None: on a dynamic env)."""
    wind: tuple[float, float] | None = None
    """The forecast's wind, (x, y) pupil pixels per frame (None: the env's configured wind)."""
    extra_modes: int | None = None
    """Zernike modes of the calibration model beyond the DM's (None: ``DEFAULTS``, ``FORECAST_DEFAULTS``)."""
    dither: float | None = None
    """Known +-dither, alternating frame by frame, on each mode one frame does not show the sign of, in action units (None: ``DEFAULTS``; 0 on a static env under the diversity fit)."""
    refinement: Any = None
    """None, or an :class:`~.refinement.OnlineRefinement`: learn the DM's coupling to the state online (without the forecast only)."""

    def __post_init__(self):
        _choice("fit", self.fit, ESTIMATORS, optional=True)
        _choice("twin_of", self.twin_of, TWIN_OF, optional=True)
        if self.frames_per_fit < 1 or (self.twin_frames is not None and self.twin_frames < 0):
            raise ValueError(f"frames_per_fit must be >= 1 and twin_frames >= 0, got "
                             f"{self.frames_per_fit} and {self.twin_frames}")
        if self.fit == "diversity" and self.frames_per_fit < 2:
            raise ValueError("the diversity fit fits frame differences: frames_per_fit >= 2")
        if self.prior_weight is not None and not self.prior_weight > 0:
            raise ValueError(f"prior_weight must be > 0, got {self.prior_weight}")
        if self.iterations is not None and self.iterations < 1:
            raise ValueError(f"iterations must be >= 1, got {self.iterations}")
        if self.extra_modes is not None and self.extra_modes < 0:
            raise ValueError(f"extra_modes must be >= 0, got {self.extra_modes}")
        if self.dither is not None and not 0 <= self.dither < 1:
            raise ValueError(f"dither must be in [0, 1), got {self.dither}")
        if self.wind is not None:
            try:
                wind = tuple(float(w) for w in self.wind)
            except (TypeError, ValueError):
                wind = ()
            if len(wind) != 2 or not all(abs(w) < float("inf") for w in wind):
                raise ValueError(f"wind must be None or (x, y) pupil pixels per frame, got {self.wind!r}")
            object.__setattr__(self, "wind", wind)
        if self.forecast is False and self.wind is not None:
            raise ValueError("a wind is given with forecast=False")
        if self.refinement is not None and (self.forecast or self.wind is not None):
            raise ValueError("refinement needs the tracking without the forecast (its frames carry "
                             "no forecast drift)")

    def wants_forecast(self, dynamic: bool) -> bool:
        """Whether the forecast is on, on a dynamic or a static env: ``forecast``, or where None
        with a wind given, or on a dynamic env without a refinement."""
        if self.forecast is not None:
            return self.forecast
        return self.wind is not None or (dynamic and self.refinement is None)


@dataclass(frozen=True)
class ControlConfig:
    """The integrator, the control law of a controller without a learned policy."""

    gain: float | None = None
    """Integrator gain on the estimated residual, in (0, 1] (None: ``DEFAULTS``)."""

    def __post_init__(self):
        if self.gain is not None and not 0 < self.gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {self.gain}")


@dataclass(frozen=True)
class SupervisorConfig:
    """What commands while the tracking does not: an episode's start, and a lost lock."""

    probe_steps: int | None = None
    """Steps before the first fit: known random probes, or the acquisition's commands (None: 6, ``ACQUIRE_STEPS`` with an acquisition)."""
    probe_std: float = 0.1
    """Standard deviation of the probes, in action units."""
    probe_seed: int = 0
    """Seed of the probes (the same probes at every episode start)."""
    acquisition: str | None = None
    """None, or ``"fast-and-furious"`` (SI): it commands the start and takes a lost lock back, for large aberrations."""
    relock: float = 2.0
    """With an acquisition: the lock is lost when the median of the last 3 frames' sum(o^2) exceeds this times the reference."""
    relock_from: str = "dm"
    """With an acquisition: ``"dm"`` (F&F from the DM the tracker left) or ``"flat"`` (a flattened DM, the reference capped at ``relock`` x the best)."""
    relock_twin: bool = False
    """With an acquisition: a lost lock first flips the state to its twin, and relocks only if lost again soon after."""

    def __post_init__(self):
        _choice("acquisition", self.acquisition, ACQUISITIONS, optional=True)
        _choice("relock_from", self.relock_from, RELOCK_FROM)
        if self.probe_steps is not None and self.probe_steps < 1:
            raise ValueError(f"probe_steps must be >= 1 (the first fit needs diversity), got {self.probe_steps}")
        if not self.probe_std > 0:
            raise ValueError(f"probe_std must be > 0, got {self.probe_std}")
        if not self.relock > 1:
            raise ValueError(f"relock must be > 1, got {self.relock}")
        if self.relock_twin and self.acquisition is None:
            raise ValueError("relock_twin needs an acquisition (its relock test is the one it answers)")


@dataclass(frozen=True)
class TrackedConfig:
    """A tracked-state controller's configuration: estimator, control law, supervisor."""

    estimator: EstimatorConfig = field(default_factory=EstimatorConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    supervisor: SupervisorConfig = field(default_factory=SupervisorConfig)

    def __post_init__(self):
        for name, cls in (("estimator", EstimatorConfig), ("control", ControlConfig),
                          ("supervisor", SupervisorConfig)):
            if not isinstance(getattr(self, name), cls):
                raise ValueError(f"TrackedConfig.{name} must be a {cls.__name__}, got "
                                 f"{type(getattr(self, name)).__name__}")
        if self.estimator.refinement is not None and self.supervisor.acquisition is not None:
            raise ValueError("refinement and an acquisition do not go together (the acquisition's "
                             "frames carry no tracked state)")

    @classmethod
    def from_options(cls, **options: Any) -> "TrackedConfig":
        """The config of flat options, each a field of one part (``fit=...``, ``gain=...``,
        ``acquisition=...``): the form of the CLI flags and of ``make_agent(spec, env, **options)``."""
        parts: dict[str, dict] = {"estimator": {}, "control": {}, "supervisor": {}}
        for key, value in options.items():
            part = OPTION_PART.get(key)
            if part is None:
                raise ValueError(f"unknown tracked-controller option {key!r}; known: {', '.join(sorted(OPTION_PART))}")
            parts[part][key] = value
        return cls(EstimatorConfig(**parts["estimator"]), ControlConfig(**parts["control"]),
                   SupervisorConfig(**parts["supervisor"]))

    def resolve(self, focal_plane: str, dynamic: bool = True,
                extra_modes: int | None = None) -> "TrackedConfig":
        """This config with every None filled from the focal plane's defaults, on a dynamic or a
        static env (``forecast`` None: on a dynamic one; the wind must then be given or filled from
        the env first). ``extra_modes``: those of a given model (a differing setting is refused)."""
        _check_focal_plane(focal_plane)
        est, sup = self.estimator, self.supervisor
        forecast = est.wants_forecast(dynamic)
        if forecast and est.wind is None:
            raise ValueError("the forecast needs its wind: TrackedController.from_env fills the env's, "
                             "or give wind=(x, y)")
        defaults = {**DEFAULTS[focal_plane], "twin_of": "prior",
                    **(FORECAST_DEFAULTS.get(focal_plane, {}) if forecast else {})}
        fit = est.fit or default_estimator(focal_plane, forecast, sup.acquisition is not None)
        diversity = DIVERSITY[focal_plane]
        if extra_modes is not None and est.extra_modes not in (None, extra_modes):
            raise ValueError(f"extra_modes={est.extra_modes}, but the model has {extra_modes}")
        dither = est.dither
        if dither is None:
            dither = STATIC_DIVERSITY_DITHER if (fit == "diversity" and not dynamic) else defaults["dither"]
        iterations = est.iterations or {"linearised": LINEARISED_ITERATIONS,
                                        "diversity": diversity["passes"]}.get(fit, defaults["iterations"])
        twin_frames = est.twin_frames
        if twin_frames is None:
            twin_frames = 0 if fit == "diversity" and not diversity["candidates"] else DEFAULT_TWIN_FRAMES
        estimator = dataclasses.replace(
            est, fit=fit, forecast=forecast, dither=float(dither), twin_frames=int(twin_frames),
            iterations=int(iterations),
            twin_of=est.twin_of or defaults["twin_of"],
            prior_weight=est.prior_weight or (diversity["prior_weight"] if fit == "diversity" else PRIOR_WEIGHT),
            chord=defaults["chord"] if est.chord is None else est.chord,
            extra_modes=extra_modes if extra_modes is not None else (
                defaults["extra_modes"] if est.extra_modes is None else est.extra_modes))
        control = ControlConfig(gain=defaults["gain"] if self.control.gain is None else self.control.gain)
        probes = sup.probe_steps or (ACQUIRE_STEPS if sup.acquisition else DEFAULT_PROBE_STEPS)
        supervisor = dataclasses.replace(sup, probe_steps=int(probes))
        return TrackedConfig(estimator, control, supervisor)

    def to_dict(self) -> dict[str, dict]:
        """Plain data (a checkpoint's): the refinement's settings as a dict."""
        return {"estimator": dataclasses.asdict(self.estimator), "control": dataclasses.asdict(self.control),
                "supervisor": dataclasses.asdict(self.supervisor)}

    @classmethod
    def from_dict(cls, data: dict) -> "TrackedConfig":
        """The inverse of :meth:`to_dict` (unknown keys refused)."""
        if not isinstance(data, dict) or set(data) != {"estimator", "control", "supervisor"}:
            raise ValueError(f"a tracked config has the parts estimator, control and supervisor, got "
                             f"{sorted(data) if isinstance(data, dict) else type(data).__name__}")
        est = dict(data["estimator"])
        if est.get("refinement") is not None:
            from .refinement import OnlineRefinement

            est["refinement"] = OnlineRefinement(**est["refinement"])
        if est.get("wind") is not None:
            est["wind"] = tuple(est["wind"])
        try:
            return cls(EstimatorConfig(**est), ControlConfig(**data["control"]),
                       SupervisorConfig(**data["supervisor"]))
        except TypeError as exc:  # a field this version does not know
            raise ValueError(f"a tracked config of another version: {exc}") from None


OPTION_PART = {f.name: part for part, cls in (("estimator", EstimatorConfig), ("control", ControlConfig),
                                                ("supervisor", SupervisorConfig))
               for f in dataclasses.fields(cls)}
"""Option name -> the part (``TrackedConfig`` field) it configures; every name is unique."""
