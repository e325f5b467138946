"""The state-feedback controller (``po4ncpa_agent.feedback``) over a grid of its settings.

    python -m benchmarks.feedback_tuning --steps 1000 --grid gain=0.5,0.7 --grid dither=0,0.1
    python -m benchmarks.feedback_tuning --calibration --env NCPA-DynamicPC-v0 --steps 300 \\
        --grid dither=0.05,0.1

One episode per setting on the same screen (``--seed``), from a flat DM; prints the mean and
median of the env's figure over steps ``--discard``.. (Strehl on SI, coronagraphic light on PC)
and the wall time. The controller's defaults were chosen this way on seed 0 (its first 1000
steps); evaluate a choice on other seeds with ``ncpa-bench paper``.
"""

from __future__ import annotations

import argparse
import itertools
import time

import gymnasium as gym
import numpy as np
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from benchmarks.agents import DATA_DIR

SETTINGS = {"gain": float, "dither": float, "prior_weight": float, "frames_per_fit": int,
            "twin_frames": int, "iterations": int, "probe_steps": int, "probe_std": float}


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


def run(controller, env, steps: int, seed: int, metric: str) -> np.ndarray:
    obs, _ = env.reset(seed=seed)
    out = []
    for _ in range(steps):
        action, _ = controller.predict(obs)
        obs, _, _, _, info = env.step(action)
        out.append(info[metric])
    return np.array(out)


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
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if not 0 <= args.discard < args.steps:
        parser.error("--discard must be in [0, --steps)")
    try:
        grid = parse_grid(args.grid)
    except ValueError as exc:
        parser.error(str(exc))
    torch.set_num_threads(args.threads)
    from po4ncpa_agent.feedback import TrackedStateFeedback, from_calibration
    from po4ncpa_agent.optics_model import OpticsDynamics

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
    env = gym.make(env_id, max_episode_steps=args.steps, **kwargs)
    metric = "strehl" if env.unwrapped.core.optics.focal_type == "SI" else "coronagraphic_light"
    source = "the env's calibration" if args.calibration else args.checkpoint
    print(f"{env_id} {kwargs or ''}, {source}: {args.steps} steps, seed {args.seed}, {metric} over "
          f"steps {args.discard}..\n")
    names = list(grid)
    print("| " + " | ".join(names + [f"{metric} mean (%)", "median (%)", "wall (s)"]) + " |")
    print("|" + "---:|" * (len(names) + 3))
    for values in itertools.product(*grid.values()) if grid else [()]:
        settings = dict(zip(names, values))
        controller = (from_calibration(env, **settings) if model is None
                      else TrackedStateFeedback(model, **settings))
        start = time.perf_counter()
        trace = run(controller, env, args.steps, args.seed, metric)[args.discard:] * 100.0
        cells = [f"{v:g}" for v in values] + [f"{trace.mean():.3f}", f"{np.median(trace):.3f}",
                                             f"{time.perf_counter() - start:.0f}"]
        print("| " + " | ".join(cells) + " |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
