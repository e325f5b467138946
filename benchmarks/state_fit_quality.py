"""How well the optics model's state fits recover the true aberration on a moving screen.

    python -m benchmarks.state_fit_quality                      # the shipped dynamic-SI model
    python -m benchmarks.state_fit_quality --checkpoint runs/x.pt --steps 300

The imagined roll-outs of PO4NCPA with the optics model start from fitted latent states, so
their quality bounds what the policy update can learn. This compares, in state space, the
fitted latent's DM-mode part with the env's truth ``-(ncpa_coeffs - dm_coeffs) / z_max`` (nm
RMS, split into the modes of even radial order, whose SI image is second order in them, and the
odd ones), on frames of the checkpoint's own policy in closed loop:

- *windows*: each state fitted alone to the last W frames (``infer``; ``optics_fit_window=W``
  fits its training episodes this way);
- *recursive*: each state fitted to the last W frames and pulled towards the previous state
  moved by the DM change (``infer(prior=..., prior_weight=lam)``), started from a windowed fit.
"""

from __future__ import annotations

import argparse

import gymnasium as gym
import numpy as np
import torch

import ncpa_gym  # noqa: F401  (registers the envs)
from benchmarks.agents import DATA_DIR


def even_radial_order(first_noll: int, count: int) -> np.ndarray:
    """Mask of the modes of even radial order among Noll indices first_noll.."""
    def radial(j: int) -> int:
        n = 0
        while (n + 1) * (n + 2) // 2 < j:
            n += 1
        return n
    return np.array([radial(j) % 2 == 0 for j in range(first_noll, first_noll + count)])


def closed_loop(agent, env_id: str, steps: int, seed: int):
    """Frames, DM positions (action units) and true states (action units) of one episode."""
    env = gym.make(env_id, max_episode_steps=steps)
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


def recursive(model, frames, pos, ends, window, weight, iterations):
    z = model.infer(frames[None, :window], (pos[:window] - pos[window - 1])[None])
    out = {}
    for e in range(window, max(ends) + 1):
        prior = z + model.pad(pos[e] - pos[e - 1], model.n_modal)
        z = model.infer(frames[None, e - window + 1: e + 1], (pos[e - window + 1: e + 1] - pos[e])[None],
                        iterations=iterations, twin_restart=False, prior=prior, prior_weight=weight)
        if e in ends:
            out[e] = z[0, :model.n_commands].numpy()
    return np.array([out[e] for e in ends])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=str(DATA_DIR / "po4ncpa_dynamic_si.pt"))
    parser.add_argument("--env", default=None, help="env id (default: the checkpoint's)")
    parser.add_argument("--steps", type=int, default=300, help="closed-loop steps")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--from-step", type=int, default=60, help="first step scored")
    parser.add_argument("--windows", default="2,3,7", help="W of the windowed fits")
    parser.add_argument("--recursive", default="2:0.01,3:0.01",
                        help="W:lam pairs of the recursive fits")
    parser.add_argument("--iterations", type=int, default=6, help="Gauss-Newton iterations per recursive fit")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    if args.from_step < 10 or args.from_step > args.steps:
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
    frames, pos, truth, z_max, even = closed_loop(agent, env_id, args.steps, args.seed)
    ends = list(range(args.from_step, args.steps + 1, 5))
    true = truth[ends] * z_max

    def rms(x, m):
        return float(np.sqrt((x[:, m] ** 2).sum(1).mean()))

    print(f"{env_id}, {args.checkpoint}: closed loop, seed {args.seed}, states at steps "
          f"{ends[0]}..{ends[-1]} (every 5th); true residual: even {rms(true, even):.1f} nm, "
          f"odd {rms(true, ~even):.1f} nm RMS\n")
    print("| fit | even-mode error (nm RMS) | odd-mode error (nm RMS) |\n|---|---:|---:|")
    for w in (int(x) for x in args.windows.split(",")):
        err = (windowed(model, frames, pos, ends, w) - truth[ends]) * z_max
        print(f"| window of {w} frames | {rms(err, even):.1f} | {rms(err, ~even):.1f} |")
    for item in args.recursive.split(","):
        w, lam = item.split(":")
        est = recursive(model, frames, pos, ends, int(w), float(lam), args.iterations)
        err = (est - truth[ends]) * z_max
        print(f"| recursive, {w} frames, lam {lam} | {rms(err, even):.1f} | {rms(err, ~even):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
