"""``ncpa-bench speed``: env and agent throughput as one table."""

from __future__ import annotations

import contextlib
import io
import os
import re
import time
from pathlib import Path
from typing import Optional, Sequence

from benchmarks.agents import shipped_checkpoint
from benchmarks.cli_common import DEFAULT_ENV, CLIError, _display_path, _env_ids, _Formatter, _log, \
    _make_outdir, _wrap, _write_json

__all__ = ["cmd_speed", "agent_speed_rows", "parse_agent_speed_output", "add_parser"]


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
                   disable=True if args.no_progress else None)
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


def add_parser(sub) -> None:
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
