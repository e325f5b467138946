"""``ncpa-bench``: put NCPA controllers side by side, the way the paper does.

    ncpa-bench compare                      # the default job: NCPA-StaticSI-v0, references + shipped PO4NCPA
    ncpa-bench compare --env NCPA-DynamicPC-v0 --agents open-loop,fitting-delay,po4ncpa:ckpt.pt --steps 2000
    ncpa-bench paper static-si --po4ncpa ckpt.pt      # one of the paper's experiments, its protocol
    ncpa-bench paper r0-sweep --steps 500             # Strehl versus r0 (quick)
    ncpa-bench speed --quick                          # env and agent throughput, one table
    ncpa-bench envs                                   # the registered envs and their parameters

Every run writes ``OUT/results.json`` (per agent the full :class:`baselines.evaluation.EvaluationResult`),
``OUT/summary.md`` (the table printed on stdout) and PNG figures into ``OUT`` (default ``results/``).
"""

from __future__ import annotations

import argparse
import ast
import contextlib
import datetime as _dt
import io
import json
import os
import platform
import re
import sys
import time
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence

__all__ = ["main", "build_parser", "parse_agent_specs", "default_agents", "shipped_checkpoint",
           "run_comparison", "CLIError"]

DATA_DIR = Path(__file__).resolve().parent / "data"
DEFAULT_ENV = "NCPA-StaticSI-v0"
DEFAULT_OUT = "results"
RESULTS_SCHEMA = "ncpa-bench-results"
RESULTS_SCHEMA_VERSION = 1
REFERENCE_SPECS = ("open-loop", "fitting", "fitting-delay")


class CLIError(Exception):
    """A user error: reported with ``parser.error`` (usage, message, exit status 2), no traceback."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


# ---------------------------------------------------------------------------- agents
def shipped_checkpoint(env_id: str) -> Optional[Path]:
    """The PO4NCPA checkpoint shipped for ``env_id`` (``benchmarks/data/po4ncpa_static_si.pt`` for
    NCPA-StaticSI-v0, ...), or None when the file is not there."""
    m = re.fullmatch(r"NCPA-(Static|Dynamic)(SI|PC|VVC)-v\d+", env_id)
    if not m:
        return None
    path = DATA_DIR / f"po4ncpa_{m.group(1).lower()}_{m.group(2).lower()}.pt"
    return path if path.is_file() else None


def default_agents(env_id: str, po4ncpa: Optional[str] = None) -> list[str]:
    """The references, plus ``po4ncpa:PATH`` (given, else the shipped checkpoint of ``env_id`` if any)."""
    specs = list(REFERENCE_SPECS)
    ckpt = po4ncpa if po4ncpa else shipped_checkpoint(env_id)
    if ckpt:
        specs.append(f"po4ncpa:{_display_path(ckpt)}")
    return specs


def _display_path(path) -> str:
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def parse_agent_specs(text: str | Sequence[str]) -> list[str]:
    """Split and check ``open-loop,fitting,po4ncpa:PATH,...`` without loading anything.

    Raises :class:`CLIError` for an empty list, an unknown agent name, a reference given a path,
    a learned agent given no path, or a checkpoint file that does not exist.
    """
    from baselines.references import AGENT_LOADERS, REFERENCES, agent_names

    items = text.split(",") if isinstance(text, str) else list(text)
    specs = [s.strip() for s in items if s.strip()]
    if not specs:
        raise CLIError("--agents is empty; give a comma-separated list such as open-loop,fitting")
    out = []
    for spec in specs:
        name, sep, path = spec.partition(":")
        key = name.strip().lower().replace("_", "-")
        if key in REFERENCES:
            if sep:
                raise CLIError(f"reference agent {key!r} takes no checkpoint (got {spec!r})")
            out.append(key)
            continue
        algo = key.replace("-", "")
        if algo not in AGENT_LOADERS:
            raise CLIError(f"unknown agent {name!r} (in {spec!r}); known agents: {', '.join(agent_names())}")
        path = path.strip()
        if not sep or not path:
            raise CLIError(f"agent {algo!r} needs a checkpoint: {algo}:PATH (got {spec!r})")
        if not (os.path.isfile(path) or os.path.isfile(path + ".zip")):
            raise CLIError(f"checkpoint file not found: {path!r} (agent {spec!r})")
        out.append(f"{algo}:{path}")
    return out


def agent_labels(specs: Sequence[str]) -> list[str]:
    """Short unique labels for tables and legends: references by name, learned agents as
    ``algo:file-stem`` (``po4ncpa:po4ncpa_static_si``)."""
    labels, seen = [], {}
    for spec in specs:
        name, sep, path = spec.partition(":")
        lab = name if not sep else f"{name}:{Path(path).stem}"
        seen[lab] = seen.get(lab, 0) + 1
        labels.append(lab if seen[lab] == 1 else f"{lab}#{seen[lab]}")
    return labels


def _build_agent(spec: str, env: Any, env_id: str) -> Any:
    from baselines.references import make_agent

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", FutureWarning)
            agent = make_agent(spec, env)
    except FileNotFoundError as exc:
        raise CLIError(f"checkpoint file not found for agent {spec!r}: {_first_line(exc)}") from None
    except (ValueError, ImportError, RuntimeError, KeyError, OSError) as exc:
        raise CLIError(f"cannot load agent {spec!r}: {_first_line(exc)}") from None
    except Exception as exc:  # e.g. a corrupt file (pickle / zip errors)
        raise CLIError(f"cannot load agent {spec!r} (not a valid checkpoint?): "
                       f"{type(exc).__name__}: {_first_line(exc)}") from None
    _check_agent_fits(agent, spec, env, env_id)
    return agent


def _first_line(exc: BaseException, limit: int = 240) -> str:
    text = (str(exc).strip().splitlines() or [""])[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_agent_fits(agent: Any, spec: str, env: Any, env_id: str) -> None:
    """Refuse a learned agent whose spaces do not match the env; warn when it was trained elsewhere."""
    n_act = int(env.action_space.shape[0])
    dim = getattr(agent, "action_dim", None)
    space = getattr(agent, "action_space", None)
    if dim is None and space is not None and getattr(space, "shape", None):
        dim = int(space.shape[0])
    if dim is not None and int(dim) != n_act:
        raise CLIError(f"agent {spec!r} acts on {dim} modes but {env_id} has {n_act}")
    img = getattr(agent, "image_shape", None)
    env_img = tuple(env.observation_space["images"].shape[1:])
    if img is not None and tuple(img) != env_img:
        raise CLIError(f"agent {spec!r} expects {tuple(img)} images but {env_id} gives {env_img}")
    trained_on = getattr(agent, "env_id", None)
    if trained_on and trained_on != env_id:
        _log(f"ncpa-bench: warning: {spec} was trained on {trained_on}, evaluated here on {env_id}")


# ---------------------------------------------------------------------------- envs
def _env_ids() -> tuple[str, ...]:
    import ncpa_gym

    return tuple(ncpa_gym.ENV_IDS)


def _check_env(env_id: str) -> None:
    ids = _env_ids()
    if env_id not in ids:
        raise CLIError(f"unknown env {env_id!r}; registered NCPA envs: {', '.join(ids)}")


def _parse_env_kwargs(items: Optional[Sequence[str]]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for item in items or []:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise CLIError(f"--set expects KEY=VALUE (e.g. r0=30), got {item!r}")
        value = value.strip()
        low = value.lower()
        if low in ("true", "false"):
            parsed: Any = low == "true"
        else:
            try:
                parsed = ast.literal_eval(value)
            except (ValueError, SyntaxError):
                parsed = value
        out[key.strip()] = parsed
    return out


def _make_env(env_id: str, env_kwargs: dict, n_steps: Optional[int]) -> Any:
    from baselines.evaluation import make_eval_env

    try:
        return make_eval_env(env_id, n_steps=n_steps, **env_kwargs)
    except (TypeError, ValueError) as exc:
        raise CLIError(f"cannot make {env_id} with {env_kwargs}: {exc}") from None


def _set_threads(n: Optional[int]) -> None:
    if not n:
        return
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, str(n))
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(n)
    except Exception:  # pragma: no cover - optional
        pass
    try:
        import torch

        torch.set_num_threads(n)
    except Exception:  # pragma: no cover
        pass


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
    from baselines.evaluation import evaluate, is_dynamic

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

        outer = tqdm(total=len(specs), desc=f"agents on {env_id}", unit="agent", leave=False)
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
            agent = _build_agent(spec, env, env_id)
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


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for mod in ("numpy", "torch", "gymnasium", "hcipy", "stable_baselines3", "ncpa_gym"):
        try:
            out[mod] = str(getattr(__import__(mod), "__version__", "?"))
        except Exception:
            pass
    return out


def _run_header(command: str, argv: Sequence[str], env_id: str, env_kwargs: dict, results, wall: float,
                experiment=None) -> dict[str, Any]:
    r0 = results[0]
    return {
        "schema": RESULTS_SCHEMA,
        "schema_version": RESULTS_SCHEMA_VERSION,
        "command": command,
        "experiment": None if experiment is None else experiment.name,
        "argv": list(argv),
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "env_id": env_id,
        "env_kwargs": env_kwargs,
        "protocol": r0.protocol,
        "n_episodes": r0.n_episodes,
        "n_steps": r0.n_steps,
        "discard": r0.discard,
        "seed": r0.seed,
        "wall_time_s": wall,
        "platform": platform.platform(),
        "versions": _versions(),
    }


def _listify(a) -> Optional[list]:
    if a is None:
        return None
    import numpy as np

    return np.asarray(a, dtype=np.float64).tolist()


def _paper_json(experiment) -> Optional[dict]:
    if experiment is None:
        return None

    def conv(v):
        if isinstance(v, dict):
            return {str(k): conv(x) for k, x in v.items()}
        if isinstance(v, (tuple, list)):
            return [conv(x) for x in v]
        return v

    return {"description": experiment.description, "metric": experiment.metric,
            "numbers": conv(dict(experiment.paper)), "source": "SPEC section 4 (the paper, Sect. 5)"}


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False), encoding="utf-8")
    tmp.replace(path)


def _figures(results, env_info, outdir: Path, prefix: str = "") -> dict[str, str]:
    from benchmarks import figures

    paths = figures.plot_all(results, str(outdir), env_info.get("ideal_image"),
                             env_info.get("focal_grid_lambda_d"), prefix=prefix)
    names = ("traces", "long_exposure", "contrast", "modal_rms")
    return {n: os.path.relpath(p, outdir) for n, p in zip(names, paths)}


_FIGURE_TEXT = {
    "traces": "per-step reward, Strehl / coronagraphic light and residual RMS (static: best, median and "
              "worst episode of each agent; dynamic: the long episode)",
    "long_exposure": "long-exposure PSFs (and post-coronagraph images) side by side, log scale, lambda/D axes",
    "contrast": "raw contrast of the long exposure versus separation in lambda/D (log y)",
    "modal_rms": "residual RMS per DM mode (x = Noll index)",
    "strehl_vs_r0": "Strehl and residual RMS versus r0",
}


def _summary_md(title: str, lines: Sequence[str], table: str, figs: dict[str, str]) -> str:
    out = [f"# {title}", ""] + list(lines) + ["", table, ""]
    if figs:
        out.append("## Figures")
        out.append("")
        for name, rel in figs.items():
            out.append(f"- `{rel}`: {_FIGURE_TEXT.get(name.split('/')[-1], name)}")
        out.append("")
        for name, rel in figs.items():
            out.append(f"![{name}]({rel})")
        out.append("")
    return "\n".join(out)


def _make_outdir(outdir: Path) -> None:
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"cannot create the output directory {str(outdir)!r}: {exc}") from None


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
    if experiment is not None:
        lines.append("Paper columns: the paper's numbers (SPEC section 4) for that kind of agent; "
                     "'-' where the paper gives none.")
    (outdir / "summary.md").write_text(_summary_md(title, lines, table, figs), encoding="utf-8")
    print(f"## {title}\n")
    for line in lines:
        print(line)
    print()
    print(table, flush=True)
    print(f"\nresults: {outdir / 'results.json'}, {outdir / 'summary.md'}; figures: "
          f"{', '.join(str(outdir / p) for p in figs.values()) or '(none)'}", flush=True)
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
    if not args.agents and not args.env and shipped_checkpoint(env_id) is None:
        _log(f"ncpa-bench: note: no shipped PO4NCPA checkpoint in {DATA_DIR}; comparing the references only")
    return _compare_and_write("compare", args.argv, env_id, env_kwargs, specs, args, Path(args.out))


def cmd_paper(args) -> int:
    from benchmarks.experiments import EXPERIMENTS

    exp = EXPERIMENTS[args.experiment]
    if args.po4ncpa and not os.path.isfile(args.po4ncpa):
        raise CLIError(f"checkpoint file not found: {args.po4ncpa!r} (--po4ncpa)")
    specs = parse_agent_specs(args.agents) if args.agents else default_agents(exp.env_id, args.po4ncpa)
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
    t0 = time.perf_counter()
    runs, by_agent = [], {lab: [] for lab in labels}
    for k, r0 in enumerate(values):
        kw = dict(env_kwargs, r0=r0)
        _log(f"ncpa-bench: r0 = {r0:g} m ({k + 1}/{len(values)})")
        results, env_info = run_comparison(exp.env_id, specs, env_kwargs=kw, episodes=args.episodes,
                                           steps=args.steps, seed=args.seed, discard=args.discard,
                                           progress=not args.no_progress, labels=labels)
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
            by_agent[r.agent].append(r)
    paper = dict(zip(R0_SWEEP, PAPER_R0_RMS_NM))
    paper_rms = [paper.get(v, float("nan")) for v in values]
    figs = {}
    if not args.no_figures:
        p = figures.plot_sweep(values, by_agent, str(outdir / "strehl_vs_r0.png"),
                               paper_rms=paper_rms if all(v in paper for v in values) else None)
        figs["strehl_vs_r0"] = os.path.relpath(p, outdir)
    wall = time.perf_counter() - t0
    first = next(iter(by_agent.values()))
    data = _run_header("paper", args.argv, exp.env_id, env_kwargs, first, wall, exp)
    data["paper_reference"] = _paper_json(exp)
    data["sweep"] = {"parameter": "r0", "unit": "m", "values": list(values),
                     "paper_rms_nm_median": [paper.get(v) for v in values]}
    data["figures"] = figs
    data["runs"] = runs
    _write_json(outdir / "results.json", data)
    table = sweep_table(values, by_agent, paper)
    r = first[0]
    lines = [f"{exp.env_id} with {env_kwargs}; {r.protocol} protocol, {r.n_episodes} episode(s) x "
             f"{r.n_steps} steps per r0, seed {r.seed}.",
             f"Agents: {', '.join(specs)}. Total wall time {wall:.1f} s.",
             "Paper: median residual RMS 520 / 1336 / 1902 / 2412 / 3377 nm at r0 = 95 / 30 / 20 / 15 / 10 m "
             "(the NCPA itself: compare with open loop); the paper's training converged down to r0 = 20 m."]
    all_figs = dict(figs)
    for run in runs:
        for n, p in run["figures"].items():
            all_figs[f"r0={run['r0']:g} m/{n}"] = p
    (outdir / "summary.md").write_text(_summary_md(f"r0-sweep: {exp.description}", lines, table, all_figs),
                                       encoding="utf-8")
    print(f"## r0-sweep: {exp.description}\n")
    for line in lines:
        print(line)
    print()
    print(table, flush=True)
    print(f"\nresults: {outdir / 'results.json'}, {outdir / 'summary.md'}; figures in {outdir}", flush=True)
    return 0


def _markdown_cells(row: str) -> list[str]:
    return [c.strip() for c in row.strip().strip("|").split("|")]


def agent_speed_rows(argv: Sequence[str]) -> tuple[str, list[tuple[str, str]]]:
    """Run ``benchmarks.agent_speed.main(argv)`` and parse its printed table.

    ``benchmarks/agent_speed.py`` exposes only ``main`` (it prints a two-column table), so its
    stdout is captured and split into ``(what, value)`` rows.
    """
    from benchmarks import agent_speed

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = agent_speed.main(list(argv))
    if rc not in (None, 0):
        raise RuntimeError(f"benchmarks.agent_speed exited with {rc}")
    return parse_agent_speed_output(buf.getvalue())


def parse_agent_speed_output(text: str) -> tuple[str, list[tuple[str, str]]]:
    """``(first line, [(what, value), ...])`` from the two-column table agent_speed prints
    (a header line, a ``what  value`` line, a dashed rule, then rows split on 2+ spaces)."""
    lines = text.splitlines()
    header = lines[0] if lines else ""
    rows, started = [], False
    for line in lines[1:]:
        if re.fullmatch(r"\s*-{3,}\s+-{3,}\s*", line):
            started = True
            continue
        if started and line.strip():
            parts = re.split(r"\s{2,}", line.strip())
            rows.append((" ".join(parts[:-1]) if len(parts) > 1 else parts[0], parts[-1] if len(parts) > 1 else ""))
    return header, rows


def cmd_speed(args) -> int:
    ckpt = args.checkpoint
    if ckpt and not os.path.isfile(ckpt):
        raise CLIError(f"checkpoint file not found: {ckpt!r}")
    if ckpt is None and not args.fresh_agent:
        shipped = shipped_checkpoint(args.agent_env)
        ckpt = str(shipped) if shipped else None
    if args.agent_env not in _env_ids():
        raise CLIError(f"unknown env {args.agent_env!r}; registered NCPA envs: {', '.join(_env_ids())}")
    rows: list[tuple[str, str, str, str]] = []
    captions: list[str] = []
    t0 = time.perf_counter()
    if not args.skip_env:
        from benchmarks.env_speed import speed_table

        scale, blocks = (0.1, 3) if args.quick else (1.0, 5)
        header: Optional[list[str]] = None
        _log("ncpa-bench: timing the envs (benchmarks.env_speed) ...")
        gen = speed_table(args.num_envs, scale, blocks)
        from tqdm.auto import tqdm

        bar = tqdm(total=len(_env_ids()), desc="env speed", unit="env", leave=False,
                   disable=args.no_progress)
        for line in gen:
            if not line.startswith("|"):
                if line.strip():
                    captions.append(line.strip())
                continue
            cells = _markdown_cells(line)
            if header is None:
                header = cells
                continue
            if set("".join(cells)) <= set("-:"):
                continue
            bar.update(1)
            for name, value in zip(header[1:], cells[1:]):
                rows.append(("env", cells[0], name, value))
        bar.close()
    if not args.skip_agent:
        argv = ["--env", args.agent_env, "--threads", str(args.threads or 1)]
        argv += ["--episodes", "1", "--calls", "200"] if args.quick else []
        if ckpt:
            argv += ["--checkpoint", ckpt]
        _log(f"ncpa-bench: timing the PO4NCPA agent (benchmarks.agent_speed {' '.join(argv)}) ...")
        header_line, arows = agent_speed_rows(argv)
        captions.append(header_line + (f"; checkpoint {_display_path(ckpt)}" if ckpt else "; fresh (untrained) networks"))
        for what, value in arows:
            rows.append(("agent", "PO4NCPA" + (f" ({Path(ckpt).name})" if ckpt else ""), what, value))
    table = ["| part | case | measurement | value |", "|---|---|---|---:|"]
    table += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    text = "\n".join(["# ncpa-bench speed" + (" (quick)" if args.quick else ""), ""]
                     + [f"- {c}" for c in captions] + ["", *table, "",
                                                        f"total time {time.perf_counter() - t0:.0f} s"])
    print(text, flush=True)
    if args.out:
        out = Path(args.out)
        _make_outdir(out)
        (out / "speed.md").write_text(text + "\n", encoding="utf-8")
        _write_json(out / "speed.json", {"captions": captions, "rows": [
            {"part": a, "case": b, "measurement": c, "value": d} for a, b, c, d in rows]})
    return 0


def cmd_plot(args) -> int:
    """Re-draw the figures of a finished run from its results.json (no env is run)."""
    from baselines.evaluation import EvaluationResult
    from benchmarks import figures
    from benchmarks.experiments import PAPER_R0_RMS_NM, R0_SWEEP

    path = Path(args.dir)
    path = path / "results.json" if path.is_dir() else path
    if not path.is_file():
        raise CLIError(f"no results.json at {str(path)!r}")
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise CLIError(f"cannot read {str(path)!r}: {exc}") from None
    if data.get("schema") != RESULTS_SCHEMA:
        raise CLIError(f"{str(path)!r} is not an ncpa-bench results file")
    outdir = Path(args.out) if args.out else path.parent

    def draw(block, sub: Path) -> dict:
        results = [EvaluationResult.from_dict(d) for d in block["agents"].values()]
        info = {"ideal_image": block.get("ideal_image"), "focal_grid_lambda_d": block.get("focal_grid_lambda_d")}
        return {n: os.path.relpath(os.path.join(sub, p), outdir) for n, p in _figures(results, info, sub).items()}

    drawn = []
    if "runs" in data:  # a sweep
        by_agent: dict = {}
        for run in data["runs"]:
            drawn += draw(run, outdir / f"r0_{run['r0']:g}m").values()
            for lab, d in run["agents"].items():
                by_agent.setdefault(lab, []).append(EvaluationResult.from_dict(d))
        values = data["sweep"]["values"]
        paper = dict(zip(R0_SWEEP, PAPER_R0_RMS_NM))
        rms = [paper[v] for v in values] if all(v in paper for v in values) else None
        drawn.append(figures.plot_sweep(values, by_agent, str(outdir / "strehl_vs_r0.png"), paper_rms=rms))
    else:
        drawn += draw(data, outdir).values()
    for p in drawn:
        print(os.path.join(outdir, p) if not os.path.isabs(p) else p)
    return 0


def cmd_envs(args) -> int:
    import gymnasium as gym

    ids = list(args.ids) if args.ids else list(_env_ids())
    for env_id in ids:
        if env_id not in _env_ids():
            raise CLIError(f"unknown env {env_id!r}; registered NCPA envs: {', '.join(_env_ids())}")
    from tqdm.auto import tqdm

    info: dict[str, dict[str, Any]] = {}
    for env_id in tqdm(ids, desc="making envs", unit="env", leave=False, disable=args.no_progress):
        env = gym.make(env_id)
        u = env.unwrapped
        cfg = u.config.to_dict()
        noll = [int(i) for i in u.mode_indices]
        extra = {
            "protocol": "dynamic" if getattr(u, "dynamic", "Dynamic" in env_id) else "static",
            "max_episode_steps": env.spec.max_episode_steps if env.spec else None,
            "observation images": "x".join(str(s) for s in env.observation_space["images"].shape),
            "action (modes)": int(env.action_space.shape[0]),
            "DM modes (Noll)": f"{noll[0]}..{noll[-1]}",
            "z_max (nm)": f"{float(min(u.z_max)):.0f}..{float(max(u.z_max)):.0f}",
            "focal grid (lambda/D)": f"{float(u.focal_grid_lambda_d[0]):.2f}..{float(u.focal_grid_lambda_d[-1]):.2f}",
        }
        info[env_id] = {**cfg, **extra}
        env.close()
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    keys: list[str] = []
    for d in info.values():
        keys += [k for k in d if k not in keys]

    def fmt(v):
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    units = {"r0": "r0 (m)", "outer_scale": "outer_scale (m)", "wind_speed": "wind_speed (m/s)",
             "wavelength": "wavelength (m)", "frame_rate": "frame_rate (Hz)",
             "star_flux": "star_flux (photons/frame)", "background": "background (photons/pixel/frame)",
             "field_of_view": "field_of_view (lambda/D, half width)", "pupil_pixels": "pupil_pixels (across)"}
    print(f"{len(ids)} of the {len(_env_ids())} registered NCPA envs (gymnasium.make(id, **keywords); keywords: r0, outer_scale, "
          "wind_speed, num_modes, noise, remove_tip_tilt, pupil_pixels, ...)\n")
    print("| parameter | " + " | ".join(ids) + " |")
    print("|---|" + "---:|" * len(ids))
    for k in keys:
        print(f"| {units.get(k, k)} | " + " | ".join(fmt(info[i].get(k, "-")) for i in ids) + " |")
    return 0


# ---------------------------------------------------------------------------- parser
class _Formatter(argparse.RawDescriptionHelpFormatter):
    pass


def _wrap(*paragraphs: str) -> str:
    """Wrap prose paragraphs for the help text (pre-formatted blocks start with two spaces)."""
    import textwrap

    out = []
    for para in paragraphs:
        out.append(para if para.startswith("  ") else textwrap.fill(para, 90))
    return "\n\n".join(out)


def _add_run_options(p: argparse.ArgumentParser, out_default: Optional[str]) -> None:
    p.add_argument("--episodes", type=int, default=None, metavar="N",
                   help="static protocol: number of episodes (paper: 500)")
    p.add_argument("--steps", type=int, default=None, metavar="N",
                   help="dynamic protocol: length of the long episode (paper: 5000); static: steps per "
                        "episode (paper: 20)")
    p.add_argument("--seed", type=int, default=0,
                   help="episode k is reset with seed + k, so every agent sees the same screens (default 0)")
    p.add_argument("--discard", type=int, default=20, metavar="N",
                   help="dynamic protocol: frames excluded from the summaries (default 20)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="env keyword for gymnasium.make, repeatable (e.g. --set r0=30 --set noise=true)")
    p.add_argument("--out", default=out_default, metavar="DIR",
                   help=f"output directory (default {out_default or 'results/EXPERIMENT'})")
    p.add_argument("--threads", type=int, default=1, metavar="N",
                   help="torch / BLAS threads (batch-1 control is fastest on one; default 1); 0 = library default")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")


def build_parser() -> argparse.ArgumentParser:
    from benchmarks.experiments import EXPERIMENTS

    parser = argparse.ArgumentParser(
        prog="ncpa-bench", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Compare NCPA controllers on the ncpa_gym envs, run the paper's experiments, time "
                    "envs and agents, list the envs.",
        epilog="Run `ncpa-bench SUBCOMMAND --help` for the options of each. The default job: "
               "`ncpa-bench compare` (NCPA-StaticSI-v0, the references and the shipped PO4NCPA checkpoint).")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")

    ref_list = "open-loop, fitting, fitting-delay, po4ncpa:PATH, ppo:PATH, sac:PATH, td3:PATH, a2c:PATH, ddpg:PATH"
    p = sub.add_parser(
        "compare", formatter_class=_Formatter, help="run agents side by side on one env (the default job)",
        description=_wrap(
            "Run each agent under the env's protocol (static: episodes of 20 steps from fresh "
            "screens; dynamic: one long episode) with baselines.evaluation.evaluate, then write "
            "OUT/results.json, OUT/summary.md (the table printed here) and the figures "
            "traces.png, long_exposure.png, contrast.png, modal_rms.png.",
            f"Without --env/--agents (the default job): {DEFAULT_ENV} with open-loop, fitting, "
            f"fitting-delay and the shipped PO4NCPA checkpoint "
            f"({_display_path(DATA_DIR / 'po4ncpa_static_si.pt')}, when present), 500 episodes "
            "(the paper's protocol).",
            "  ncpa-bench compare\n"
            "  ncpa-bench compare --env NCPA-StaticPC-v0 --agents open-loop,fitting,po4ncpa:ckpt.pt --episodes 50\n"
            "  ncpa-bench compare --env NCPA-DynamicSI-v0 --set r0=30 --steps 1000 --out results/r0_30"))
    p.add_argument("--env", default=None, metavar="ID", help=f"env id (default {DEFAULT_ENV}); see `ncpa-bench envs`")
    p.add_argument("--agents", default=None, metavar="LIST",
                   help=f"comma-separated agent specs: {ref_list} (default: the references + the shipped "
                        "PO4NCPA checkpoint of the env, if any)")
    _add_run_options(p, DEFAULT_OUT)
    p.set_defaults(func=cmd_compare)

    lines = "\n".join(f"  {k:11s} {e.env_id}: {e.description}" for k, e in EXPERIMENTS.items())
    p = sub.add_parser(
        "paper", formatter_class=_Formatter, help="one of the paper's experiments, with its protocol",
        description=_wrap(
            "Run one of the paper's experiments under its protocol (static: 500 episodes of 20 "
            "steps; dynamic: one 5000-step episode) and print the paper's numbers (SPEC section 4) "
            "beside the measured ones. --episodes / --steps shorten the run.",
            f"  experiments:\n{lines}",
            "  ncpa-bench paper static-si --po4ncpa benchmarks/data/po4ncpa_static_si.pt\n"
            "  ncpa-bench paper r0-sweep --steps 500"))
    p.add_argument("experiment", choices=list(EXPERIMENTS), metavar="EXPERIMENT",
                   help=f"one of {', '.join(EXPERIMENTS)}")
    p.add_argument("--agents", default=None, metavar="LIST",
                   help=f"comma-separated agent specs ({ref_list}); default: the references, plus "
                        "--po4ncpa PATH if given (else the shipped checkpoint of the env, if any)")
    p.add_argument("--po4ncpa", default=None, metavar="PATH", help="a PO4NCPA checkpoint to add to the agents")
    p.add_argument("--r0", default=None, metavar="LIST", help="r0-sweep only: r0 values in m (default 95,30,20,15,10)")
    _add_run_options(p, None)
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("speed", formatter_class=_Formatter, help="env and agent throughput, one table",
                       description=_wrap("Env throughput (benchmarks.env_speed.speed_table: single env, native "
                                         "vector env, reset, and the plain-HCIPy loop) and PO4NCPA agent speed "
                                         "(benchmarks/agent_speed.py: policy latency, ensemble forward, training "
                                         "episode cost) as one table."))
    p.add_argument("--quick", action="store_true", help="short timing blocks (a smoke run, ~1-2 min)")
    p.add_argument("--num-envs", type=int, default=64, help="vector env size for the env table (default 64)")
    p.add_argument("--agent-env", default=DEFAULT_ENV, metavar="ID",
                   help=f"env of the agent benchmark (default {DEFAULT_ENV})")
    p.add_argument("--checkpoint", default=None, metavar="PATH",
                   help="time this PO4NCPA checkpoint (default: the shipped one, if present)")
    p.add_argument("--fresh-agent", action="store_true", help="time fresh (untrained) networks")
    p.add_argument("--threads", type=int, default=1, help="torch threads for the agent benchmark (default 1)")
    p.add_argument("--skip-env", action="store_true", help="only the agent part")
    p.add_argument("--skip-agent", action="store_true", help="only the env part")
    p.add_argument("--out", default=None, metavar="DIR", help="also write DIR/speed.md and DIR/speed.json")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_speed)

    p = sub.add_parser("plot", formatter_class=_Formatter, help="re-draw the figures of a finished run",
                       description="Re-draw the PNG figures from DIR/results.json (written by compare or "
                                   "paper) without running anything.")
    p.add_argument("dir", metavar="DIR", help="a run directory (or its results.json)")
    p.add_argument("--out", default=None, metavar="DIR", help="where to write the figures (default: DIR)")
    p.set_defaults(func=cmd_plot)

    p = sub.add_parser("envs", formatter_class=_Formatter, help="the registered envs and their parameters",
                       description=_wrap("Make every registered NCPA env (ncpa_gym.ENV_IDS) and tabulate its "
                                         "config (env.unwrapped.config), spaces and DM modes. The vortex envs "
                                         "take a while the first time (their coronagraph operator is built and "
                                         "cached)."))
    p.add_argument("ids", nargs="*", metavar="ID", help="only these env ids")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_envs)
    parser._subparsers_by_name = sub.choices  # type: ignore[attr-defined]
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    args.argv = ["ncpa-bench", *argv]
    sub = parser._subparsers_by_name[args.command]  # type: ignore[attr-defined]
    try:
        return int(args.func(args) or 0)
    except CLIError as exc:
        sub.error(str(exc))  # prints usage + message to stderr, exits 2
    except KeyboardInterrupt:
        _log("ncpa-bench: interrupted")
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
