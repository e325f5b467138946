"""``ncpa-sb3``: train a Stable-Baselines3 agent on an NCPA env, or evaluate a saved one.

Examples::

    ncpa-sb3 train --env NCPA-StaticSI-v0 --algo ppo --timesteps 200000 --logdir runs/ppo_si
    ncpa-sb3 train --env NCPA-DynamicPC-v0 --algo sac --timesteps 50000 --logdir runs/sac_pc \\
        --seed 1 --threads 1 --env-kw noise=true --hp learning_rate=1e-4
    ncpa-sb3 evaluate --algo ppo --checkpoint runs/ppo_si/final_model.zip \\
        --env NCPA-StaticSI-v0 --episodes 100 --json runs/ppo_si/eval.json

``train`` writes TensorBoard logs (``LOGDIR/tb``), checkpoints (``LOGDIR/checkpoints``),
``LOGDIR/config.json`` and ``LOGDIR/final_model.zip``; with ``--eval-episodes K`` it then runs the
evaluation harness on the final model and on ``open-loop`` (same seeds) and writes
``LOGDIR/eval.json`` / ``LOGDIR/eval_open_loop.json``. ``evaluate`` prints the summary figures and
optionally writes the whole :class:`ncpa_gym.evaluation.EvaluationResult` as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any, Optional, Sequence


def _key_values(items: Optional[Sequence[str]], flag: str) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise SystemExit(f"{flag} expects KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


def _parser() -> argparse.ArgumentParser:
    from baselines.sb3 import ALGOS

    p = argparse.ArgumentParser(prog="ncpa-sb3", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train an SB3 agent")
    t.add_argument("--env", required=True, help="env id, e.g. NCPA-StaticSI-v0")
    t.add_argument("--algo", required=True, choices=ALGOS)
    t.add_argument("--timesteps", type=int, required=True, help="total env steps")
    t.add_argument("--logdir", required=True, help="output directory")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--n-envs", type=int, default=None, help="parallel envs (default 4 for ppo/a2c, 1 otherwise)")
    t.add_argument("--subproc", action="store_true", help="vector envs in subprocesses")
    t.add_argument("--num-workers", type=int, default=0,
                   help="split the batched physics over N worker processes (not with --subproc)")
    t.add_argument("--checkpoint-freq", type=int, default=10_000, help="env steps between checkpoints (0: none)")
    t.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    t.add_argument("--device", default="cpu")
    t.add_argument("--env-kw", nargs="*", metavar="KEY=VALUE", help="gymnasium.make keywords (JSON values)")
    t.add_argument("--hp", nargs="*", metavar="KEY=VALUE", help="hyper-parameter overrides (JSON values)")
    t.add_argument("--max-minutes", type=float, default=None, help="wall-clock budget; stops training early")
    t.add_argument("--max-cpu-minutes", type=float, default=None, help="process CPU-time budget")
    t.add_argument("--eval-episodes", type=int, default=0, help="evaluate the final model on K episodes")
    t.add_argument("--no-progress", action="store_true", help="no progress bar")
    t.add_argument("--verbose", type=int, default=0)

    e = sub.add_parser("evaluate", help="evaluate a saved SB3 agent with the harness")
    e.add_argument("--algo", required=True, choices=ALGOS)
    e.add_argument("--checkpoint", required=True, help="saved model (.zip)")
    e.add_argument("--env", required=True)
    e.add_argument("--episodes", type=int, default=None, help="static protocol: episodes (default 100)")
    e.add_argument("--steps", type=int, default=None, help="steps per episode (dynamic default 5000)")
    e.add_argument("--discard", type=int, default=20, help="dynamic: first frames excluded")
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    e.add_argument("--threads", type=int, default=None)
    e.add_argument("--env-kw", nargs="*", metavar="KEY=VALUE")
    e.add_argument("--json", default=None, help="write the EvaluationResult here")
    e.add_argument("--no-progress", action="store_true")
    return p


def _evaluate_spec(spec: str, env_id: str, env_kwargs: dict, episodes, steps, discard, seed, deterministic,
                   progress, json_path=None):
    """Evaluate ``open-loop`` or ``ALGO:PATH`` (a saved SB3 model) with the harness."""
    from baselines.references import OpenLoop
    from baselines.sb3 import load_model
    from ncpa_gym.evaluation import evaluate, make_eval_env

    env = make_eval_env(env_id, n_steps=steps, **env_kwargs)
    try:
        algo, _, path = spec.partition(":")
        agent = OpenLoop(env) if spec == "open-loop" else load_model(algo, path)
        result = evaluate(agent, env, n_episodes=episodes, n_steps=steps, discard=discard, seed=seed,
                          deterministic=deterministic, progress=progress, agent_name=spec)
    finally:
        env.close()
    if json_path:
        result.to_json(json_path)
    return result


def main(argv: Optional[Sequence[str]] = None) -> int:
    args = _parser().parse_args(argv)
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    env_kwargs = _key_values(args.env_kw, "--env-kw")
    if args.command == "train":
        from baselines.sb3 import TrainConfig, train

        config = TrainConfig(
            env_id=args.env, algo=args.algo, timesteps=args.timesteps, logdir=args.logdir, seed=args.seed,
            n_envs=args.n_envs, checkpoint_freq=args.checkpoint_freq, env_kwargs=env_kwargs,
            hyperparams=_key_values(args.hp, "--hp"), device=args.device, torch_threads=args.threads,
            subproc=args.subproc, num_workers=args.num_workers, progress_bar=not args.no_progress, verbose=args.verbose,
            max_minutes=args.max_minutes, max_cpu_minutes=args.max_cpu_minutes,
        )
        train(config)
        model_path = os.path.join(args.logdir, "final_model.zip")
        print(f"saved {model_path}")
        if args.eval_episodes > 0:
            dynamic = "Dynamic" in args.env
            episodes = None if dynamic else args.eval_episodes
            steps = None
            for spec, name in ((f"{args.algo}:{model_path}", "eval.json"), ("open-loop", "eval_open_loop.json")):
                res = _evaluate_spec(spec, args.env, env_kwargs, episodes, steps, 20, args.seed + 10_000, True,
                                     not args.no_progress, os.path.join(args.logdir, name))
                print(res)
        return 0

    result = _evaluate_spec(f"{args.algo}:{args.checkpoint}", args.env, env_kwargs, args.episodes, args.steps,
                            args.discard, args.seed, not args.stochastic, not args.no_progress, args.json)
    print(result)
    print(json.dumps(result.summary(), indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
