"""Measure the three references on the paper's five cases (docs/env_contract.md, "The paper's numbers") and tabulate them.

    python -m baselines.paper_references --outdir runs/refs [--static-episodes 500] [--dynamic-steps 5000]

Writes one ``EvaluationResult`` JSON per (case, reference) into ``outdir`` and prints a Markdown
table beside the paper's numbers. Cases: static SI (Strehl), static PC (coronagraphic light),
dynamic SI (Strehl), dynamic PC (coronagraphic light), dynamic ELT + VVC + noise (raw residual
contrast gain of each reference over open loop at 1.5 lambda/D and averaged over 1.6-3 lambda/D).
"""

from __future__ import annotations

import argparse
import os
from typing import Optional, Sequence

import numpy as np

from baselines.evaluation import EvaluationResult, evaluate, make_eval_env
from baselines.references import make_agent

REFERENCES = ("open-loop", "fitting", "fitting-delay")
CASES = (
    ("NCPA-StaticSI-v0", "strehl"),
    ("NCPA-StaticPC-v0", "coronagraphic_light"),
    ("NCPA-DynamicSI-v0", "strehl"),
    ("NCPA-DynamicPC-v0", "coronagraphic_light"),
    ("NCPA-DynamicVVC-v0", "contrast_gain"),
)
#: the paper's numbers, Sect. 5 (None: not given)
PAPER = {
    ("NCPA-StaticSI-v0", "open-loop"): "95.6 %", ("NCPA-StaticSI-v0", "fitting"): "99.6 %",
    ("NCPA-StaticPC-v0", "fitting"): "0.104 %",
    ("NCPA-DynamicSI-v0", "open-loop"): "95.4 %", ("NCPA-DynamicSI-v0", "fitting-delay"): "99.6 %",
    ("NCPA-DynamicPC-v0", "open-loop"): "2.75 %", ("NCPA-DynamicPC-v0", "fitting"): "0.104 %",
    ("NCPA-DynamicPC-v0", "fitting-delay"): "0.257 %",
    ("NCPA-DynamicVVC-v0", "open-loop"): "1",
}


def contrast_gain(result: EvaluationResult, open_loop: EvaluationResult) -> tuple[float, float]:
    """Open-loop / result raw residual contrast at 1.5 lambda/D and mean ratio over 1.6-3 lambda/D."""
    sep = np.asarray(result.separation_lambda_d)
    ref = np.asarray(open_loop.contrast_residual)
    cur = np.asarray(result.contrast_residual)
    at = float(np.interp(1.5, sep, ref) / np.interp(1.5, sep, cur))
    band = (sep >= 1.6) & (sep <= 3.0)
    return at, float(np.mean(ref[band] / cur[band]))


def run(outdir: str, static_episodes: int = 500, dynamic_steps: int = 5000, seed: int = 0,
        progress: bool = True, cases: Optional[Sequence[str]] = None) -> dict:
    os.makedirs(outdir, exist_ok=True)
    results: dict = {}
    for env_id, _ in CASES:
        if cases and env_id not in cases:
            continue
        dynamic = "Dynamic" in env_id
        for spec in REFERENCES:
            path = os.path.join(outdir, f"{env_id}_{spec}.json")
            if os.path.exists(path):
                results[env_id, spec] = EvaluationResult.from_json(path)
                continue
            env = make_eval_env(env_id, n_steps=dynamic_steps if dynamic else None)
            res = evaluate(make_agent(spec, env), env, n_episodes=None if dynamic else static_episodes,
                           n_steps=dynamic_steps if dynamic else None, seed=seed, progress=progress,
                           agent_name=spec)
            env.close()
            res.to_json(path)
            results[env_id, spec] = res
            print(res, flush=True)
    return results


def table(results: dict) -> str:
    lines = ["| case | reference | measured | paper (SPEC 4) | residual RMS median (total / control space) |",
             "|---|---|---|---|---|"]
    for env_id, metric in CASES:
        for spec in REFERENCES:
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
            paper = PAPER.get((env_id, spec), "-")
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
