"""Cost of one ``predict`` of the classical controllers, beside the env step they control.

    python -m benchmarks.classical_speed [--steps 2000]

Runs each controller in closed loop on its env (one BLAS thread) and prints the median and 90th
percentile of its ``predict`` time and of the env's ``step`` time, measured in the same loop.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

CASES = (("fast-and-furious", "NCPA-StaticSI-v0", {}), ("fast-and-furious", "NCPA-DynamicSI-v0", {}),
         ("efc", "NCPA-StaticPC-v0", {}), ("efc", "NCPA-DynamicVVC-v0", {}))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=2000)
    args = p.parse_args(argv)
    import gymnasium as gym
    from threadpoolctl import threadpool_limits

    import ncpa_gym  # noqa: F401
    from benchmarks.registry import make_agent

    print(f"median (p90) ms per call over {args.steps} closed-loop steps, one BLAS thread\n")
    print("| controller | env | predict | env step |\n|---|---|---|---|")
    with threadpool_limits(1):
        for name, env_id, kw in CASES:
            env = gym.make(env_id, max_episode_steps=None, **kw)
            agent = make_agent(name, env)
            obs, _ = env.reset(seed=0)
            t_pred, t_step = [], []
            for _ in range(args.steps):
                t0 = time.perf_counter()
                action, _ = agent.predict(obs)
                t1 = time.perf_counter()
                obs, *_ = env.step(action)
                t2 = time.perf_counter()
                t_pred.append(t1 - t0)
                t_step.append(t2 - t1)
            cells = [f"{1e3 * np.median(t):.3f} ({1e3 * np.quantile(t, 0.9):.3f})" for t in (t_pred, t_step)]
            print(f"| {name} | {env_id} | {cells[0]} | {cells[1]} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
