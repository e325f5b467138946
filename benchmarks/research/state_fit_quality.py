"""How well the optics model's state fits recover the true aberration on a moving screen.

    python -m benchmarks.research.state_fit_quality                      # the shipped dynamic-SI model
    python -m benchmarks.research.state_fit_quality --checkpoint runs/x.pt --steps 300
    python -m benchmarks.research.state_fit_quality --episodes 10 --steps 20   # training-like episodes

The imagined roll-outs of PO4NCPA with the optics model start from fitted latent states, so
their quality bounds what the policy update can learn. This compares, in state space, the
fitted latent's DM-mode part with the env's truth ``-(ncpa_coeffs - dm_coeffs) / z_max`` (nm
RMS, split into the modes of even radial order, whose SI image is second order in them, and the
odd ones), on frames of the checkpoint's own policy:

- one long closed-loop episode (default), scored every 5th step from ``--from-step``:
  *windows*, each state fitted alone to the last W frames (``infer``), and *tracked*, each
  state fitted to the last W frames and pulled towards the previous state moved by the DM
  change (``track_episode``, the ``optics_track_weight`` option);
- ``--episodes N``: N training-like episodes from a flat DM, every step scored, their states
  as training stores them: the tiles of ``fit_episode(window=W)`` (``optics_fit_window``) and
  ``track_episode`` from a fresh start.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from benchmarks.agents import DATA_DIR
from po4ncpa_agent.optics_model import fit_episode, track_episode


def even_radial_order(first_noll: int, count: int) -> np.ndarray:
    """Mask of the modes of even radial order among Noll indices first_noll.."""
    def radial(j: int) -> int:
        n = 0
        while (n + 1) * (n + 2) // 2 < j:
            n += 1
        return n
    return np.array([radial(j) % 2 == 0 for j in range(first_noll, first_noll + count)])


def closed_loop(agent, env_id: str, steps: int, seed: int):
    """Frames, DM positions (action units) and true states (action units) of one episode, on
    the env the agent was trained on (its env kwargs: an r0-sweep policy's r0 and tip/tilt)."""
    kwargs = {k: v for k, v in agent.env_kwargs.items() if k != "max_episode_steps"}
    env = gym.make(env_id, max_episode_steps=steps, **kwargs)
    obs, info = env.reset(seed=seed)
    core = env.unwrapped.core
    z_max = np.asarray(core.z_max)
    frames, pos, truth = [obs["images"][0]], [np.zeros_like(z_max)], [-info["ncpa_coeffs"] / z_max]
    for _ in range(steps):
        action, _ = agent.predict(obs)
        obs, _, _, _, info = env.step(action)
        frames.append(obs["images"][0])
        pos.append(info["dm_coeffs"] / z_max)
        truth.append(-(info["ncpa_coeffs"] - info["dm_coeffs"]) / z_max)
    mask = even_radial_order(core.config.first_noll, len(z_max))
    frames, pos = (torch.as_tensor(np.array(x), dtype=torch.float32) for x in (frames, pos))
    return frames, pos, np.array(truth), z_max, mask


def windowed(model, frames, pos, ends, window):
    f = torch.stack([frames[e - window + 1: e + 1] for e in ends])
    o = torch.stack([pos[e - window + 1: e + 1] - pos[e] for e in ends])
    return model.infer(f, o)[:, :model.n_commands].numpy()


def tracked(model, frames, pos, weight, per_fit, first_window, iterations):
    """``track_episode``'s state of every frame (T + 1, K), frames and DM positions of one episode."""
    actions = pos[1:] - pos[:-1]  # within the stroke, so the clip in track_episode is moot
    latent, _, last = track_episode(model, frames, actions, weight, per_fit, first_window,
                                    iterations, start=pos[0])
    return torch.cat([latent, last[None]])[:, :model.n_commands].numpy()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(DATA_DIR / "po4ncpa_dynamic_si.pt"))
    parser.add_argument("--env", default=None, help="env id (default: the checkpoint's)")
    parser.add_argument("--steps", type=int, default=300, help="steps per episode")
    parser.add_argument("--episodes", type=int, default=0,
                        help="N > 0: N training-like episodes from a flat DM (seeds seed..)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from-step", type=int, default=60,
                        help="first step scored (the long closed-loop episode)")
    parser.add_argument("--windows", default="2,3,7", help="W of the windowed fits")
    parser.add_argument("--tracked", default="2:0.01,3:0.01",
                        help="W:lam pairs of the tracked fits (frames per fit, prior weight)")
    parser.add_argument("--first-window", type=int, default=7,
                        help="frames of a tracked episode's first fit")
    parser.add_argument("--iterations", type=int, default=6,
                        help="Gauss-Newton iterations per tracked fit")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.episodes < 0:
        parser.error("--episodes must be >= 0")
    if not args.episodes and not 10 <= args.from_step <= args.steps:
        parser.error("--from-step must be in [10, --steps]")
    torch.set_num_threads(args.threads)
    from po4ncpa_agent import PO4NCPA
    from po4ncpa_agent.optics_model import OpticsDynamics

    agent = PO4NCPA.load(args.checkpoint, verbose=0)
    model = agent.dynamics
    if not isinstance(model, OpticsDynamics) or model.zonal_iterations:
        parser.error("the checkpoint's dynamics model must be the modal optics model "
                     "(dynamics_model='optics', no zonal stage)")
    model.eval()
    env_id = args.env or agent.env_id
    windows = [int(x) for x in args.windows.split(",")]
    pairs = [(int(w), float(lam)) for w, lam in (x.split(":") for x in args.tracked.split(","))]
    names = ([f"window of {w} frames" for w in windows]
             + [f"tracked, {w} frames, lam {lam:g}" for w, lam in pairs])
    errors: dict[str, list[np.ndarray]] = {n: [] for n in names}
    true, parity = [], None
    for k in range(max(args.episodes, 1)):
        frames, pos, truth, z_max, parity = closed_loop(agent, env_id, args.steps, args.seed + k)
        if args.episodes:  # every step's state, as training stores it
            scored = np.arange(args.steps)
            fits = [fit_episode(model, frames, pos[1:] - pos[:-1], 0, pos[0], w)[0]
                    [:, :model.n_commands].numpy() for w in windows]
        else:
            scored = np.arange(args.from_step, args.steps + 1, 5)
            fits = [windowed(model, frames, pos, scored, w) for w in windows]
        fits += [tracked(model, frames, pos, lam, w, args.first_window, args.iterations)[scored]
                 for w, lam in pairs]
        for name, est in zip(names, fits):
            errors[name].append((est - truth[scored]) * z_max)
        true.append(truth[scored] * z_max)

    def rms(x, m):
        x = np.concatenate(x)
        return float(np.sqrt((x[:, m] ** 2).sum(1).mean()))

    where = (f"{args.episodes} episodes of {args.steps} steps from a flat DM, seeds "
             f"{args.seed}..{args.seed + args.episodes - 1}, every step" if args.episodes else
             f"closed loop, seed {args.seed}, states at steps {args.from_step}..{args.steps} "
             "(every 5th)")
    print(f"{env_id}, {args.checkpoint}: {where}; true residual: even {rms(true, parity):.1f} nm, "
          f"odd {rms(true, ~parity):.1f} nm RMS\n")
    print("| fit | even-mode error (nm RMS) | odd-mode error (nm RMS) |\n|---|---:|---:|")
    for name in names:
        print(f"| {name} | {rms(errors[name], parity):.1f} | {rms(errors[name], ~parity):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
