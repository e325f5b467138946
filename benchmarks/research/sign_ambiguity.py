"""The even-mode sign ambiguity: what it costs, and whether a PO4NCPA model resolves it.

    python -m benchmarks.research.sign_ambiguity                       # Strehl ceilings of mode subsets
    python -m benchmarks.research.sign_ambiguity --checkpoint benchmarks/data/po4ncpa_static_si.pt

With a symmetric pupil and no coronagraph, flipping the sign of the even-radial-order part of
the phase leaves the image unchanged (paper eq. 6); only sequential phase diversity (the previous
image and command) tells the sign. Two tables:

1. **Ceilings**: mean Strehl after one perfect correction of a subset of the DM modes (odd
   orders only, even only, ...), from the env's true NCPA coefficients. A controller that cannot
   tell the even modes' sign is capped near the "odd orders" row.
2. **Sign test** (``--checkpoint``): states after one random diversity command (Gaussian,
   ``--diversity`` std) and, as the control, right after reset (no diversity). With ``e`` the
   residual of the even modes up to radial order ``nmax`` (in action units), ``x = +e`` corrects
   them and ``x = -e`` doubles them (the two outcomes are twins for a sign-blind observer). The
   table gives the true reward of each command (the env), the reward the dynamics ensemble
   predicts (mean over members, no penalties), how often the model prefers ``+e``, and the
   policy's even-mode response ``beta = <a_even, e> / <e, e>`` (1: corrects, 0: ignores).
   A sign-blind model predicts a *loss* for ``+e`` against ``x = 0``; the policy only learns to
   correct these modes where the model predicts a gain.
"""

from __future__ import annotations

import argparse

import numpy as np


def _radial_orders(noll: np.ndarray) -> np.ndarray:
    import hcipy

    return np.array([hcipy.noll_to_zernike(int(j))[0] for j in noll])


def ceilings(env, episodes: int, seed: int) -> list[tuple[str, float]]:
    """Mean Strehl after one perfect correction of each mode subset (rows of table 1)."""
    u = env.unwrapped
    order = _radial_orders(u.mode_indices)
    subsets = [("none (open loop)", order < 0), ("odd orders", order % 2 == 1),
               ("even orders", order % 2 == 0), ("odd + order 2", (order % 2 == 1) | (order == 2)),
               ("odd + orders 2, 4", (order % 2 == 1) | (order <= 4)), ("all (fitting)", order >= 0)]
    rows = []
    for name, mask in subsets:
        strehl = []
        for k in range(episodes):
            _, info = env.reset(seed=seed + k)
            action = np.where(mask, info["ncpa_coeffs"] / u.z_max, 0.0)
            strehl.append(env.step(np.clip(action, -1, 1).astype(np.float32))[4]["strehl"])
        rows.append((name, 100 * float(np.mean(strehl))))
    return rows


def sign_test(agent, env, diversity: float, nmax: int, episodes: int, seed: int) -> dict:
    """One row of table 2: true and modelled rewards of x = +e, -e, 0 (see the module doc)."""
    import torch

    u = env.unwrapped
    order = _radial_orders(u.mode_indices)
    even = (order % 2 == 0) & (order <= nmax)
    rng = np.random.default_rng(seed)
    true, model, beta = [], [], []
    for k in range(episodes):
        delta = np.clip(rng.normal(0.0, diversity, even.size), -1, 1).astype(np.float32)

        def start() -> tuple[dict, dict]:
            obs, info = env.reset(seed=seed + k)
            if diversity > 0:
                obs, _, _, _, info = env.step(delta)
            return obs, info

        obs, info = start()
        e = np.where(even, (info["ncpa_coeffs"] - info["dm_coeffs"]) / u.z_max, 0.0)
        candidates = np.stack([e, -e, 0 * e]).astype(np.float32)
        rewards = []
        for x in candidates:
            start()
            rewards.append(env.step(x)[1])
        true.append(rewards)
        images = torch.as_tensor(obs["images"], device=agent.device)[None].expand(3, -1, -1, -1)
        prev = torch.as_tensor(obs["prev_action"], device=agent.device)[None].expand(3, -1)
        with torch.no_grad():
            pred = agent.dynamics(images, prev, torch.as_tensor(candidates, device=agent.device))
            model.append(agent.reward_fn(pred).mean(dim=1).cpu().numpy())
            action = agent.policy(images[:1], prev[:1])[0].cpu().numpy()
        beta.append(float(np.dot(action[even], e[even]) / max(np.dot(e[even], e[even]), 1e-12)))
    true, model = np.asarray(true), np.asarray(model)
    return {"diversity": diversity, "nmax": nmax, "modes": int(even.sum()),
            "true": true.mean(axis=0), "model": model.mean(axis=0),
            "prefers_correct": float(np.mean(model[:, 0] > model[:, 1])),
            "beta": float(np.median(beta))}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="NCPA-StaticSI-v0")
    parser.add_argument("--episodes", type=int, default=100, help="states per row")
    parser.add_argument("--seed", type=int, default=1_000_000, help="first reset seed")
    parser.add_argument("--checkpoint", help="PO4NCPA checkpoint for the sign test (table 2)")
    parser.add_argument("--diversity", type=float, default=0.2,
                        help="std of the random diversity command (action units)")
    args = parser.parse_args(argv)
    if args.episodes < 1:
        parser.error("--episodes must be >= 1")
    if args.diversity <= 0:
        parser.error("--diversity must be > 0 (the no-diversity control row is always printed)")

    import gymnasium as gym
    import ncpa_gym  # noqa: F401

    env = gym.make(args.env)
    print(f"{args.env}: Strehl after one perfect correction of a mode subset "
          f"({args.episodes} episodes, seeds {args.seed}..)\n")
    print("| corrected modes | Strehl |\n|---|---|")
    for name, strehl in ceilings(env, args.episodes, args.seed):
        print(f"| {name} | {strehl:.2f} % |")
    if args.checkpoint is None:
        return 0

    from po4ncpa_agent import PO4NCPA

    agent = PO4NCPA.load(args.checkpoint, env=args.env)
    print(f"\nSign test of {args.checkpoint} (x = +e corrects the even modes, -e doubles them)\n")
    print("| diversity | even orders | modes | true +e / -e / 0 | model +e / -e / 0 "
          "| model prefers +e | policy beta |\n|---|---|---|---|---|---|---|")
    for diversity in (args.diversity, 0.0):
        for nmax in (2, 4):
            r = sign_test(agent, env, diversity, nmax, args.episodes, args.seed)
            t, m = r["true"], r["model"]
            print(f"| {diversity:g} | <= {nmax} | {r['modes']} | {t[0]:.2f} / {t[1]:.2f} / {t[2]:.2f} "
                  f"| {m[0]:.2f} / {m[1]:.2f} / {m[2]:.2f} | {100 * r['prefers_correct']:.0f} % "
                  f"| {r['beta']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
