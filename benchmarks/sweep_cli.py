"""``ncpa-bench sweep FILE``: a grid of trainings and evaluations on Ray (:mod:`benchmarks.sweep`)."""

from __future__ import annotations

import sys
from pathlib import Path

from benchmarks.cli_common import _Formatter, _wrap

__all__ = ["cmd_sweep", "add_parser"]

SWEEPS_DIR = Path(__file__).resolve().parent / "sweeps"


def _resolve(path: str) -> Path:
    """A sweep file, or the name of a ready one in benchmarks/sweeps/ (``smoke``, ``r0-sweep``)."""
    p = Path(path)
    if not p.exists() and not p.suffix and (SWEEPS_DIR / f"{path}.toml").is_file():
        return SWEEPS_DIR / f"{path}.toml"
    return p


def _fail(msg: str) -> int:
    print(f"ncpa-bench sweep: error: {msg}", file=sys.stderr, flush=True)
    return 2


def cmd_sweep(args) -> int:
    from benchmarks.sweep_spec import SweepError, load_sweep

    try:
        sweep = load_sweep(_resolve(args.file))
    except SweepError as exc:  # one line naming the key
        return _fail(str(exc))
    out = Path(args.out) if args.out else Path("results") / "sweeps" / sweep.name
    if args.dry_run:
        print(f"sweep {sweep.name}: {len(sweep.trials)} trials (metric {sweep.metric}, retries {sweep.retries})")
        for t in sweep.trials:
            budget = ", ".join(f"{k} {v}" for k, v in t.train.items() if v and k != "checkpoint_every")
            print(f"  {t.name}  [{t.kind}; {t.env_id} {t.env_kwargs}; seed {t.seed}"
                  + (f"; {budget}" if budget else "") + f"; {t.resources['cpus']:g} CPU"
                  + (f", {t.resources['gpus']:g} GPU" if t.resources.get("gpus") else "") + "]")
        return 0
    if args.report_only:
        from benchmarks.sweep_report import write_report

        if not (out / "trials").is_dir():
            return _fail(f"no trials in {str(out)!r} (run the sweep first, or give --out)")
        report = write_report(sweep, out, figures=not args.no_figures)
        print((out / "summary.md").read_text(encoding="utf-8"))
        return 0 if report["counts"]["failed"] == 0 else 1
    from benchmarks.sweep import RayMissing, run_sweep

    try:
        run = run_sweep(sweep, out, address=args.address, num_cpus=args.num_cpus,
                        max_concurrent=args.max_concurrent, figures=not args.no_figures,
                        progress_every_s=args.progress_every)
    except RayMissing as exc:
        return _fail(str(exc))
    except SweepError as exc:
        return _fail(str(exc))
    print((run.out / "summary.md").read_text(encoding="utf-8"), flush=True)
    return 0 if run.report["counts"]["failed"] == 0 else 1


def add_parser(sub) -> None:
    p = sub.add_parser(
        "sweep", formatter_class=_Formatter, help="a grid of trainings and evaluations on Ray (this machine or a cluster)",
        description=_wrap(
            "Run every trial of a sweep file (TOML: envs and keyword grids, agents and configuration grids, "
            "seeds, a training budget, the evaluation protocol) as a Ray Tune trial: train where the agent "
            "trains, evaluate with ncpa_gym.evaluation.evaluate, write OUT/trials/NAME/results.json and its "
            "checkpoint. Then OUT/summary.md and OUT/summary.json (every trial, mean and spread over seeds) "
            "and OUT/figures/ (the metric against each swept keyword).",
            "Rerunning the same command completes an interrupted sweep: finished trials are skipped, "
            "unfinished ones continue from their last checkpoint, failed ones are tried again. The exit "
            "status is 1 when some trial failed. Ready files: benchmarks/sweeps/ (give the name alone: smoke, "
            "r0-sweep, static-si, ...). The file format: the docstring of benchmarks/sweep_spec.py.",
            "  ncpa-bench sweep smoke                                  # local Ray, about a minute\n"
            "  ncpa-bench sweep benchmarks/sweeps/r0-sweep.toml --out /shared/r0 --address auto   # a cluster\n"
            "  ncpa-bench sweep r0-sweep --dry-run                     # list the trials\n"
            "  ncpa-bench sweep r0-sweep --report-only                 # the table so far, without Ray"))
    p.add_argument("file", metavar="FILE", help="a sweep file (TOML), or the name of one in benchmarks/sweeps/")
    p.add_argument("--out", default=None, metavar="DIR", help="output directory (default results/sweeps/NAME)")
    p.add_argument("--address", default=None, metavar="ADDR",
                   help="Ray cluster: 'auto' (ray start --head on this network) or ray://HOST:PORT; default: a "
                        "local Ray on this machine's cores")
    p.add_argument("--num-cpus", type=int, default=None, metavar="N", help="CPUs of the local Ray (default: all)")
    p.add_argument("--max-concurrent", type=int, default=None, metavar="N", help="at most N trials at once")
    p.add_argument("--progress-every", type=float, default=30.0, metavar="S",
                   help="print a progress line at least every S seconds while trials run (default 30)")
    p.add_argument("--dry-run", action="store_true", help="check the file and list its trials; run nothing")
    p.add_argument("--report-only", action="store_true",
                   help="only (re)write the table and figures from the trials' files (no Ray needed)")
    p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    p.set_defaults(func=cmd_sweep)
