"""Grid search of a classical controller's parameters on tuning seeds (never the evaluation seeds).

    python -m benchmarks.research.tune_classical fast-and-furious --env NCPA-StaticSI-v0 \
        --grid gain=0.4,0.6,0.8 --grid sign_epsilon=0.01,0.05,0.2 --episodes 30

Prints one markdown row per parameter set, best first: static envs, the mean last-step metric
(Strehl for SI, coronagraphic light for PC/VVC) and its mean at step ``--early``; dynamic envs,
the metric of one long episode (``--steps``, default 1000) over frames 20.. and at frame
``--early``. The seeds start at ``--seed`` (default 1_000_000, far from the evaluation seeds
0..499 of ``ncpa-bench``).
"""

from __future__ import annotations

import argparse
import itertools
import json
from typing import Sequence

import numpy as np

from ncpa_gym.evaluation import evaluate, make_eval_env
from benchmarks.registry import make_agent

TUNING_SEED = 1_000_000


def _grid(items: Sequence[str]) -> list[dict]:
    axes = []
    for item in items:
        key, sep, values = item.partition("=")
        if not sep or not values:
            raise SystemExit(f"--grid wants NAME=V1,V2,... (got {item!r})")
        axes.append([(key, json.loads(v)) for v in values.split(",")])
    return [dict(c) for c in itertools.product(*axes)] if axes else [{}]


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("agent", help="fast-and-furious or efc")
    p.add_argument("--env", default="NCPA-StaticSI-v0")
    p.add_argument("--grid", action="append", default=[], metavar="NAME=V1,V2")
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default: the env's)")
    p.add_argument("--early", type=int, default=5, help="also report the mean metric at this step")
    p.add_argument("--seed", type=int, default=TUNING_SEED)
    p.add_argument("--env-kwargs", default="{}", help="JSON keywords of the env, e.g. '{\"noise\": true}'")
    args = p.parse_args(argv)
    dynamic = "Dynamic" in args.env
    steps = args.steps if args.steps or not dynamic else 1000
    env = make_eval_env(args.env, n_steps=steps, **json.loads(args.env_kwargs))
    rows = []
    for params in _grid(args.grid):
        episodes = 1 if dynamic else args.episodes
        res = evaluate(make_agent(args.agent, env, **params), env, n_episodes=episodes, n_steps=steps,
                       seed=args.seed, progress=False)
        coro = res.coronagraphic_light_mean is not None
        trace = res.trace("coronagraphic_light" if coro else "strehl").mean(axis=0)
        last = res.coronagraphic_light_mean if coro else res.strehl_mean
        rows.append((last if coro else -last, params, last, trace[min(args.early, trace.size - 1)]))
    name = "coronagraphic light (%)" if rows and rows[0][0] >= 0 else "Strehl (%)"
    run = f"one {steps}-step episode, seed {args.seed}" if dynamic else \
        f"{args.episodes} episodes from seed {args.seed}"
    print(f"{args.agent} on {args.env} {args.env_kwargs}, {run}\n")
    what = "mean over frames 20.." if dynamic else "last step"
    print(f"| parameters | {name}, {what} | at step {args.early} |\n|---|---|---|")
    for _, params, last, early in sorted(rows, key=lambda r: r[0]):
        print(f"| {json.dumps(params)} | {100 * last:.3f} | {100 * early:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
