"""Measure the three references on the paper's five cases (docs/env_contract.md, "The paper's numbers") and tabulate them.

    python -m benchmarks.paper_references --outdir runs/refs [--static-episodes 500] [--dynamic-steps 5000]

Writes one ``EvaluationResult`` JSON per (case, reference) into ``outdir`` and prints a Markdown
table beside the paper's numbers. Cases: static SI (Strehl), static PC (coronagraphic light),
dynamic SI (Strehl), dynamic PC (coronagraphic light), dynamic ELT + VVC + noise (raw residual
contrast gain of each reference over open loop at 1.5 lambda/D and averaged over 1.6-3 lambda/D).
"""

from __future__ import annotations

import argparse
import os
from typing import Optional, Sequence

from benchmarks.agents import REFERENCE_SPECS
from benchmarks.experiments import EXPERIMENTS, contrast_gain
from benchmarks.registry import make_agent
from ncpa_gym.evaluation import EvaluationResult, evaluate, make_eval_env

#: the five cases: the paper's experiments, the r0 sweep aside
CASES = tuple(exp for exp in EXPERIMENTS.values() if exp.metric != "r0_sweep")


def _paper(exp, spec: str) -> str:
    """The paper's number for reference ``spec`` in experiment ``exp`` (``EXPERIMENTS``), or ``-``."""
    ref = exp.paper.get(spec, {})
    if exp.metric == "contrast_gain":
        return f"{ref['gain_1.5']:g}" if "gain_1.5" in ref else "-"
    return f"{100 * ref[exp.metric]:.3g} %" if exp.metric in ref else "-"


def run(outdir: str, static_episodes: int = 500, dynamic_steps: int = 5000, seed: int = 0,
        progress: bool = True, cases: Optional[Sequence[str]] = None) -> dict:
    os.makedirs(outdir, exist_ok=True)
    results: dict = {}
    for exp in CASES:
        env_id = exp.env_id
        if cases and env_id not in cases:
            continue
        dynamic = exp.dynamic
        for spec in REFERENCE_SPECS:
            path = os.path.join(outdir, f"{env_id}_{spec}.json")
            if os.path.exists(path):
                results[env_id, spec] = EvaluationResult.from_json(path)
                continue
            env = make_eval_env(env_id, n_steps=dynamic_steps if dynamic else None, **exp.env_kwargs)
            res = evaluate(make_agent(spec, env), env, n_episodes=None if dynamic else static_episodes,
                           n_steps=dynamic_steps if dynamic else None, seed=seed, progress=progress,
                           agent_name=spec)
            env.close()
            res.to_json(path)
            results[env_id, spec] = res
            print(res, flush=True)
    return results


def table(results: dict) -> str:
    lines = ["| case | reference | measured | paper | residual RMS median (total / control space) |",
             "|---|---|---|---|---|"]
    for exp in CASES:
        env_id, metric = exp.env_id, exp.metric
        for spec in REFERENCE_SPECS:
            res = results.get((env_id, spec))
            if res is None:
                continue
            if metric == "strehl":
                value = f"Strehl {100 * res.strehl_mean:.2f} %"
            elif metric == "coronagraphic_light":
                value = f"coro. light {100 * res.coronagraphic_light_mean:.3f} %"
            else:
                ol = results[(env_id, "open-loop")]
                g15, g_band = contrast_gain(res, ol)
                value = (f"contrast gain x{g15:.1f} at 1.5 l/D, x{g_band:.1f} at 1.6-3 l/D; "
                         f"coro. light {100 * res.coronagraphic_light_mean:.3f} %; Strehl {100 * res.strehl_mean:.2f} %")
            paper = _paper(exp, spec)
            rms = f"{res.residual_rms_nm_median:.1f} / {res.residual_rms_control_nm_median:.1f} nm"
            lines.append(f"| {env_id} ({res.protocol}, {res.n_episodes} x {res.n_steps}) | {spec} | {value} | {paper} | {rms} |")
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--outdir", default="runs/refs")
    p.add_argument("--static-episodes", type=int, default=500)
    p.add_argument("--dynamic-steps", type=int, default=5000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cases", nargs="*", default=None, help="env ids (default: the five cases)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    results = run(args.outdir, args.static_episodes, args.dynamic_steps, args.seed, not args.no_progress, args.cases)
    print(table(results))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
