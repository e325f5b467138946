"""Beyond the paper: state feedback on the optics model's tracked state, no policy network.

PO4NCPA learns a policy (images -> command) by back-propagating the imagined reward through its
dynamics model. This controller keeps the model and drops the policy: it tracks the model's
latent state frame by frame, as ``track_episode`` does in training (a fit of the last
``frames_per_fit`` frames pulled towards the previous state moved by the known DM change), and
commands ``-gain`` times its DM-mode part, an integrator on the estimated residual. It measures
what the learned policy leaves on the table with the same model and frames
(``docs/reproduction.md``, section 3).

Three things a tracked state needs in closed loop, found by measurement:

- **A start with diversity.** From a flat DM one frame cannot tell the even modes' sign; the
  first ``probe_steps`` commands are small known random probes (``probe_std``, seeded), and the
  first state is fitted to all those frames (with the model's twin restart).
- **A twin check every frame.** An integrator on the tracked state locks onto the twin (the even
  modes' sign flipped) within ~40 steps: its commands then push the wrong way and the prior keeps
  the wrong sign (measured: 99.3-99.4 % Strehl for 40 steps, then a divergence to ~80 %).
  With ``twin_frames > 0`` a second fit is started from the twin of the prior, and the one whose
  images fit the last ``twin_frames`` frames better is kept. Behind the perfect coronagraph,
  where at small phase the image is second order in every mode, the fits from the negated prior
  and its twin compete too.
- **Known diversity.** Near convergence the commands are small, and so is what two frames say of
  the even modes' sign (their image is second order in them): the twin picks go wrong now and
  then. An alternating ``+-dither`` on the even modes keeps the diversity up (1000 steps of
  dynamic SI, seed 0: 98.69 % without it at gain 0.5, 98.99 % with 0.1, 99.11 % with 0.1 at
  gain 0.7).

The defaults depend on the focal plane (``DEFAULTS``), chosen on seed 0 of each dynamic env (its
first 1000 steps on SI, 300 on PC; ``benchmarks/research/feedback_tuning.py``). On SI an error budget
against the true residual set them: with the calibration's model at 50 extra modes, gain 0.7 and
dither 0.1 (99.13 % Strehl), the estimate's error costs about 0.3 point (phase variance 0.0014 rad^2 on the
even modes, 0.0007 on the odd ones; slowly varying, lag-1 correlation 0.8: a bias of the model
rather than noise), the dither 0.10 point and the gain's lag about 0.07 (the true state in place of the
estimate: 99.42 %, 99.52 % without dither, 99.58 % at gain 1, i.e. fitting + delay). 100 extra
modes take the odd modes' error from 0.0007 to 0.0003 (99.19 %); a smaller error then allows gain
1.0 and a dither of 0.06 (99.30 %; over 5000 steps 99.28 % on seeds 0 and 1, fitting + delay
99.53 %). ``from_calibration`` builds its model with 100 extra modes on SI; a checkpoint's model
keeps the extra modes it was trained with (the shipped dynamic-SI one: 50, 99.16 % over the same
1000 steps, 99.02 / 99.09 % over 5000).

Beyond that, ``forecast_wind`` moves the tracked aberration between frames by the frozen-flow
forecast of :mod:`.frozen_flow`: the fit's older frames and its prior sit where the screen was,
not where it is, and the command corrects the next frame's forecast. Holding the aberration from
frame to frame was the estimate's bias above: with the forecast at the env's wind the even and
odd errors fall to 0.0002 / 0.0001 rad^2 (300 steps of dynamic SI, seed 0) and the mean Strehl
over 5000 steps rises from 99.28 to 99.45 / 99.47 % (seeds 0 / 1; fitting + delay 99.53 %), the
median to fitting + delay's (``docs/reproduction.md``, section 3).

For large aberrations (the r0 sweep's 30 and 20 m, tip/tilt kept) ``acquisition`` hands the
start to Fast & Furious: there the first fit from a flat DM misses the state and the tracking
never locks, while F&F closes the loop from open loop within a few frames. A free first fit on
F&F's frames still lands on the twin (their diversity is weak once F&F has converged; at 20 m,
seed 0, its error is 901 nm against a 408 nm residual), so the tracking starts from a zero state
instead; and as the tracked loop at those r0 loses its lock now and then (the frame's
``sum(o^2)`` doubles within ~10 frames), F&F takes the loop back for ``probe_steps`` steps when
it does (``relock``). Measured on 600 steps of seed 0 (fitting + delay over its 5000: 96.78 /
94.14 %; open loop 78.1 / 64.9 %): 96.6 % at 30 m, 91.4 % at 20 m with one relock (the tracked
blocks 93-95 %); without the relock the same start collapsed within 300 steps (71.6 % at 30 m,
a fall from 94 to 13 % at 20 m), and a free first fit after 40 F&F steps failed at 20 m at once.

A lost lock is a flip of the even modes' sign (20 m, seed 0, against the true residual): over
the ~5 frames before a relock the estimate's even part has a cosine of -0.5 to -0.96 with the
truth's, at radial orders 2-4 as at 6-8, while the odd part does not flip; each command then
doubles the even residual (x1.6-2 per frame). The first design's twin check cannot see it: its
second candidate is the twin of the prior, and at gain 1 the prior's DM modes are the last state
plus the command that corrected it, about zero, and so is their twin. ``twin_of="state"`` takes
the twin of the last state and moves it by the DM's known change (the change has no sign
ambiguity, only the estimate has), which undoes a flip at the next frame: at 20 m, 1000 steps of
seed 0 (flat relock at 1.4), 94.21 % and no relock against 91.31 % and 8; on dynamic SI (1000
steps, seed 0, forecast, over steps 20..) 99.495 % against 99.467 %, the even modes' error
halved (0.00045 against 0.00087 rad^2). The default stays "prior", the design the shipped
policies were trained and measured with. A modal gain of 0.5 on the even modes of radial order
>= 6 (``high_even_gain``) slows the runaway under the first design's check (93.36 % and 2
relocks over those 1000 steps at 20 m; 91.73 % and 29 relocks against 57 over 5000) but costs
with ``twin_of="state"`` (92.76 %, 6 relocks).

A lost lock under ``twin_of="state"`` is still most often a flip the check missed, and the flat
relock that answers it costs 20 F&F frames from open loop. ``relock_twin`` (beyond the first
design) first flips the state back to its twin, the DM kept, and relocks only if the frames are
lost again within ``TWIN_RELOCK_WINDOW`` frames. On the shipped 20 m policy (5000 steps, seed 0):
93.22 % with 11 twin relocks and 4 flat ones, against 92.58 % with 14 flat relocks; seed 1:
93.53 against 93.34 % (fitting + delay 94.14 / 94.11 %). A variant
that, once a flip had brought the frames back, raised the reference to their level (a worse
stretch of screen rather than a lost lock) gave 92.64 % with 15 and 7: not kept.

At 15 m and below F&F, taken over from the DM a lost lock leaves, does not recover, and its poor
level then becomes the reference; ``relock_from="flat"`` flattens the DM first and caps the
reference at ``relock`` times the best acquisition's (the best alone is too low in a worse
stretch of screen: 103 relocks in 5000 steps at 20 m). Measured on 1000 steps of seed 0 (mean
Strehl; ``docs/reproduction.md`` section 6), "dm" at 2 / "flat" at 1.4: 96.34 / 96.10 % at 30 m,
89.59 / 91.31 % at 20 m, 21.17 / 83.79 % at 15 m, 8.05 / 38.74 % at 10 m (F&F alone 41.38 %).
The class default stays "dm" at 2, the design the shipped 30 and 95 m policies were trained
with.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any, Mapping

import numpy as np
import torch

from .config import ACQUISITIONS, DITHER_PATTERNS, RELOCK_FROM, TWIN_OF
from .frozen_flow import FrozenFlowForecast, env_wind
from .optics_model import OpticsDynamics
from .refinement import OnlineRefinement, OnlineRefiner
from .tracking import DiversityFit, LinearisedFit

ESTIMATORS = ("gauss-newton", "linearised", "diversity")
"""How a tracked state is fitted each frame. ``"gauss-newton"``: :meth:`OpticsDynamics.infer`,
the exact Jacobian at every iteration; ``"linearised"`` (:class:`~.tracking.LinearisedFit`): the
candidates in one batch, with the focal field's derivative fixed at the unaberrated pupil and one
curvature per frame. Either way every sign candidate is fitted and the one whose images fit the
last frames best is kept. ``"diversity"`` (:class:`~.tracking.DiversityFit`, beyond the paper):
one linear solve on the differences of consecutive frames (``DIVERSITY`` per focal plane); behind
the coronagraphs with no sign candidates, the DM's known change between the frames setting the
sign (on standard imaging the twin candidate is kept); the first fit after the probes is the same
solve from a zero prior. :func:`default_estimator` says where each
is used."""

DIVERSITY = {
    "none": {"passes": 2, "absolute_weight": 1.0, "candidates": True, "prior_weight": 0.003},
    "perfect": {"passes": 1, "absolute_weight": 0.0, "candidates": False, "prior_weight": 0.003},
    "vortex": {"passes": 2, "absolute_weight": 1.0, "candidates": False, "prior_weight": 0.03}}
""":class:`~.tracking.DiversityFit`'s settings per focal plane. Behind the perfect coronagraph the
differences alone (300 steps of dynamic PC, seed 7, the shipped forecast policy, mean / median
coronagraphic light over steps 20..; Gauss-Newton 0.208 / 0.179 %): 0.150 / 0.147 % with one
pass, the same with two; the newest frame's image beside them (weight 1, two passes) lost the
lock (21 %), and a Gauss-Newton refinement of the absolute images after the solve raised the
light (1 / 2 / 3 iterations: 1.27 / 0.22 / 0.28 %). Behind the vector vortex (photon noise; the
shipped forecast policy, same steps, light): the differences alone lost the lock (8.6 %; 8.3 %
on four frames), a prior weight of 0.03 / 0.3 held it (0.224 / 0.140 %), and the newest image
beside them with two passes gave 0.083 % (one pass: 8.2 %, three: 0.089 %); over 5000 steps of
the held-out seed 100 that last design lost the lock at the prior weight 0.003 (8.1 %; fitting +
delay 0.109 %) and held it at 0.03 / 0.3 (0.081 / 0.103 %), hence 0.03 there. On standard imaging
the differences alone lost the lock (78 % Strehl) and the newest image with two passes matched
the linearised fit (99.53 against 99.54 %, the shipped forecast policy) at 1.7 x its time."""

PRIOR_WEIGHT = 0.003
"""The tracked fits' pull towards the prior, relative to the fit's mean curvature, except the
diversity fit's (``DIVERSITY``)."""

STATIC_DIVERSITY_DITHER = 0.0
"""The dither of the diversity fit on a static env (:func:`with_env`): the screen does not move, the
probes and the first corrections give the differences their diversity, and a dither left on
lights the last frame. 20 episodes of static PC (seeds 7-26, the last frame's light): the
shipped latent-state policy 0.199 / 0.121 / 0.100 / 0.093 % at dither 0.08 (``DEFAULTS``) / 0.04
/ 0.02 / 0, the integrator on the env's calibration 0.203 / 0.104 % at 0.08 / 0 (fitting 0.108 %
and EFC 0.098 % over 500 held-out episodes). On the dynamic envs the dither stays: dynamic PC
0.159 / 0.216 / 2.6 % at 0.05 / 0.02 / 0, VVC 0.084 / 3.9 / 1.9 % at 0.05 / 0.02 / 0 (300 steps
of seed 7)."""


def default_estimator(coronagraph: str, forecast: bool, acquisition: bool) -> str:
    """The tracked fit of a controller (measured on 300 steps of seed 7 of each dynamic env, the
    shipped policies; ``DIVERSITY`` and ``docs/research_notes.md`` have the figures):

    - ``"diversity"`` (:class:`~.tracking.DiversityFit`) behind the coronagraphs, and on
      standard imaging with an acquisition's large aberrations (r0 = 20 m, tip/tilt kept, the
      twin candidates kept: 94.70 % mean Strehl against Gauss-Newton's 94.15 %, where the
      linearised fit lost the lock, 82.7 %);
    - ``"linearised"`` (:class:`~.tracking.LinearisedFit`) on standard imaging with the
      frozen-flow forecast and no acquisition (the diversity fit the same Strehl at 1.7 x its
      time);
    - ``"gauss-newton"`` on standard imaging without the forecast, whose priors lag the moving
      screen (the linearised fit there: a latent-state policy trained without it, 5000 steps of
      seed 100, 97.37 % against 99.21 %)."""
    if coronagraph not in DEFAULTS:
        raise ValueError(f"coronagraph must be one of {sorted(DEFAULTS)}, got {coronagraph!r}")
    if coronagraph != "none" or acquisition:
        return "diversity"
    return "linearised" if forecast else "gauss-newton"


LINEARISED_ITERATIONS = 3
"""Iterations of a linearised tracked fit (``DEFAULTS``' ``iterations`` are Gauss-Newton's)."""

STAGES = ("fit", "twin check", "forecast", "command")
"""The stages of :attr:`TrackedStateFeedback.stage_seconds`: the tracked fit, the comparison of
the sign candidates, the frozen-flow forecast, the control law (integrator or policy)."""

ACQUIRE_STEPS = 20
"""``probe_steps`` of the factories with an acquisition: F&F's steps before the tracking starts.
At r0 = 20 m (seed 0, tip/tilt kept) F&F's frames reach their level within ~5 steps; 20 is a
margin, not a tuned value."""

TWIN_RELOCK_WINDOW = 20
"""``relock_twin``: a lost lock within this many frames of a twin relock is not a flip the twin
undoes; the acquisition (``relock_from``) takes it."""

TWIN_RELOCK_GRACE = 3
"""``relock_twin``: frames after a twin relock before the lock test runs again (its median of
three frames still holds the frames of the flip)."""

HIGH_EVEN_ORDER = 6
"""The lowest Zernike radial order of the modes ``high_even_gain`` scales: in the lost locks at
r0 = 20 m the error of the even modes of radial orders 6 and 8 grew largest (seed 0, against the
true residual)."""

__all__ = ["ACQUIRE_STEPS", "ACQUISITIONS", "DEFAULTS", "DIVERSITY", "ESTIMATORS",
           "FORECAST_DEFAULTS", "PRIOR_WEIGHT", "STATIC_DIVERSITY_DITHER",
           "HIGH_EVEN_ORDER", "STAGES", "TrackedStateFeedback", "acquired_from_calibration",
           "calibration_model", "default_estimator", "focal_plane", "forecast_from_calibration",
           "from_calibration", "refined_from_calibration", "with_env"]

DEFAULTS = {
    "none": {"gain": 1.0, "dither": 0.06, "extra_modes": 100, "iterations": 6, "chord": False},
    "perfect": {"gain": 1.0, "dither": 0.08, "extra_modes": 50, "iterations": 6, "chord": False},
    "vortex": {"gain": 1.0, "dither": 0.05, "extra_modes": 50, "iterations": 3, "chord": True},
}
"""Defaults per coronagraph of the model (``"none"``: standard imaging): the controller's gain
and dither, the extra modes of :func:`from_calibration`'s model and the Gauss-Newton iterations
of a tracked fit (``chord``: the first Jacobian kept; :func:`default_estimator` says where the
linearised fit replaces Gauss-Newton). Behind the perfect
coronagraph (300 steps of dynamic PC, seed 0, mean light over steps 20..): gain 0.7 / 0.9 / 1.0
at dither 0.1 gave 0.630 / 0.561 / 0.554 %, dither 0.05 / 0.07 / 0.08 at gain 1.0 (0.9 for
0.05) 0.667 / 0.551 / 0.522 %; 100 extra modes the same light as 50 (0.523 against 0.551 % at
dither 0.07, 0.631 against 0.630 % at gain 0.7) at 1.6-2 x the time (without the forecast; with
it 100 pay, ``FORECAST_DEFAULTS``). The true state in place of
the estimate gives 0.175 % without dither (fitting + delay) and 0.253 % with 0.07: there the
estimate's error, not the dither, is the larger cost. Behind the vector vortex (the METIS case,
photon noise on; 300 steps of dynamic VVC, seed 0, with the frozen-flow forecast, 20 extra
modes): the four sign candidates of the perfect coronagraph are needed (one alone: 4.3-6.4 %,
open loop 0.91 %), dither 0.04 / 0.08 gave 0.125 / 0.106 % (fitting + delay over those steps
0.094 %); over 600 steps, the raw contrast gain at 1.5 / over 1.6-3 lambda/D that the METIS case
is judged by: the first latent-state policy (20 extra modes) at dither 0.05 / 0.08 / 0.11 x29.6 /
x18.9 / x14.9 and x15.0 / x14.0 / x11.7 (fitting + delay x22.8 / x16.4); this controller at
dither 0.08 with 50 extra modes x27.0 / x18.1, at 0.05 with 20 / 50 x22.8 / x32.1 and x14.1 /
x17.3 (1.13 x the time), at 0.03 with 50 x23.7 / x12.6: hence 50 at 0.05 (the policy retrained
there: x40.5 / x45.2 over 5000 steps of seeds 0 / 1). A full Jacobian
per iteration costs 18 x the SI one there, so the fits keep their first (chord) for 3
iterations: 0.22 s per step instead of 0.87 s for 6 full ones (0.099 % against 0.102 % over 60
steps)."""

FORECAST_DEFAULTS = {"perfect": {"dither": 0.05, "extra_modes": 100, "twin_of": "state"}}
"""Where :func:`forecast_from_calibration` (the frozen-flow forecast) departs from ``DEFAULTS``.
Behind the perfect coronagraph the estimate's error sat in the highest DM modes (radial orders
8-10: an error as large as the residual itself with 50 extra modes) and in the extra modes (an
error larger than the truth): the extra modes alias onto the DM's highest ones. Without a forecast 100
extra modes changed nothing (0.523 against 0.551 %); with it, the aberration beyond the DM moves with
the flow like the rest, and (300 steps of dynamic PC, seed 0, twin of the state, mean light
over steps 20..; fitting + delay 0.210 %) 0 / 20 / 50 / 100 / 150 extra modes at dither 0.08
gave 0.339 / 0.286 / 0.257 / 0.221 / 0.225 %, and with 100 a dither of 0.08 / 0.065 / 0.05
0.221 / 0.212 / 0.196 %; over 1000 steps 0.222 % at 0.05 (fitting + delay 0.218 %; with 50
extra modes at 0.08 0.257 %), the error 0.00044 / 0.00050 rad^2 even / odd. The true state at
dither 0 / 0.05 leaves 0.108 / 0.148 % (1000 steps). All with the twin check of the last state,
which these settings need: with the first design's (``twin_of="prior"``) the loop lost its lock
after ~800 steps and stayed at ~20 % (5000 steps of seed 0: 17.1 %). Over 5000 steps of seeds 0 / 1
(fitting + delay 0.217 / 0.221 %): this controller 0.264 / 0.270 %, the latent-state policy
trained with these settings 0.236 / 0.231 % (``docs/reproduction.md``, section 4)."""


class TrackedStateFeedback:
    """Integrator on the optics model's tracked state (SB3 ``predict`` protocol; one SI, PC or
    VVC env).

    Args:
        model: the (modal) optics model; :meth:`load` takes a PO4NCPA checkpoint's.
        gain: integrator gain on the estimated residual (None: ``DEFAULTS`` of the model's
            coronagraph).
        prior_weight: weight of the pull towards the previous state (``track_episode``'s; None:
            ``PRIOR_WEIGHT``, the diversity fit's ``DIVERSITY``).
        frames_per_fit: frames per tracked fit (the newest and its past).
        twin_frames: frames of the twin check (0: none).
        iterations: iterations per tracked fit (None: ``DEFAULTS``; the linearised fit's
            ``LINEARISED_ITERATIONS``; the diversity fit's passes, ``DIVERSITY``).
        estimator: how the tracked fit is solved, one of ``ESTIMATORS`` (None:
            :func:`default_estimator`).
        probe_steps: known random probes at an episode's start, before the first fit.
        probe_std: their standard deviation, in action units.
        dither: a known diversity added to every later command, in action units: +-dither on
            each mode whose sign one frame does not show (SI: the even modes, those the twin
            negates; behind the perfect coronagraph: every mode), alternating frame by frame
            (None: ``DEFAULTS``).
        seed: seed of the probes (the same probes at every episode start).
        forecast_wind: beyond the paper: None, or the wind (x, y, pupil pixels per frame) of a
            frozen-flow forecast of the aberration (:class:`~.frozen_flow.FrozenFlowForecast`;
            :func:`~.frozen_flow.env_wind` reads an env's): the tracked fit and its prior then
            move the aberration between frames, and the command corrects the forecast of the
            next frame instead of the last frame's estimate. None holds the aberration from
            frame to frame (the design without a forecast).
        chord: keep each tracked fit's first Jacobian for its later iterations
            (``OpticsDynamics.infer(chord=True)``; None: ``DEFAULTS``, on only behind the vortex,
            where a Jacobian is dear).
        acquisition: beyond the paper: None, or ``"fast-and-furious"``, a classical controller
            (:class:`~baselines.fast_and_furious.FastAndFurious`, SI only, on ``calibration``)
            that commands the first ``probe_steps`` steps in place of the random probes, for
            large aberrations: there the first fit from a flat DM misses the state (r0 <= 30 m
            with tip/tilt kept, ``docs/reproduction.md`` section 6), while F&F closes the loop
            from open loop. The tracking then starts from a zero state (the residual F&F leaves
            is small) instead of a free fit, and F&F takes the loop back for ``probe_steps``
            steps whenever it loses lock (see ``relock``).
        calibration: the :class:`~ncpa_gym.calibration.BenchCalibration` of the env, for the
            acquisition (``BenchCalibration.from_env(env)``).
        relock: with an acquisition, the lock counts as lost when the median of the last 3
            frames' ``sum(o^2)`` (minus the env's reward) exceeds ``relock`` times the
            reference: its median over the acquisition's last 10 frames.
        relock_from: what F&F takes the loop back from: ``"dm"`` (the first design), the DM the
            tracker left, the reference being the last acquisition's; ``"flat"``, a flattened
            DM (one step commands it flat, then F&F acquires as from open loop), the reference
            being the last acquisition's but at most ``relock`` times the best one's so far: a
            poor acquisition cannot raise it out of reach, a good one cannot set it too low.
        high_even_gain: beyond the paper: a modal gain in [0, 1] on the command of the even
            modes of radial order >= ``HIGH_EVEN_ORDER`` (the others keep 1), applied to what
            :meth:`_command` returns, the integrator's or a policy's. A lower gain slows a lost
            lock's runaway on those modes, at the cost of their correction's lag.
            Needs the model's ``first_noll`` (:meth:`OpticsDynamics.radial_orders`) unless 1.
        twin_of: what the twin check's second fit starts from: ``"prior"`` (the first design),
            the twin of the prior, i.e. of the last state moved by the DM's known change; or
            beyond it, ``"state"``, the twin of the last state, then moved by that change. The
            DM's change is known, sign included: only the estimate can be the twin. At gain 1
            the prior's DM modes are the last state plus minus itself, about zero, and so is
            their twin: the first design's check then compares two fits from the same start.
        dither_pattern: ``"alternating"`` (the first design), every dithered mode at ``-dither``
            then ``+dither`` frame by frame: the diversity always lies along one direction of
            the modes; or beyond it, ``"random"``, a seeded random sign per mode and frame, so
            that it turns from frame to frame at the same cost (the same ``dither**2`` per mode;
            on dynamic PC not better: ``docs/reproduction.md``, "What to try next", item 5).
        relock_twin: beyond the first design, with an acquisition: a lost lock first replaces
            the tracked state by its twin (the flip that loses a lock, undone; the DM stays) and
            tracks on without the twin check for that frame; the lock test waits
            ``TWIN_RELOCK_GRACE`` frames, and a loss within ``TWIN_RELOCK_WINDOW`` frames goes
            to the acquisition (``relock_from``). ``twin_relocks`` counts them per episode.
        refinement: beyond the paper: None (the DM moves the state as the model's command maps
            say), or an :class:`~.refinement.OnlineRefinement`: the controller keeps its recent
            frames with their tracked states and every ``refinement.every`` tracked frames
            takes a few Adam steps on the DM's registration (its coupling to the state) on their
            observation error, then tracks and commands with the learnt coupling (which, with
            the kept frames, outlives an episode: :attr:`refiner`). Not with the forecast, nor
            with a subclass's control law (a policy's).
    """

    name = "po4ncpa-feedback"

    def __init__(self, model: OpticsDynamics, gain: float | None = None,
                 prior_weight: float | None = None, frames_per_fit: int = 2, twin_frames: int = 4,
                 iterations: int | None = None, probe_steps: int = 6, probe_std: float = 0.1,
                 dither: float | None = None, seed: int = 0,
                 forecast_wind: tuple[float, float] | None = None, chord: bool | None = None,
                 acquisition: str | None = None, calibration: Any = None, relock: float = 2.0,
                 relock_from: str = "dm", high_even_gain: float = 1.0, twin_of: str = "prior",
                 dither_pattern: str = "alternating", relock_twin: bool = False,
                 estimator: str | None = None, refinement: OnlineRefinement | None = None):
        if not isinstance(model, OpticsDynamics) or model.zonal_iterations:
            raise ValueError("TrackedStateFeedback needs the modal optics model "
                             "(dynamics_model='optics', no zonal stage)")
        defaults = DEFAULTS[model.coronagraph]
        gain = defaults["gain"] if gain is None else gain
        dither = defaults["dither"] if dither is None else dither
        if estimator is None:
            estimator = default_estimator(model.coronagraph, forecast_wind is not None,
                                          acquisition is not None)
        if iterations is None:
            iterations = {"linearised": LINEARISED_ITERATIONS,
                          "diversity": DIVERSITY[model.coronagraph]["passes"]}.get(
                              estimator, defaults["iterations"])
        chord = defaults["chord"] if chord is None else chord
        if prior_weight is None:
            prior_weight = (DIVERSITY[model.coronagraph]["prior_weight"] if estimator == "diversity"
                            else PRIOR_WEIGHT)
        if not 0 < gain <= 1:
            raise ValueError(f"gain must be in (0, 1], got {gain}")
        if not prior_weight > 0:
            raise ValueError(f"prior_weight must be > 0, got {prior_weight}")
        if frames_per_fit < 1 or iterations < 1 or twin_frames < 0:
            raise ValueError("frames_per_fit and iterations must be >= 1, twin_frames >= 0")
        if probe_steps < 1 or not probe_std > 0:
            raise ValueError("probe_steps must be >= 1 and probe_std > 0 (the first fit needs "
                             "diversity)")
        if not 0 <= dither < 1:
            raise ValueError(f"dither must be in [0, 1), got {dither}")
        if not 0 <= high_even_gain <= 1:
            raise ValueError(f"high_even_gain must be in [0, 1], got {high_even_gain}")
        if twin_of not in TWIN_OF:
            raise ValueError(f"twin_of must be one of {TWIN_OF}, got {twin_of!r}")
        self.twin_of = twin_of
        if estimator not in ESTIMATORS:
            raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
        self.estimator = estimator
        if estimator == "diversity" and frames_per_fit < 2:
            raise ValueError("the diversity estimator fits frame differences: frames_per_fit >= 2")
        if dither_pattern not in DITHER_PATTERNS:
            raise ValueError(f"dither_pattern must be one of {DITHER_PATTERNS}, got {dither_pattern!r}")
        self.dither_pattern = dither_pattern
        if forecast_wind is not None:
            try:
                wind = np.asarray(forecast_wind, dtype=np.float64)
            except (TypeError, ValueError):
                wind = np.array([np.nan])
            if wind.shape != (2,) or not np.isfinite(wind).all():
                raise ValueError(f"forecast_wind must be None or (x, y) pixels per frame, got "
                                 f"{forecast_wind!r}")
            forecast_wind = (float(wind[0]), float(wind[1]))
        if relock_twin and acquisition is None:
            raise ValueError("relock_twin needs an acquisition (its relock test is the one it answers)")
        self._acquirer = None
        if acquisition is not None:
            if acquisition not in ACQUISITIONS:
                raise ValueError(f"acquisition must be None or one of {ACQUISITIONS}, got {acquisition!r}")
            if calibration is None:
                raise ValueError("an acquisition needs the env's calibration "
                                 "(calibration=BenchCalibration.from_env(env))")
            if not relock > 1:
                raise ValueError(f"relock must be > 1, got {relock}")
            if relock_from not in RELOCK_FROM:
                raise ValueError(f"relock_from must be one of {RELOCK_FROM}, got {relock_from!r}")
            from baselines.fast_and_furious import FastAndFurious

            self._acquirer = FastAndFurious(calibration)
            if self._acquirer.calibration.num_modes != model.n_commands:
                raise ValueError(f"the calibration has {self._acquirer.calibration.num_modes} DM "
                                 f"modes, the model {model.n_commands}")
        self.acquisition, self.calibration, self.relock = acquisition, calibration, float(relock)
        self.relock_from, self.relock_twin = relock_from, bool(relock_twin)
        self.model = model.eval()
        self.gain, self.prior_weight = float(gain), float(prior_weight)
        self.frames_per_fit, self.twin_frames = int(frames_per_fit), int(twin_frames)
        self.iterations, self.probe_steps, self.probe_std = int(iterations), int(probe_steps), float(probe_std)
        self.dither, self.seed = float(dither), int(seed)
        self.chord = bool(chord)
        self.action_dim = model.n_commands
        self._twin = model.twin_matrix()
        # the sign candidates of the tracked fit, and the modes the dither moves: on SI the
        # twin -phi(-x) (even modes negated); behind the perfect coronagraph every mode is second
        # order at small phase, so -phi and its twin too, and the dither moves every mode
        eye = torch.eye(model.n_modal)
        if model.coronagraph in ("perfect", "vortex"):
            self._starts = [eye, self._twin, -eye, -self._twin]
            self._dithered = torch.ones(self.action_dim)
        else:
            self._starts = [eye, self._twin]
            self._dithered = (torch.diagonal(self._twin)[: self.action_dim] < 0).float()
        self.high_even_gain = float(high_even_gain)
        self._modal_gain = torch.ones(self.action_dim)
        if self.high_even_gain != 1.0:
            even = torch.diagonal(self._twin)[: self.action_dim] < 0
            high = model.radial_orders()[: self.action_dim] >= HIGH_EVEN_ORDER
            self._modal_gain[even & high] = self.high_even_gain
        self._keep = max(self.frames_per_fit, self.twin_frames, self.probe_steps + 1)
        self.forecast_wind = forecast_wind
        self._transition = (None if forecast_wind is None
                            else FrozenFlowForecast.for_model(model).transition(forecast_wind))
        self._fit = None
        if estimator == "linearised":
            self._fit = LinearisedFit(model, self.iterations)
        elif estimator == "diversity":
            self._fit = DiversityFit(model, self.iterations,
                                     DIVERSITY[model.coronagraph]["absolute_weight"])
        if refinement is not None and (forecast_wind is not None
                                       or type(self)._command is not TrackedStateFeedback._command):
            raise ValueError("refinement needs the integrator without the forecast (its frames "
                             "carry no forecast drift; a policy's command ignores the coupling)")
        self.refiner = None if refinement is None else OnlineRefiner(model, refinement)
        self.stage_seconds = dict.fromkeys(STAGES, 0.0)
        if self.refiner is not None:
            self.stage_seconds["refinement"] = 0.0
        self._started = False
        self._state: torch.Tensor | None = None
        self.reset()

    @classmethod
    def load(cls, path: str | Path, env: Any = None, **kwargs: Any) -> "TrackedStateFeedback":
        """The controller on the optics model of a PO4NCPA checkpoint (``env`` is not needed)."""
        from .agent import PO4NCPA

        agent = PO4NCPA.load(path, verbose=0)
        # a PO4NCPA checkpoint's model has refined maps, whose twin is no sign map: there the
        # linearised fit lost (60 steps of dynamic SI, po4ncpa_dynamic_si.pt: median Strehl
        # 98.3 % against more than 99 % with Gauss-Newton)
        kwargs = with_env({"estimator": "gauss-newton", **kwargs}, env)
        out = cls(agent.dynamics, **kwargs)
        out.env_id, out.image_shape = agent.env_id, getattr(agent, "image_shape", None)
        return out

    def reset(self) -> None:
        """Forget the episode: flat DM, no frames, no state; the probes start again."""
        self._frames: list[torch.Tensor] = []
        self._positions: list[torch.Tensor] = []
        self._position = torch.zeros(self.action_dim)
        self._state = None
        self._probes = torch.Generator().manual_seed(self.seed)
        self._step = 0
        self._acquire_until = self.probe_steps  # the first fit (tracking) starts at this step
        self._quality: list[float] = []  # sum(o^2) of the last frames, for the relock test
        self._reference = np.inf
        self._best_reference = np.inf  # relock_from="flat": the best acquisition's so far
        self._flatten = False  # relock_from="flat": the command being chosen flattens the DM
        self._twin_relock_step = -np.inf  # relock_twin: the last one's step
        self._hold_sign = False  # relock_twin: the next fit keeps the flipped state's sign
        self.twin_relocks = 0
        if self._acquirer is not None:
            self._acquirer.reset()

    @property
    def state(self) -> torch.Tensor | None:
        """The tracked latent state of the newest frame (None during the probes)."""
        return self._state

    @torch.no_grad()
    def predict(self, observation: Mapping[str, Any], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[np.ndarray, Any]:
        """The next command from an observation of one env; a reset's observation (no previous
        action, ``o_{t-1} = o_t``) or ``episode_start`` starts a new episode, probes first. The
        state is fitted relative to the DM's own positions, so only the clip's bookkeeping
        assumes the DM flat there (an episode that continues with the DM where it was is probed
        again, as a new one)."""
        images = np.asarray(observation["images"], dtype=np.float32)
        prev = np.asarray(observation["prev_action"])
        if images.ndim != 3 or prev.shape != (self.action_dim,):
            raise ValueError(f"{self.name} controls one env: images (2, m, m) and prev_action "
                             f"({self.action_dim},) expected, got {images.shape} and {prev.shape}")
        fresh = not np.any(prev) and np.array_equal(images[0], images[1])
        if not self._started or fresh or (episode_start is not None and np.any(episode_start)):
            self.reset()
            self._started = True
        if self._acquirer is not None:
            self._check_lock(images[0], prev)
        self._frames = (self._frames + [torch.from_numpy(images[0])])[-self._keep:]
        self._positions = (self._positions + [self._position.clone()])[-self._keep:]
        tracked = self._update_state()
        if self._flatten:
            action = -self._position
            self._flatten = False
            k = self.action_dim
            self._acquirer.take_over(np.zeros(k), np.zeros(k))  # F&F from a flat DM next
        elif self._state is None and self._acquirer is not None:
            action = torch.from_numpy(self._acquirer.predict(observation)[0])
        elif self._state is None:
            action = self.probe_std * torch.randn(self.action_dim, generator=self._probes)
        else:
            t0 = time.perf_counter()
            command_state = self.command_state
            t1 = time.perf_counter()
            action = self._modal_gain * self._command(command_state, self._position)
            self.stage_seconds["forecast"] += t1 - t0
            self.stage_seconds["command"] += time.perf_counter() - t1
            action = action + self.dither * self._dither_signs() * self._dithered
        action = action.clamp(-1.0, 1.0)
        self._position = (self._position + action).clamp(-1.0, 1.0)  # the env's DM clip
        self._step += 1
        if tracked is not None and self.refiner is not None:
            self._refine(*tracked)
        return action.numpy().astype(np.float32), state

    def _refine(self, frames: torch.Tensor, offsets: torch.Tensor) -> None:
        """Keep this frame's fit for the refinement and refine when due (after the command: it
        does not delay this frame's)."""
        t0 = time.perf_counter()
        if self.refiner.add(self._state, frames, offsets):
            self.refiner.refine()
        self.stage_seconds["refinement"] += time.perf_counter() - t0

    def _dm(self, commands: torch.Tensor) -> torch.Tensor:
        """The latent offsets (..., P) of DM offsets (..., K): the model's (``pad``), or with a
        refinement the learnt coupling once there is one."""
        coupling = None if self.refiner is None else self.refiner.coupling
        if coupling is None:
            return self.model.pad(commands, self.model.n_modal)
        return commands @ coupling

    def _dither_signs(self) -> torch.Tensor | float:
        """This frame's dither signs: -1 / +1 in turn on every mode (``"alternating"``), or a
        seeded random sign per mode (``"random"``, from the probes' generator)."""
        if self.dither_pattern == "alternating":
            return 1.0 if self._step % 2 else -1.0
        return 2.0 * torch.randint(0, 2, (self.action_dim,), generator=self._probes) - 1.0

    def _check_lock(self, image: np.ndarray, prev: np.ndarray) -> None:
        """With an acquisition: while it commands, its frames set the reference quality; while
        tracking, a lost lock (``relock``) drops the state and hands the loop back to it."""
        self._quality = (self._quality + [float(np.square(image, dtype=np.float64).sum())])[-10:]
        if self._state is None:
            self._reference = min(float(np.median(self._quality)), self.relock * self._best_reference)
        elif self._step < self._twin_relock_step + TWIN_RELOCK_GRACE:
            return
        elif np.median(self._quality[-3:]) > self.relock * self._reference:
            if self.relock_twin and self._step > self._twin_relock_step + TWIN_RELOCK_WINDOW:
                self._state = self._state @ self._twin.T
                self._twin_relock_step, self._hold_sign = self._step, True
                self.twin_relocks += 1
                return
            self._state = None
            if self.relock_from == "flat":  # this step's command flattens the DM, then F&F
                self._best_reference = min(self._best_reference, self._reference)
                self._flatten = True
                self._acquire_until = self._step + 1 + self.probe_steps
                self._quality = []
            else:
                self._acquire_until = self._step + self.probe_steps
                self._quality = self._quality[-1:]
                z_max = self._acquirer.calibration.z_max
                self._acquirer.take_over(self._position.numpy() * z_max, prev * z_max)

    @property
    def command_state(self) -> torch.Tensor | None:
        """The state the next command corrects: the tracked state moved one frame ahead by the
        forecast (the tracked state itself without one; None during the probes)."""
        if self._state is None:
            return None
        return self._state + self._drift(self._positions[-1])

    @property
    def frame_position(self) -> torch.Tensor | None:
        """The DM position (action units, as the controller books it) at the newest frame, the
        one :attr:`state` describes (None before the first frame)."""
        return self._positions[-1].clone() if self._positions else None

    def _command(self, state: torch.Tensor, position: torch.Tensor) -> torch.Tensor:
        """The correction for a state (the tracked one, or its forecast for the next frame) at a
        DM position (the dither is added after): the integrator, ``-gain`` times the state's
        DM-mode part."""
        if self.refiner is not None and self.refiner.command_matrix is not None:
            return -self.gain * (state @ self.refiner.command_matrix)
        return -self.gain * state[: self.action_dim]

    def _drift(self, position: torch.Tensor, state: torch.Tensor | None = None) -> torch.Tensor:
        """The forecast change over one frame of the aberration of ``state`` (default: the
        tracked one) with the DM at ``position`` (zero without a forecast)."""
        if self._transition is None:
            return torch.zeros(self.model.n_modal)
        state = self._state if state is None else state
        aberration = state - self._dm(position)
        return aberration @ self._transition - aberration

    def _update_state(self) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Fit the newest frame's state (none during the probes or an acquisition); returns the
        frames (J, m, m) and their DM offsets (J, K) from the state when a fit set it."""
        model = self.model
        frames, positions = torch.stack(self._frames), torch.stack(self._positions)
        rel = positions - positions[-1]
        if self._step < self._acquire_until:
            return None
        if self._state is None and self._acquirer is not None:
            # the acquisition left a small residual: track it from zero (a free fit, with the
            # weak diversity of F&F's converged commands, often lands on the twin)
            self._state = torch.zeros(model.n_modal)
        elif self._state is None:  # the first fit: every frame since the episode's start
            if self.estimator == "diversity":
                self._state = self._fit.fit(frames, self._dm(rel), torch.zeros(1, model.n_modal),
                                            self.prior_weight)[0]
            else:
                self._state = model.infer(frames[None], self._dm(rel)[None])[0]
            return frames, rel
        t0 = time.perf_counter()
        drift = self._drift(positions[-2])
        moved = self._dm(positions[-1] - positions[-2])
        # frame j sits at the known DM offset, less the aberration's forecast drift since then
        age = torch.arange(len(frames) - 1, -1, -1, dtype=rel.dtype)[:, None]
        offsets = self._dm(rel) - age * drift
        first = len(frames) - min(self.frames_per_fit, len(frames))
        one = (not self.twin_frames or self._hold_sign
               or (self.estimator == "diversity" and not DIVERSITY[model.coronagraph]["candidates"]))
        starts = self._starts[:1] if one else self._starts
        self._hold_sign = False
        if self.twin_of == "prior":
            priors = [(self._state + moved + drift) @ m.T for m in starts]
        else:  # the sign candidates of the last estimate, each moved by the known DM change
            priors = [s + moved + self._drift(positions[-2], s)
                      for s in (self._state @ m.T for m in starts)]
        t1 = time.perf_counter()
        self.stage_seconds["forecast"] += t1 - t0
        k = len(frames) - min(self.twin_frames, len(frames))
        if self._fit is not None:
            if self.estimator == "diversity":
                fit = self._fit.fit(frames[first:], offsets[first:], torch.stack(priors),
                                    self.prior_weight)
            else:
                fit = self._fit.fit(frames[first:], offsets[first:], torch.stack(priors),
                                    self.prior_weight, torch.stack(starts))
            t2 = time.perf_counter()
            self.stage_seconds["fit"] += t2 - t1
            if len(fit) > 1:
                seen = self._fit.render(fit[:, None] + offsets[None, k:])
                cost = ((seen - frames[k:].flatten(1)) ** 2).sum(dim=(1, 2))
                fit = fit[int(cost.argmin())][None]
            self._state = fit[0]
            self.stage_seconds["twin check"] += time.perf_counter() - t2
            return frames, rel
        fit = [model.infer(frames[None, first:], offsets[None, first:],
                           iterations=self.iterations, twin_restart=False,
                           prior=prior[None], prior_weight=self.prior_weight,
                           chord=self.chord)[0]
               for prior in priors]
        t2 = time.perf_counter()
        self.stage_seconds["fit"] += t2 - t1
        if len(fit) == 1:
            self._state = fit[0]
        else:
            cost = torch.stack([((model.render(z[None] + offsets[k:]) - frames[k:]) ** 2).sum()
                                for z in fit])
            self._state = fit[int(cost.argmin())]
        self.stage_seconds["twin check"] += time.perf_counter() - t2
        return frames, rel

def from_calibration(env: Any, extra_modes: int | None = None, **kwargs: Any
                     ) -> TrackedStateFeedback:
    """The controller on the optics model of an env's calibration alone (``OpticsDynamics.from_env``:
    pupil, DM mode maps and stroke, focal sampling, ``extra_modes`` Zernike modes beyond the DM's;
    nothing learnt, never the aberration), for an env no PO4NCPA checkpoint was trained on: agent
    spec ``optics-feedback``. ``extra_modes`` None: ``DEFAULTS`` of the env's focal plane."""
    return TrackedStateFeedback(calibration_model(env, extra_modes), **with_env(kwargs, env))


def refined_from_calibration(env: Any, refinement: OnlineRefinement | None = None, **kwargs: Any
                             ) -> TrackedStateFeedback:
    """:func:`from_calibration` with the online refinement of its model's command maps (beyond
    the paper; ``refinement`` None: :class:`~.refinement.OnlineRefinement`'s defaults): agent
    spec ``optics-feedback-refined``."""
    refinement = OnlineRefinement() if refinement is None else refinement
    return from_calibration(env, refinement=refinement, **kwargs)


def forecast_from_calibration(env: Any, **kwargs: Any) -> TrackedStateFeedback:
    """:func:`from_calibration` with the frozen-flow forecast at the env's configured wind
    (:func:`~.frozen_flow.env_wind`; beyond the paper), ``FORECAST_DEFAULTS`` in place of
    ``DEFAULTS`` where they differ: agent spec ``optics-feedback-forecast``."""
    kwargs = {**FORECAST_DEFAULTS.get(focal_plane(env), {}), **kwargs}
    return from_calibration(env, forecast_wind=env_wind(env), **kwargs)


def acquired_from_calibration(env: Any, **kwargs: Any) -> TrackedStateFeedback:
    """:func:`forecast_from_calibration` with the Fast & Furious acquisition (``ACQUIRE_STEPS``
    steps at the start and after a lost lock; beyond the paper), for large aberrations on SI:
    agent spec ``optics-feedback-acquired``."""
    kwargs = {"acquisition": "fast-and-furious", "probe_steps": ACQUIRE_STEPS, **kwargs}
    return forecast_from_calibration(env, **kwargs)


def with_env(kwargs: dict, env: Any) -> dict:
    """``kwargs`` of :class:`TrackedStateFeedback` completed from the env (None: as given): the
    env's ``calibration`` when an acquisition asks for one and none is given, and on a static env
    whose tracked fit is the diversity fit no dither (``STATIC_DIVERSITY_DITHER``) unless one is
    given."""
    out = dict(kwargs)
    if env is not None and "dither" not in out and not env.unwrapped.dynamic:
        estimator = out.get("estimator") or default_estimator(
            focal_plane(env), out.get("forecast_wind") is not None, out.get("acquisition") is not None)
        if estimator == "diversity":
            out["dither"] = STATIC_DIVERSITY_DITHER
    if out.get("acquisition") is None or out.get("calibration") is not None:
        return out
    if env is None:
        raise ValueError("an acquisition needs the env's calibration: pass the env")
    from ncpa_gym.calibration import BenchCalibration

    return {**out, "calibration": BenchCalibration.from_env(env)}


def calibration_model(env: Any, extra_modes: int | None = None) -> OpticsDynamics:
    """``OpticsDynamics.from_env`` with ``extra_modes`` from ``DEFAULTS`` of the env's focal plane
    when None."""
    if extra_modes is None:
        extra_modes = DEFAULTS[focal_plane(env)]["extra_modes"]
    return OpticsDynamics.from_env(env, extra_modes=extra_modes)


def focal_plane(env: Any) -> str:
    """The ``DEFAULTS`` key of an ncpa_gym env's focal plane."""
    core = getattr(env.unwrapped, "core", None)
    if core is None:
        raise ValueError("the optics model needs an ncpa_gym env (env.unwrapped.core)")
    return OpticsDynamics.FOCAL_PLANES[core.optics.focal_type]
