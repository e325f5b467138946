"""Shared pieces of the ``ncpa-bench`` subcommands: the user-error type, env helpers, the
results-file header and writers, and the run options common to ``compare`` and ``paper``."""

from __future__ import annotations

import argparse
import ast
import datetime as _dt
import json
import os
import platform
import sys
from pathlib import Path
from typing import Any, Optional, Sequence

DEFAULT_ENV = "NCPA-StaticSI-v0"
DEFAULT_OUT = "results"
RESULTS_SCHEMA = "ncpa-bench-results"
RESULTS_SCHEMA_VERSION = 1


class CLIError(Exception):
    """A user error: reported with ``parser.error`` (usage, message, exit status 2), no traceback."""


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _display_path(path) -> str:
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return str(p)


def _first_line(exc: BaseException, limit: int = 240) -> str:
    text = (str(exc).strip().splitlines() or [""])[0]
    return text if len(text) <= limit else text[: limit - 3] + "..."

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
    from ncpa_gym.evaluation import make_eval_env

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
            "numbers": conv(dict(experiment.paper)), "source": "the paper, Sect. 5 (docs/env_contract.md, the paper's numbers)"}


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


def _report(outdir: Path, title: str, lines: Sequence[str], table: str, figs: dict[str, str]) -> None:
    """Write ``outdir/summary.md`` and print the same summary, then where the results are."""
    (outdir / "summary.md").write_text(_summary_md(title, lines, table, figs), encoding="utf-8")
    print(f"## {title}\n")
    for line in lines:
        print(line)
    print()
    print(table, flush=True)
    print(f"\nresults: {outdir / 'results.json'}, {outdir / 'summary.md'}; figures: "
          f"{', '.join(str(outdir / p) for p in figs.values()) or '(none)'}", flush=True)


def _make_outdir(outdir: Path) -> None:
    try:
        outdir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CLIError(f"cannot create the output directory {str(outdir)!r}: {exc}") from None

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

