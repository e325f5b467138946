"""``ncpa-bench``: put NCPA controllers side by side, the way the paper does.

    ncpa-bench compare                      # the default job: NCPA-StaticSI-v0, references + shipped PO4NCPA
    ncpa-bench compare --env NCPA-DynamicPC-v0 --agents open-loop,fitting-delay,po4ncpa:ckpt.pt --steps 2000
    ncpa-bench paper static-si --po4ncpa ckpt.pt      # one of the paper's experiments, its protocol
    ncpa-bench paper r0-sweep --steps 500             # Strehl versus r0 (quick)
    ncpa-bench robustness --error dm_gain_error       # agents on benches that are not their model
    ncpa-bench speed --quick                          # env and agent throughput, one table
    ncpa-bench envs                                   # the registered envs and their parameters
    ncpa-bench models                                 # the shipped PO4NCPA controllers (benchmarks/data/models.toml)
    ncpa-bench sweep benchmarks/sweeps/smoke.toml     # a grid of trainings on Ray (local or --address auto)

Every run writes ``OUT/results.json`` (per agent the full :class:`ncpa_gym.evaluation.EvaluationResult`),
``OUT/summary.md`` (the table printed on stdout) and PNG figures into ``OUT`` (default ``results/``).

The subcommands live in their own modules: ``benchmarks.cli_compare`` (compare, paper),
``benchmarks.cli_speed``, ``benchmarks.cli_plot``, ``benchmarks.cli_envs``, ``benchmarks.cli_models``,
``benchmarks.sweep_cli``; the agent lists in ``benchmarks.agents``, the shipped checkpoints' manifest in
``benchmarks.manifest``; shared helpers in ``benchmarks.cli_common``. This
module builds the parser and runs a subcommand, and re-exports the public names it always had.
"""

from __future__ import annotations

import argparse
import sys
from typing import Optional, Sequence

from benchmarks import cli_compare, cli_envs, cli_models, cli_plot, cli_robustness, cli_speed, sweep_cli
from benchmarks.agents import DATA_DIR, REFERENCE_SPECS, agent_labels, default_agents, parse_agent_specs, \
    shipped_checkpoint
from benchmarks.cli_common import DEFAULT_ENV, DEFAULT_OUT, RESULTS_SCHEMA, RESULTS_SCHEMA_VERSION, CLIError, \
    _log
from benchmarks.cli_compare import cmd_compare, cmd_paper, run_comparison
from benchmarks.cli_envs import cmd_envs
from benchmarks.cli_plot import cmd_plot
from benchmarks.cli_speed import agent_speed_rows, cmd_speed, parse_agent_speed_output

# re-exported: these names were all defined in this module before it was split by subcommand
_REEXPORTED = (DATA_DIR, REFERENCE_SPECS, agent_labels, DEFAULT_ENV, DEFAULT_OUT, RESULTS_SCHEMA,
               RESULTS_SCHEMA_VERSION, cmd_compare, cmd_paper, cmd_envs, cmd_plot, cmd_speed, agent_speed_rows,
               parse_agent_speed_output)

__all__ = ["main", "build_parser", "parse_agent_specs", "default_agents", "shipped_checkpoint",
           "run_comparison", "CLIError"]

#: the subcommand modules, in the order of ``ncpa-bench --help``; each adds its subcommand(s) with ``add_parser(sub)``
SUBCOMMAND_MODULES = (cli_compare, cli_robustness, cli_speed, cli_plot, cli_envs, cli_models, sweep_cli)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="ncpa-bench", formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Compare NCPA controllers on the ncpa_gym envs, run the paper's experiments, time "
                    "envs and agents, list the envs and the shipped models, run sweeps of trainings on Ray.",
        epilog="Run `ncpa-bench SUBCOMMAND --help` for the options of each. The default job: "
               "`ncpa-bench compare` (NCPA-StaticSI-v0, the references and the shipped PO4NCPA controllers).")
    sub = parser.add_subparsers(dest="command", metavar="SUBCOMMAND")
    for module in SUBCOMMAND_MODULES:
        module.add_parser(sub)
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
