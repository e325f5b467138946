"""``ncpa-bench robustness``: the agents on benches that are not their model, one bench error at a
time over a grid of magnitudes (``ncpa_gym.bench_errors``), on the same screens.

Every agent is built on each perturbed env as on a real bench: its calibration is the nominal
design's (``BenchCalibration.from_env`` / ``OpticsDynamics.from_env``); a learned policy is the
one trained on the error-free env. The metric is the env's own (Strehl for SI, coronagraphic light
for PC and VVC), summarised as ``compare`` does under the env's protocol.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from benchmarks.agents import AGENT_SPECS_HELP, agent_labels, default_agents, parse_agent_specs
from benchmarks.cli_common import CLIError, _add_run_options, _check_env, _Formatter, _log, _make_outdir, \
    _parse_env_kwargs, _report, _run_header, _set_threads, _wrap, _write_json
from benchmarks.experiments import _stroke

__all__ = ["GRIDS", "cmd_robustness", "add_parser", "robustness_table"]

#: error -> (default grid, unit); a pair-valued error (a shift, an offset) is moved along x by each value
GRIDS: dict[str, tuple[tuple[float, ...], str]] = {
    "dm_gain_error": ((0.0, 0.02, 0.05, 0.1, 0.2), "fraction"),
    "dm_mode_gain_rms": ((0.0, 0.02, 0.05, 0.1, 0.2), "fraction"),
    "dm_shift": ((0.0, 0.01, 0.02, 0.05), "fraction of the pupil, along x"),
    "dm_rotation": ((0.0, 1.0, 2.0, 5.0), "degrees"),
    "dm_magnification": ((0.0, 0.01, 0.02, 0.05), "fraction"),
    "plate_scale_error": ((0.0, 0.01, 0.02, 0.05), "fraction"),
    "read_noise": ((0.0, 1e2, 1e3, 1e4), "photo-electrons RMS"),
    "flat_field_rms": ((0.0, 0.005, 0.01, 0.02), "fraction"),
    "vortex_offset": ((0.0, 0.05, 0.1, 0.2), "lambda/D, along x"),
    "lyot_offset": ((0.0, 0.005, 0.01, 0.02), "fraction of the pupil grid, along x"),
    "bandwidth": ((0.0, 0.05, 0.1, 0.2), "fraction of the wavelength"),
    "extra_delay": ((0.0, 1.0, 2.0), "frames"),
}
PAIRS = ("dm_shift", "vortex_offset", "lyot_offset")


def error_keywords(error: str, value: float) -> dict:
    """The env keywords of ``error`` at ``value`` (x only for a pair; an integer delay)."""
    if error in PAIRS:
        return {error: (float(value), 0.0)}
    if error == "extra_delay":
        if float(value) != int(value):
            raise CLIError(f"extra_delay counts frames: whole numbers only, got {value:g}")
        return {error: int(value)}
    return {error: float(value)}


def _metric(env_id: str) -> tuple[str, str]:
    """(EvaluationResult attribute, label) of the env's main metric."""
    if env_id.split("-")[1].endswith("SI"):
        return "strehl_mean", "Strehl (%)"
    return "coronagraphic_light_mean", "coronagraphic light (%)"


def robustness_table(error: str, values, by_agent, env_id: str) -> str:
    """Markdown: one row per agent, one column per magnitude, the metric (%), the residual RMS and
    the summary frames (static: episodes) with the DM at its stroke limit."""
    attr, label = _metric(env_id)
    head = " | ".join(f"{error} = {v:g}" for v in values)
    first = next(iter(by_agent.values()))[0]
    stroke = "episodes" if first.protocol == "static" else "frames"
    lines = [f"| agent: {label} / residual RMS median (nm) / {stroke} at DM stroke | {head} |",
             "|---|" + "---:|" * len(values)]
    for agent, results in by_agent.items():
        cells = [f"{100 * getattr(r, attr):.4g} / {r.residual_rms_nm_median:.1f} / {_stroke(r)}"
                 for r in results]
        lines.append(f"| {agent} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def cmd_robustness(args) -> int:
    from benchmarks import figures
    from benchmarks.cli_compare import run_comparison

    env_id = args.env
    _check_env(env_id)
    if args.error not in GRIDS:
        raise CLIError(f"unknown bench error {args.error!r}; one of {', '.join(GRIDS)}")
    if args.values:
        try:
            values = tuple(float(v) for v in args.values.split(",") if v.strip())
        except ValueError:
            raise CLIError(f"--values needs comma-separated numbers, got {args.values!r}") from None
    else:
        values = GRIDS[args.error][0]
    if not values:
        raise CLIError("--values is empty")
    base = _parse_env_kwargs(args.set)
    specs = parse_agent_specs(args.agents) if args.agents else default_agents(env_id) + ["optics-feedback"]
    labels = agent_labels(specs)
    _set_threads(args.threads)
    outdir = Path(args.out or f"results/robustness_{args.error}")
    _make_outdir(outdir)
    t0 = time.perf_counter()
    by_agent = {label: [] for label in labels}
    runs = []
    for k, value in enumerate(values):
        env_kwargs = {**base, **error_keywords(args.error, value)}
        _log(f"ncpa-bench: {args.error} = {value:g} ({k + 1}/{len(values)})")
        results, _ = run_comparison(env_id, specs, env_kwargs=env_kwargs, episodes=args.episodes, steps=args.steps,
                                    seed=args.seed, discard=args.discard, progress=not args.no_progress,
                                    labels=labels)
        runs.append({"value": value, "env_kwargs": env_kwargs, "agents": {r.agent: r.to_dict() for r in results}})
        for r in results:
            by_agent[r.agent].append(r)
    attr, metric_label = _metric(env_id)
    unit = GRIDS[args.error][1]
    figs = {}
    if not args.no_figures:
        path = figures.plot_robustness(values, by_agent, str(outdir / f"robustness_{args.error}.png"), args.error,
                                       unit, attr, metric_label)
        figs["robustness"] = os.path.relpath(path, outdir)
    wall = time.perf_counter() - t0
    data = _run_header("robustness", args.argv, env_id, base, by_agent[labels[0]], wall, None)
    data["robustness"] = {"error": args.error, "unit": unit, "values": list(values), "metric": attr,
                          "by_agent": {a: [getattr(r, attr) for r in rs] for a, rs in by_agent.items()},
                          "residual_rms_nm_median": {a: [r.residual_rms_nm_median for r in rs]
                                                     for a, rs in by_agent.items()}}
    data["figures"] = figs
    data["runs"] = runs
    _write_json(outdir / "results.json", data)
    table = robustness_table(args.error, values, by_agent, env_id)
    first = by_agent[labels[0]][0]
    grid = ", ".join(f"{v:g}" for v in values)
    lines = [f"{env_id} with {base or 'the default physics'}; {args.error} ({unit}) over {grid}; "
             f"{first.protocol} protocol, {first.n_episodes} episode(s) x {first.n_steps} steps per value, seed "
             f"{first.seed} (the same screens at every value).",
             f"Agents (calibrated from the nominal design): {', '.join(specs)}. Total wall time {wall:.1f} s."]
    title = f"robustness of {env_id} to {args.error}"
    _report(outdir, title, lines, table, figs)
    return 0


def add_parser(sub) -> None:
    grids = "\n".join(f"  {name:18s} {', '.join(f'{v:g}' for v in grid)} ({unit})"
                      for name, (grid, unit) in GRIDS.items())
    p = sub.add_parser(
        "robustness", formatter_class=_Formatter,
        help="agents on benches that differ from their model, one bench error over a grid",
        description=_wrap(
            "For one bench error (an env keyword of ncpa_gym.BenchErrors) and a grid of its magnitudes, "
            "run the agents on the same screens under the env's protocol, each calibrated from the "
            "nominal design, and write OUT/results.json (every run, and the metric per agent and "
            "magnitude), OUT/summary.md (the table printed here) and OUT/robustness_ERROR.png.",
            f"  default grids:\n{grids}",
            "  ncpa-bench robustness --env NCPA-StaticSI-v0 --error dm_gain_error --episodes 50\n"
            "  ncpa-bench robustness --env NCPA-StaticPC-v0 --error bandwidth --values 0,0.1,0.2 "
            "--agents fitting,efc,optics-feedback"))
    p.add_argument("--env", default="NCPA-StaticSI-v0", metavar="ID", help="env id (default NCPA-StaticSI-v0)")
    p.add_argument("--error", required=True, metavar="NAME", help=f"the bench error to vary: {', '.join(GRIDS)}")
    p.add_argument("--values", default=None, metavar="LIST",
                   help="its magnitudes, comma-separated (default: the grid above)")
    p.add_argument("--agents", default=None, metavar="LIST",
                   help=f"comma-separated agent specs: {AGENT_SPECS_HELP} (default: compare's agents of the env "
                        "and optics-feedback)")
    _add_run_options(p, None)
    p.set_defaults(func=cmd_robustness)
