"""The tracked controller's integrator (``po4ncpa_agent.controller``) over a grid of its settings.

Examples::

    python -m benchmarks.research.feedback_tuning --steps 1000 --grid gain=0.5,0.7 --grid dither=0,0.1
    python -m benchmarks.research.feedback_tuning --calibration --env NCPA-DynamicPC-v0 --steps 300 \\
        --grid dither=0.05,0.1
    python -m benchmarks.research.feedback_tuning --calibration --forecast --steps 300 --grid dither=0.04,0.06
    python -m benchmarks.research.feedback_tuning --calibration --forecast --acquisition fast-and-furious \
        --env-kwargs '{"remove_tip_tilt": false, "r0": 20}' --grid relock_from=flat \
        --grid relock=1.4 --grid twin_of=prior,state

One episode per setting on the same screen (``--seed``), from a flat DM; prints the mean and median
of the env's figure over steps ``--discard``.. (Strehl on SI, coronagraphic light on PC), the error
budget of the state estimate, the lost locks (with ``--acquisition``) and the wall time. The
controller's defaults were chosen this way on seed 0 (the first 1000 steps of SI, 300 of PC);
evaluate a choice on other seeds with ``ncpa-bench paper``. With ``--calibration`` the
controller is ``optics-feedback``'s, the focal plane's defaults included (``--forecast`` /
``--no-forecast``: on or off; unset, the env's default, on for a dynamic env).

The error budget: each step, the estimated state's DM-mode part against the true residual's
coefficients in the model's modes (a least-squares fit of the env's residual phase over the
pupil), as the phase variance (rad^2) of the error, split into the modes the twin negates (even)
and the others. ``--true-state`` gives the controller the true state in place of its estimate
once its fit has started: the control law's own limit (gain 1, no dither: fitting + delay).
"""

from __future__ import annotations

import argparse
import itertools
import json
import time

import gymnasium as gym
import numpy as np
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from benchmarks.agents import DATA_DIR

SETTINGS = {"gain": float, "dither": float, "prior_weight": float, "frames_per_fit": int,
            "twin_frames": int, "iterations": int, "probe_steps": int, "probe_std": float,
            "extra_modes": int, "chord": lambda v: bool(int(v)), "relock": float,
            "relock_from": str, "twin_of": str, "fit": str}
"""The settings ``--grid`` takes (``TrackedConfig`` fields); ``extra_modes`` (the model's Zernike modes beyond the DM's) only
with ``--calibration``: a checkpoint's model keeps those it was trained with; ``relock`` and
``relock_from`` only with ``--acquisition``."""


def parse_grid(items: list[str]) -> dict[str, list]:
    """``["gain=0.5,0.7", "dither=0"]`` -> ``{"gain": [0.5, 0.7], "dither": [0.0]}``."""
    grid = {}
    for item in items:
        key, sep, values = item.partition("=")
        key = key.strip()
        if not sep or key not in SETTINGS or not values.strip():
            raise ValueError(f"--grid takes NAME=V1,V2,... with NAME one of {sorted(SETTINGS)}, "
                             f"got {item!r}")
        grid[key] = [SETTINGS[key](v) for v in values.split(",")]
    return grid


def run(controller, env, steps: int, seed: int, metric: str, truth=None
        ) -> tuple[np.ndarray, np.ndarray, int]:
    """The env's ``metric`` per step, the estimate's error variances (even, odd) per step against
    a :class:`StateTruth` (NaN before the first fit; (0, 2) without one) and the lost locks (a
    tracked state dropped by the acquisition's relock test)."""
    obs, _ = env.reset(seed=seed)
    out, errors, relocks = [], [], 0
    for _ in range(steps):
        tracked = controller.state is not None
        action, _ = controller.predict(obs)
        relocks += tracked and controller.state is None
        if truth is not None:
            errors.append(truth.error_variances(controller.state))
        obs, _, _, _, info = env.step(action)
        out.append(info[metric])
    return np.array(out), np.array(errors).reshape(-1, 2), relocks


class StateTruth:
    """The true state of the last observed frame in an optics model's modes, and the phase
    variance of an estimate's error on the commanded modes."""

    def __init__(self, model, env):
        core = env.unwrapped.core
        self._core, self._scale = core, core.rad_per_nm
        self._maps = torch.cat([model.command_maps, model.extra_maps]).detach().double().flatten(1)
        weights = torch.as_tensor(np.asarray(core.optics.aperture), dtype=torch.float64)
        root = weights.sqrt()
        # the weighted least squares of a phase on the maps, once: (N,) -> (P,)
        self._fit = torch.linalg.pinv((self._maps * root).T) * root
        self._weights = weights / weights.sum()
        self._k = model.n_commands
        self._even = torch.diagonal(model.twin_matrix())[: self._k] < 0

    def __call__(self) -> torch.Tensor:
        phase = np.nan_to_num(self._core.residual_phase_nm(0).ravel()) * self._scale
        return self._fit @ torch.as_tensor(phase, dtype=torch.float64)

    def error_variances(self, state) -> tuple[float, float]:
        if state is None:
            return float("nan"), float("nan")
        error = (state.double() - self())[: self._k]

        def variance(e):
            phase = e @ self._maps[: self._k]
            phase = phase - (phase * self._weights).sum()
            return float((phase ** 2 * self._weights).sum())
        return variance(error * self._even), variance(error * ~self._even)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(DATA_DIR / "po4ncpa_dynamic_si.pt"),
                        help="PO4NCPA checkpoint whose optics model (and env) to use")
    parser.add_argument("--calibration", action="store_true",
                        help="use the env's calibration alone (optics-feedback), not a checkpoint")
    parser.add_argument("--env", default=None, help="env id (default: the checkpoint's)")
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--discard", type=int, default=20, help="first steps left out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2",
                        help=f"a setting and its values (repeatable): {', '.join(SETTINGS)}")
    parser.add_argument("--true-state", action="store_true",
                        help="the true state in place of the estimate: the control law's limit")
    parser.add_argument("--forecast", action=argparse.BooleanOptionalAction, default=None,
                        help="the frozen-flow forecast at the env's configured wind on or off "
                             "(default: the env's, on for a dynamic env; beyond the paper)")
    parser.add_argument("--acquisition", default=None, metavar="NAME",
                        help="hand the start and a lost lock to this classical controller "
                             "(fast-and-furious; SI, large aberrations; beyond the paper)")
    parser.add_argument("--env-kwargs", default=None, metavar="JSON",
                        help='keywords for gymnasium.make over the checkpoint\'s, e.g. '
                             '\'{"remove_tip_tilt": false, "r0": 20}\'')
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if not 0 <= args.discard < args.steps:
        parser.error("--discard must be in [0, --steps)")
    try:
        grid = parse_grid(args.grid)
    except ValueError as exc:
        parser.error(str(exc))
    if "extra_modes" in grid and not args.calibration:
        parser.error("--grid extra_modes=... needs --calibration (a checkpoint's model keeps its modes)")
    if {"relock", "relock_from"} & set(grid) and args.acquisition is None:
        parser.error("--grid relock=... and relock_from=... need --acquisition")
    try:
        env_kwargs = json.loads(args.env_kwargs) if args.env_kwargs is not None else {}
    except json.JSONDecodeError as exc:
        parser.error(f"--env-kwargs must be a JSON object: {exc}")
    if not isinstance(env_kwargs, dict):
        parser.error("--env-kwargs must be a JSON object")
    torch.set_num_threads(args.threads)
    from po4ncpa_agent.controller import TrackedController
    from po4ncpa_agent.optics_model import OpticsDynamics
    from po4ncpa_agent.tracked_config import ACQUIRE_STEPS, TrackedConfig

    kwargs = {}
    if args.calibration:
        env_id = args.env or "NCPA-DynamicSI-v0"
        model = None
    else:
        from po4ncpa_agent import PO4NCPA

        agent = PO4NCPA.load(args.checkpoint, verbose=0)
        if not isinstance(agent.dynamics, OpticsDynamics):
            parser.error("the checkpoint's dynamics model must be the optics model")
        env_id, model = args.env or agent.env_id, agent.dynamics
        kwargs = {k: v for k, v in agent.env_kwargs.items() if k != "max_episode_steps"}
    kwargs = {**kwargs, **{k: v for k, v in env_kwargs.items() if k != "max_episode_steps"}}
    try:
        env = gym.make(env_id, max_episode_steps=args.steps, **kwargs)
    except (TypeError, ValueError, gym.error.Error) as exc:
        parser.error(f"{env_id} {kwargs}: {exc}")
    metric = "strehl" if env.unwrapped.core.optics.focal_type == "SI" else "coronagraphic_light"
    source = "the env's calibration" if args.calibration else args.checkpoint
    print(f"{env_id} {kwargs or ''}, {source}: {args.steps} steps, seed {args.seed}, {metric} over "
          f"steps {args.discard}..\n")
    if args.true_state:
        print("The true state in place of the estimate (--true-state).\n")
    names = list(grid)
    if args.acquisition is not None:
        print(f"The acquisition {args.acquisition}, {ACQUIRE_STEPS} steps at the start and after "
              "each lost lock (--acquisition).\n")
    print("| " + " | ".join(names + [f"{metric} mean (%)", "median (%)", "error even (rad^2)",
                                     "error odd (rad^2)", "lost locks", "wall (s)"]) + " |")
    print("|" + "---:|" * (len(names) + 6))
    for values in itertools.product(*grid.values()) if grid else [()]:
        settings = dict(zip(names, values), forecast=args.forecast, acquisition=args.acquisition)
        if model is not None:  # a PO4NCPA checkpoint's refined maps: their twin is no sign map,
            settings.setdefault("fit", "gauss-newton")  # and only Gauss-Newton tracked on them;
            settings["forecast"] = bool(args.forecast)  # the forecast is on only when asked for
        try:
            controller = TrackedController.from_env(env, TrackedConfig.from_options(**settings), model=model)
        except ValueError as exc:
            parser.error(str(exc))
        truth = StateTruth(controller.model, env)
        if args.true_state:
            controller = _with_true_state(controller, truth)
        start = time.perf_counter()
        trace, errors, relocks = run(controller, env, args.steps, args.seed, metric, truth)
        trace, errors = trace[args.discard:] * 100.0, errors[args.discard:]
        cells = [v if isinstance(v, str) else f"{v:g}" for v in values] + [
            f"{trace.mean():.3f}", f"{np.median(trace):.3f}",
            *(f"{np.nanmean(e):.5f}" if np.isfinite(e).any() else "-" for e in errors.T),
            str(relocks), f"{time.perf_counter() - start:.0f}"]
        print("| " + " | ".join(cells) + " |", flush=True)
    return 0


def _with_true_state(controller, truth):
    """``controller`` that replaces its fitted state by the truth after each update."""
    estimator = controller.estimator
    update = estimator.update

    def update_then_replace():
        out = update()
        estimator.state = truth().float()
        return out
    estimator.update = update_then_replace
    return controller


if __name__ == "__main__":
    raise SystemExit(main())
