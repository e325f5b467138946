"""Speed of the PO4NCPA agent: policy latency and the cost of one training episode.

    python benchmarks/agent_speed.py                       # paper configuration, 1 torch thread
    python benchmarks/agent_speed.py --threads 2 --episodes 10
    python benchmarks/agent_speed.py --checkpoint benchmarks/data/po4ncpa_static_si.pt
    python benchmarks/agent_speed.py --preset cpu-30min --set dyn_gate_channels=4
    python benchmarks/agent_speed.py --preset optics      # the optics-structured model
    python benchmarks/agent_speed.py --controllers        # the tracked-state controllers
    python benchmarks/agent_speed.py --controllers --compare-estimators --match DynamicSI

Prints one table:

- policy inference latency at batch 1 (median over many calls), both the raw network and the
  full ``predict`` (numpy in, numpy out);
- the dynamics ensemble forward at batch 64: one batched computation (grouped convolutions and
  batched GEMMs) against a Python loop over the members (the optics model: its render);
- one training episode of Algorithm 1 split into env (20 steps), dynamics and policy Adam steps
  (8 and 5 through H in [2, 7] imagined steps in the paper's configuration), averaged over
  ``--episodes``.

With ``--controllers``, one table of the tracked-state controllers instead (each latent-state
policy of the manifest, ``benchmarks/data/models.toml``, and the state feedback with the
frozen-flow forecast on each dynamic env):
the per-frame compute of ``predict`` (median and p99 over ``--steps`` frames after the first 20,
one env, seed ``--seed``) and each stage's share of it (``TrackedController.stage_seconds``:
the tracked fit, the sign candidates' comparison, the forecast, the control law; "other" is the
rest: the first fit after the probes, the probes and the bookkeeping). ``--compare-estimators``
adds, for each controller on the linearised fit, a row with the exact Gauss-Newton fit it
replaces and the ratio of the medians.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import numpy as np
import torch

from benchmarks.config_args import add_config_arguments, config_from_args


def _median_ms(fn, calls: int, warmup: int = 50) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="NCPA-StaticSI-v0")
    parser.add_argument("--threads", type=int, default=1, help="torch threads")
    parser.add_argument("--episodes", type=int, default=5, help="training episodes to time")
    parser.add_argument("--calls", type=int, default=2000, help="policy calls for the latency")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--checkpoint", help="time this agent's networks instead of fresh ones")
    parser.add_argument("--controllers", action="store_true",
                        help="time the tracked-state controllers (one table) instead")
    parser.add_argument("--steps", type=int, default=300, help="--controllers: frames per controller")
    parser.add_argument("--seed", type=int, default=7, help="--controllers: the env's seed")
    parser.add_argument("--match", default="", metavar="TEXT",
                        help="--controllers: only those whose name or env id contains TEXT")
    parser.add_argument("--compare-estimators", action="store_true",
                        help="--controllers: also run those on the linearised fit with Gauss-Newton")
    add_config_arguments(parser)
    args = parser.parse_args(argv)
    if args.controllers:
        if args.steps < 40:
            parser.error("--steps must be >= 40 (the first 20 frames are not timed)")
        torch.set_num_threads(args.threads)
        return controller_table(args.steps, args.seed, args.compare_estimators, args.match)

    import gymnasium as gym
    import ncpa_gym  # noqa: F401

    from po4ncpa_agent import PO4NCPA

    if args.checkpoint and args.set:
        parser.error("--set applies to fresh agents; a --checkpoint brings its own config")
    cfg = None if args.checkpoint else config_from_args(parser, args, device=args.device,
                                                        num_threads=args.threads)
    torch.set_num_threads(args.threads)
    env = gym.make(args.env)
    if args.checkpoint:
        agent = PO4NCPA.load(args.checkpoint, env=env, device=args.device, verbose=0)
        agent.config = agent.config.replace(num_threads=args.threads)
    else:
        agent = PO4NCPA(env, cfg, verbose=0)
    cfg = agent.config
    rows: list[tuple[str, str]] = []

    # ---- policy latency, batch 1
    obs, _ = env.reset(seed=0)
    images = torch.from_numpy(obs["images"][None]).to(agent.device)
    prev = torch.from_numpy(obs["prev_action"][None]).to(agent.device)

    def raw():
        with torch.inference_mode():
            agent.policy(images, prev)

    rows.append(("policy forward, batch 1 (median)", f"{_median_ms(raw, args.calls):.3f} ms"))
    rows.append(("predict(obs), batch 1 (median)",
                 f"{_median_ms(lambda: agent.predict(obs), args.calls):.3f} ms"))

    # ---- ensemble forward, batch 64: batched vs loop
    B = cfg.batch_size
    x = images.expand(B, -1, -1, -1).contiguous()
    a = prev.expand(B, -1).contiguous()
    if agent.optics:  # the model renders a known state; fitting the state is per episode
        z = torch.zeros(B, agent.dynamics.n_latent, device=agent.device)
        with torch.no_grad():
            t_r = _median_ms(lambda: agent.dynamics.render(z + agent.dynamics.pad(a)), 30, 5)
        rows.append((f"optics model render, batch {B}", f"{t_r:.2f} ms"))
    else:
        with torch.no_grad():
            t_b = _median_ms(lambda: agent.dynamics(x, a, a), 30, 5)
            t_l = _median_ms(lambda: agent.dynamics.forward_loop(x, a, a), 30, 5)
        rows.append((f"ensemble ({cfg.ensemble_size}) forward, batch {B}: batched",
                     f"{t_b:.2f} ms"))
        rows.append((f"ensemble ({cfg.ensemble_size}) forward, batch {B}: member loop",
                     f"{t_l:.2f} ms"))

    # ---- one training episode: env / dynamics / policy
    if len(agent.buffer) < B:
        agent.config = cfg.replace(warmup_episodes=agent.num_episodes + 3)
        agent.learn(3, progress_bar=False)  # random-command episodes to fill the buffer
    agent.config = cfg.replace(warmup_episodes=0)
    before = dict(agent.timings)
    n0 = agent.num_episodes
    agent.learn(args.episodes, progress_bar=False)
    n = agent.num_episodes - n0
    per = {k: (agent.timings[k] - before[k]) / n for k in before}
    total = sum(per.values())
    steps = agent.env.spec.max_episode_steps if agent.env.spec else "?"
    rows.append((f"training episode: env ({steps} steps)", f"{per['env'] * 1e3:.0f} ms"))
    what_dyn = (f"state fit of {cfg.optics_fit_frames} frames + {cfg.dynamics_iterations} "
                "refinement steps" if agent.optics else f"{cfg.dynamics_iterations} steps")
    rows.append((f"training episode: dynamics ({what_dyn})", f"{per['dynamics'] * 1e3:.0f} ms"))
    rows.append((f"training episode: policy ({cfg.policy_iterations} steps, "
                 f"H in [{cfg.horizon_min}, {cfg.horizon_max}])", f"{per['policy'] * 1e3:.0f} ms"))
    if cfg.policy_iterations:
        rows.append(("one policy step (mean)",
                     f"{per['policy'] * 1e3 / cfg.policy_iterations:.0f} ms"))
    rows.append(("training episode: total", f"{total * 1e3:.0f} ms"))
    rows.append(("training episodes per 30 min (this machine)", f"{1800 / total:.0f}"))

    width = max(len(r[0]) for r in rows)
    what = args.checkpoint or f"preset {args.preset}" + "".join(f", {c}" for c in args.set)
    print(f"PO4NCPA speed ({what}) on {platform.processor() or platform.machine()}, torch "
          f"{torch.__version__}, {args.threads} thread(s), device {agent.device}")
    print(f"{'what':<{width}}  value")
    print(f"{'-' * width}  {'-' * 10}")
    for name, value in rows:
        print(f"{name:<{width}}  {value}")
    return 0


def _controllers() -> list[tuple[str, str, dict, object]]:
    """(label, env id, env kwargs, factory of the controller given the env and estimator options)
    of every tracked controller of the manifest (``benchmarks/data/models.toml``; labelled by file
    stem, on the env its entry names) and of ``optics-feedback`` on each dynamic env."""
    import dataclasses
    from pathlib import Path

    from benchmarks.manifest import load_manifest
    from po4ncpa_agent.controller import TrackedController, optics_feedback, read_checkpoint
    from po4ncpa_agent.tracked_config import TrackedConfig

    out = []
    for env_id in ("NCPA-DynamicSI-v0", "NCPA-DynamicPC-v0", "NCPA-DynamicVVC-v0"):
        out.append(("optics-feedback", env_id, {}, lambda env, **kw: optics_feedback(env, **kw)))
    for model in load_manifest().find(kind="po4ncpa-tracked"):
        data = read_checkpoint(model.path)

        def factory(env, data=data, **kw):
            controller = TrackedController.from_checkpoint(data)
            if not kw:
                return controller
            config = TrackedConfig.from_dict(data["config"])  # a variant of its estimator
            estimator = dataclasses.replace(config.estimator, iterations=None, prior_weight=None,
                                            twin_frames=None, **kw)
            return TrackedController(controller.model, dataclasses.replace(config, estimator=estimator),
                                     controller.actor, controller.calibration)
        kwargs = {k: v for k, v in model.env_kwargs.items() if k != "max_episode_steps"}
        out.append((Path(model.file).stem, model.env_id, kwargs, factory))
    return out


def _time_controller(controller, env, steps: int, seed: int) -> tuple[np.ndarray, dict]:
    """Seconds of each ``predict`` after the first 20 frames, and the stages' seconds over them."""
    obs, _ = env.reset(seed=seed)
    times = []
    for t in range(steps):
        if t == 20:
            controller.reset_timings()
        t0 = time.perf_counter()
        action, _ = controller.predict(obs)
        times.append(time.perf_counter() - t0)
        obs, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:  # static envs: episodes of 20 steps from fresh screens
            seed += 1
            obs, _ = env.reset(seed=seed)
    return np.array(times[20:]), dict(controller.stage_seconds)


def controller_table(steps: int, seed: int, compare: bool, match: str = "") -> int:
    """Print the per-frame compute of every tracked-state controller (module docstring)."""
    import gymnasium as gym
    import ncpa_gym  # noqa: F401

    from po4ncpa_agent.controller import STAGES

    print(f"Tracked-state controllers: predict per frame on {platform.processor() or platform.machine()},"
          f" torch {torch.__version__}, {torch.get_num_threads()} thread(s); {steps - 20} frames "
          f"after the first 20, seed {seed}")
    head = ("| controller | env | estimator | median ms | p99 ms | "
            + " | ".join(STAGES) + " | other | x median |")
    print(head)
    print("|" + "---|" * (head.count("|") - 1))
    for label, env_id, env_kwargs, factory in _controllers():
        if match not in label and match not in env_id:
            continue
        # dynamic envs: one episode of all the frames; static ones: their 20-step episodes
        env = gym.make(env_id, **env_kwargs,
                       **({"max_episode_steps": steps} if "Dynamic" in env_id else {}))
        own = factory(env)
        fit = own.config.estimator.fit
        variants = [fit] + (["gauss-newton"] if compare and fit != "gauss-newton" else [])
        first = None
        for estimator in variants:
            controller = own if estimator == fit else factory(env, fit=estimator)
            times, stages = _time_controller(controller, env, steps, seed)
            total, median = times.sum(), 1e3 * float(np.median(times))
            first = median if first is None else first
            shares = [100 * stages[k] / total for k in STAGES]
            cells = " | ".join(f"{x:.0f} %" for x in shares)
            print(f"| {label} | {env_id} | {estimator} | {median:.1f} | "
                  f"{1e3 * np.percentile(times, 99):.1f} | {cells} | {100 - sum(shares):.0f} % | "
                  f"x{median / first:.2f} |", flush=True)
        env.close()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
