"""``ncpa-bench compare`` and ``ncpa-bench paper``: agents side by side on one env, and the
paper's experiments (including the r0 sweep) under their protocols."""

from __future__ import annotations

import os
import time
import warnings
from pathlib import Path
from typing import Optional, Sequence

from benchmarks.agents import AGENT_SPECS_HELP, agent_labels, build_agent, default_agents, \
    parse_agent_specs, r0_sweep_agents, shipped_models
from benchmarks.cli_common import DEFAULT_ENV, DEFAULT_OUT, CLIError, _add_run_options, _check_env, \
    _figures, _Formatter, _listify, _log, _make_env, _make_outdir, _paper_json, \
    _parse_env_kwargs, _report, _run_header, _set_threads, _wrap, _write_json

__all__ = ["run_comparison", "cmd_compare", "cmd_paper", "add_parser"]


# ---------------------------------------------------------------------------- running
def _protocol_sizes(dynamic: bool, episodes: Optional[int], steps: Optional[int]) -> tuple[Optional[int], Optional[int]]:
    """(n_episodes, n_steps) for evaluate; the paper's protocol where not overridden."""
    if dynamic:
        if episodes not in (None, 1):
            raise CLIError("the dynamic protocol runs one long episode: use --steps N, not --episodes")
        return None, (5000 if steps is None else steps)
    return (500 if episodes is None else episodes), steps


def run_comparison(env_id: str, specs: Sequence[str], *, env_kwargs: Optional[dict] = None,
                   episodes: Optional[int] = None, steps: Optional[int] = None, seed: int = 0,
                   discard: int = 20, progress: bool = True, labels: Optional[Sequence[str]] = None):
    """Evaluate every agent on its own instance of ``env_id`` (same seeds, same screens).

    Returns ``(results, env_info)``; ``env_info`` has the env's ``ideal_image``,
    ``focal_grid_lambda_d``, ``config`` and whether it is dynamic (for the figures).
    """
    from ncpa_gym.evaluation import evaluate, is_dynamic

    env_kwargs = dict(env_kwargs or {})
    labels = list(labels) if labels is not None else agent_labels(specs)
    dynamic = "Dynamic" in env_id
    n_episodes, n_steps = _protocol_sizes(dynamic, episodes, steps)
    if n_episodes is not None and n_episodes < 1 or n_steps is not None and n_steps < 1:
        raise CLIError("--episodes and --steps must be >= 1")
    if dynamic:
        discard = min(discard, max(n_steps - 1, 0))
    results, env_info = [], {}
    outer = None
    if progress and len(specs) > 1:
        from tqdm.auto import tqdm

        outer = tqdm(total=len(specs), desc=f"agents on {env_id}", unit="agent", leave=False,
                     disable=None)  # None: no bar when stderr is not a terminal (a log)
    try:
        for spec, label in zip(specs, labels):
            if outer is not None:
                outer.set_postfix_str(label)
            env = _make_env(env_id, env_kwargs, n_steps)
            dynamic = is_dynamic(env)
            if not env_info:
                u = env.unwrapped
                cfg = getattr(u, "config", None)
                env_info = {
                    "ideal_image": getattr(u, "ideal_image", None),
                    "focal_grid_lambda_d": getattr(u, "focal_grid_lambda_d", None),
                    "config": cfg.to_dict() if hasattr(cfg, "to_dict") else None,
                    "dynamic": dynamic,
                }
            agent = build_agent(spec, env, env_id)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", UserWarning)
                res = evaluate(agent, env, n_episodes=n_episodes, n_steps=n_steps, seed=seed,
                               discard=discard, progress=progress, agent_name=label)
            env.close()
            res.metadata["spec"] = spec
            results.append(res)
            if outer is not None:
                outer.update(1)
                outer.write(str(res))
            elif progress:
                _log(str(res))
    finally:
        if outer is not None:
            outer.close()
    return results, env_info


def _compare_and_write(command: str, argv, env_id, env_kwargs, specs, args, outdir: Path, experiment=None):
    from benchmarks.experiments import comparison_table

    _make_outdir(outdir)
    t0 = time.perf_counter()
    results, env_info = run_comparison(env_id, specs, env_kwargs=env_kwargs, episodes=args.episodes,
                                       steps=args.steps, seed=args.seed, discard=args.discard,
                                       progress=not args.no_progress)
    figs = {} if args.no_figures else _figures(results, env_info, outdir)
    wall = time.perf_counter() - t0
    data = _run_header(command, argv, env_id, env_kwargs, results, wall, experiment)
    data["env_config"] = env_info.get("config")
    data["focal_grid_lambda_d"] = _listify(env_info.get("focal_grid_lambda_d"))
    data["ideal_image"] = _listify(env_info.get("ideal_image"))
    data["paper_reference"] = _paper_json(experiment)
    data["figures"] = figs
    data["agents"] = {r.agent: r.to_dict() for r in results}
    _write_json(outdir / "results.json", data)
    table = comparison_table(results, experiment)
    r = results[0]
    run = (f"{r.protocol} protocol, {r.n_episodes} episode(s) x {r.n_steps} steps, seed {r.seed}"
           + (f", summaries over frames {r.discard}-{r.n_steps}" if r.protocol == "dynamic"
              else ", summaries at the last step of each episode"))
    kw = f" with {env_kwargs}" if env_kwargs else ""
    title = (f"{experiment.name}: {experiment.description}" if experiment is not None
             else f"{env_id}: comparison")
    lines = [f"{env_id}{kw}; {run}.", f"Agents: {', '.join(specs)}. Total wall time {wall:.1f} s."]
    lines.append("Strehl and coronagraphic light: mean over the summary frames; residual RMS: median"
                 + ("; best / median / worst: the last step of the episodes ranked by last-step reward."
                    if r.protocol == "static" else "."))
    lines.append(("Episodes at DM stroke: episodes whose last frame has" if r.protocol == "static"
                  else "Frames at DM stroke: summary frames with") + " the DM command of at least one "
                 "mode at its stroke limit z_max (3 std of that mode's NCPA); there even the fitting "
                 "oracle leaves a residual.")
    if experiment is not None:
        lines.append("Paper columns: the paper's numbers (docs/env_contract.md) for that kind of agent; "
                     "'-' where the paper gives none.")
    _report(outdir, title, lines, table, figs)
    return 0


# ---------------------------------------------------------------------------- subcommands
def cmd_compare(args) -> int:
    env_id = args.env or DEFAULT_ENV
    env_kwargs = _parse_env_kwargs(args.set)
    specs = parse_agent_specs(args.agents) if args.agents else default_agents(env_id)
    if args.episodes is not None and args.episodes < 1 or args.steps is not None and args.steps < 1:
        raise CLIError("--episodes and --steps must be >= 1")
    _set_threads(args.threads)
    _check_env(env_id)
    if not args.agents and not shipped_models(env_id):
        _log(f"ncpa-bench: note: the manifest ships no PO4NCPA controller for {env_id} "
             "(`ncpa-bench models`); comparing the references and the classical controller only")
    return _compare_and_write("compare", args.argv, env_id, env_kwargs, specs, args, Path(args.out))


def cmd_paper(args) -> int:
    from benchmarks.experiments import EXPERIMENTS

    exp = EXPERIMENTS[args.experiment]
    if args.po4ncpa and not os.path.isfile(args.po4ncpa):
        raise CLIError(f"checkpoint file not found: {args.po4ncpa!r} (--po4ncpa)")
    specs = (parse_agent_specs(args.agents) if args.agents
             else default_agents(exp.env_id, args.po4ncpa, shipped=not exp.env_kwargs))
    if args.agents and args.po4ncpa:
        specs.append(f"po4ncpa:{args.po4ncpa}")
    if args.episodes is not None and args.episodes < 1 or args.steps is not None and args.steps < 1:
        raise CLIError("--episodes and --steps must be >= 1")
    env_kwargs = dict(exp.env_kwargs)
    env_kwargs.update(_parse_env_kwargs(args.set))
    _set_threads(args.threads)
    _check_env(exp.env_id)
    out = Path(args.out) if args.out else Path(DEFAULT_OUT) / exp.name
    if exp.metric == "r0_sweep":
        return _r0_sweep(args, exp, specs, env_kwargs, out)
    return _compare_and_write("paper", args.argv, exp.env_id, env_kwargs, specs, args, out, exp)


def _r0_sweep(args, exp, specs, env_kwargs, outdir: Path) -> int:
    from benchmarks import figures
    from benchmarks.experiments import PAPER_R0_RMS_NM, R0_SWEEP, sweep_table

    try:
        values = R0_SWEEP if not args.r0 else tuple(float(v) for v in args.r0.split(",") if v.strip())
    except ValueError:
        raise CLIError(f"--r0 needs comma-separated numbers in m (e.g. 95,30,20), got {args.r0!r}") from None
    if not values or any(v <= 0 for v in values):
        raise CLIError(f"--r0 needs positive values in m, got {args.r0!r}")
    _make_outdir(outdir)
    labels = agent_labels(specs)
    shipped = not args.agents and not args.po4ncpa  # the shipped per-r0 policies, where there are
    extra = {r0: r0_sweep_agents(r0) if shipped else {} for r0 in values}
    t0 = time.perf_counter()
    runs = []
    by_agent = {lab: [None] * len(values) for lab in labels + [lab for r0 in values for lab in extra[r0]]}
    for k, r0 in enumerate(values):
        kw = dict(env_kwargs, r0=r0)
        _log(f"ncpa-bench: r0 = {r0:g} m ({k + 1}/{len(values)})")
        results, env_info = run_comparison(exp.env_id, specs + list(extra[r0].values()), env_kwargs=kw,
                                           episodes=args.episodes, steps=args.steps, seed=args.seed,
                                           discard=args.discard, progress=not args.no_progress,
                                           labels=labels + list(extra[r0]))
        figs = {}
        if not args.no_figures:
            sub = outdir / f"r0_{r0:g}m"
            figs = {n: os.path.relpath(os.path.join(sub, p), outdir)
                    for n, p in _figures(results, env_info, sub).items()}
        runs.append({"r0": r0, "env_kwargs": kw, "figures": figs,
                     "focal_grid_lambda_d": _listify(env_info.get("focal_grid_lambda_d")),
                     "ideal_image": _listify(env_info.get("ideal_image")),
                     "agents": {r.agent: r.to_dict() for r in results}})
        for r in results:
            by_agent[r.agent][k] = r
    paper = dict(zip(R0_SWEEP, PAPER_R0_RMS_NM))
    paper_rms = [paper.get(v, float("nan")) for v in values]
    figs = {}
    if not args.no_figures:
        p = figures.plot_sweep(values, by_agent, str(outdir / "strehl_vs_r0.png"),
                               paper_rms=paper_rms if all(v in paper for v in values) else None)
        figs["strehl_vs_r0"] = os.path.relpath(p, outdir)
    wall = time.perf_counter() - t0
    first = by_agent[labels[0]]
    data = _run_header("paper", args.argv, exp.env_id, env_kwargs, first, wall, exp)
    data["paper_reference"] = _paper_json(exp)
    data["sweep"] = {"parameter": "r0", "unit": "m", "values": list(values),
                     "paper_rms_nm_median": [paper.get(v) for v in values]}
    data["figures"] = figs
    data["runs"] = runs
    _write_json(outdir / "results.json", data)
    table = sweep_table(values, by_agent, paper)
    r = first[0]
    shipped_specs = sorted({spec for r0 in values for spec in extra[r0].values()})
    lines = [f"{exp.env_id} with {env_kwargs}; {r.protocol} protocol, {r.n_episodes} episode(s) x "
             f"{r.n_steps} steps per r0, seed {r.seed}.",
             f"Agents: {', '.join(specs + shipped_specs)}. Total wall time {wall:.1f} s.",
             "Paper: median residual RMS 520 / 1336 / 1902 / 2412 / 3377 nm at r0 = 95 / 30 / 20 / 15 / 10 m "
             "(the NCPA itself: compare with open loop); the paper's training converged down to r0 = 20 m."]
    all_figs = dict(figs)
    for run in runs:
        for n, p in run["figures"].items():
            all_figs[f"r0={run['r0']:g} m/{n}"] = p
    _report(outdir, f"r0-sweep: {exp.description}", lines, table, all_figs)
    return 0


# ---------------------------------------------------------------------------- parser
def add_parser(sub) -> None:
    """The ``compare`` and ``paper`` subcommands."""
    from benchmarks.experiments import EXPERIMENTS

    ref_list = AGENT_SPECS_HELP
    p = sub.add_parser(
        "compare", formatter_class=_Formatter, help="run agents side by side on one env (the default job)",
        description=_wrap(
            "Run each agent under the env's protocol (static: episodes of 20 steps from fresh "
            "screens; dynamic: one long episode) with ncpa_gym.evaluation.evaluate, then write "
            "OUT/results.json, OUT/summary.md (the table printed here) and the figures "
            "traces.png, long_exposure.png, contrast.png, modal_rms.png.",
            f"Without --env/--agents (the default job): {DEFAULT_ENV} with open-loop, fitting, "
            "fitting-delay, fast-and-furious and the PO4NCPA controllers the manifest ships for it "
            "(benchmarks/data/models.toml, `ncpa-bench models`), 500 episodes (the paper's protocol).",
            "  ncpa-bench compare\n"
            "  ncpa-bench compare --env NCPA-StaticPC-v0 --agents open-loop,fitting,po4ncpa:ckpt.pt --episodes 50\n"
            "  ncpa-bench compare --env NCPA-DynamicSI-v0 --set r0=30 --steps 1000 --out results/r0_30"))
    p.add_argument("--env", default=None, metavar="ID", help=f"env id (default {DEFAULT_ENV}); see `ncpa-bench envs`")
    p.add_argument("--agents", default=None, metavar="LIST",
                   help=f"comma-separated agent specs: {ref_list} (default: the references, the classical "
                        "controller and the PO4NCPA controllers the manifest ships for the env)")
    _add_run_options(p, DEFAULT_OUT)
    p.set_defaults(func=cmd_compare)

    lines = "\n".join(f"  {k:11s} {e.env_id}: {e.description}" for k, e in EXPERIMENTS.items())
    p = sub.add_parser(
        "paper", formatter_class=_Formatter, help="one of the paper's experiments, with its protocol",
        description=_wrap(
            "Run one of the paper's experiments under its protocol (static: 500 episodes of 20 "
            "steps; dynamic: one 5000-step episode) and print the paper's numbers (docs/env_contract.md) "
            "beside the measured ones. --episodes / --steps shorten the run.",
            f"  experiments:\n{lines}",
            "  ncpa-bench paper static-si --po4ncpa benchmarks/data/po4ncpa_static_si.pt\n"
            "  ncpa-bench paper r0-sweep --steps 500"))
    p.add_argument("experiment", choices=list(EXPERIMENTS), metavar="EXPERIMENT",
                   help=f"one of {', '.join(EXPERIMENTS)}")
    p.add_argument("--agents", default=None, metavar="LIST",
                   help=f"comma-separated agent specs ({ref_list}); default: the references, the classical "
                        "controller and the manifest's controllers for the experiment (the paper's agent, "
                        "replaced by --po4ncpa PATH if given, and the best PO4NCPA controller; r0-sweep: "
                        "those shipped for each r0; `ncpa-bench models`)")
    p.add_argument("--po4ncpa", default=None, metavar="PATH", help="a PO4NCPA checkpoint to add to the agents")
    p.add_argument("--r0", default=None, metavar="LIST", help="r0-sweep only: r0 values in m (default 95,30,20,15,10)")
    _add_run_options(p, None)
    p.set_defaults(func=cmd_paper)
