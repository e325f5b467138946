"""``ncpa-bench plot``: re-draw the figures of a finished run from its results.json."""

from __future__ import annotations

import json
import os
from pathlib import Path

from benchmarks.cli_common import RESULTS_SCHEMA, CLIError, _figures, _Formatter

__all__ = ["cmd_plot", "add_parser"]


def cmd_plot(args) -> int:
    """Re-draw the figures of a finished run from its results.json (no env is run)."""
    from ncpa_gym.evaluation import EvaluationResult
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


def add_parser(sub) -> None:
    p = sub.add_parser("plot", formatter_class=_Formatter, help="re-draw the figures of a finished run",
                       description="Re-draw the PNG figures from DIR/results.json (written by compare or "
                                   "paper) without running anything.")
    p.add_argument("dir", metavar="DIR", help="a run directory (or its results.json)")
    p.add_argument("--out", default=None, metavar="DIR", help="where to write the figures (default: DIR)")
    p.set_defaults(func=cmd_plot)
