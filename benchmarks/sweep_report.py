"""The table and the figures of a sweep, from the trials' files (``OUT/trials/*/results.json``).

:func:`write_report` writes ``OUT/summary.json`` (every trial's summary metrics and state, and one
row per configuration with the mean, standard deviation, min and max over its seeds),
``OUT/summary.md`` (the same as a Markdown table, the failed trials listed with their errors) and
``OUT/figures/METRIC_vs_KEY[_ENV].png``: the metric against each swept keyword, learned agents with
the spread over seeds as error bars, references as lines. It reads files only, so
``ncpa-bench sweep FILE --report-only`` re-draws a running or finished sweep without Ray.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any, Optional

from benchmarks.sweep_spec import Sweep, format_value
from benchmarks.sweep_trial import RESULTS, read_status, trial_dir

__all__ = ["collect", "aggregate", "write_report", "TABLE_METRICS"]

#: the columns of the table: metric -> (header, scale, format)
TABLE_METRICS = {
    "strehl_mean": ("Strehl (%)", 100.0, ".2f"),
    "coronagraphic_light_mean": ("coronagraphic light (%)", 100.0, ".4f"),
    "residual_rms_nm_median": ("residual RMS (nm, median)", 1.0, ".1f"),
    "residual_rms_control_nm_median": ("control-space RMS (nm, median)", 1.0, ".1f"),
    "reward_mean": ("reward", 1.0, ".4g"),
}


def collect(sweep: Sweep, out: str | Path) -> list[dict[str, Any]]:
    """One row per trial: identity, state (finished / failed / running / pending), metrics."""
    rows = []
    for t in sweep.trials:
        d = trial_dir(out, t.name)
        status = read_status(d)
        row: dict[str, Any] = {"trial": t.name, "kind": t.kind, "agent": t.agent, "env_id": t.env_id,
                               "point": dict(t.point), "seed": t.seed, "attempts": int(status.get("attempts", 0)),
                               "state": status.get("state", "pending"), "error": None, "metrics": None}
        if (d / RESULTS).is_file():
            data = json.loads((d / RESULTS).read_text(encoding="utf-8"))
            row["state"] = "finished"
            row["metrics"] = {k: v for k, v in data["summary"].items() if _numeric(v) and math.isfinite(v)}
            row["train_episodes"] = data["summary"].get("train_episodes")
        elif row["state"] in ("failed", "running"):
            row["error"] = status.get("error")
            if row["state"] == "running":  # a run that was killed leaves "running" behind
                row["state"] = "unfinished"
        rows.append(row)
    return rows


def _stats(values: list[float]) -> Optional[dict[str, Any]]:
    vals = [float(v) for v in values if v is not None and math.isfinite(float(v))]
    if not vals:
        return None
    mean = sum(vals) / len(vals)
    std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
    return {"mean": mean, "std": std, "min": min(vals), "max": max(vals), "n": len(vals), "values": vals}


def aggregate(sweep: Sweep, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per configuration (agent, env, point): statistics over its seeds."""
    groups: dict[tuple, list[dict]] = {}
    by_name = {t.name: t for t in sweep.trials}
    for row in rows:
        groups.setdefault(by_name[row["trial"]].group, []).append(row)
    out = []
    for members in groups.values():
        first = members[0]
        done = [m for m in members if m["state"] == "finished"]
        metric_names = sorted({k for m in done for k in m["metrics"]})
        out.append({"agent": first["agent"], "kind": first["kind"], "env_id": first["env_id"],
                    "point": first["point"], "trials": [m["trial"] for m in members],
                    "seeds": [m["seed"] for m in done], "n_trials": len(members), "n_finished": len(done),
                    "n_failed": sum(m["state"] == "failed" for m in members),
                    "stats": {k: _stats([m["metrics"].get(k) for m in done]) for k in metric_names}})
    return out


def _cell(stats: Optional[dict], scale: float, fmt: str) -> str:
    if not stats:
        return "-"
    text = f"{stats['mean'] * scale:{fmt}}"
    if stats["n"] > 1:
        text += f" ± {stats['std'] * scale:{fmt}}"
    return text


def markdown(sweep: Sweep, rows: list[dict], groups: list[dict], wall: Optional[float] = None) -> str:
    keys = list(dict.fromkeys(k for g in groups for k in g["point"]))
    metrics = [m for m in TABLE_METRICS if any(g["stats"].get(m) for g in groups)]
    if sweep.metric not in metrics and any(g["stats"].get(sweep.metric) for g in groups):
        metrics.insert(0, sweep.metric)
    head = ["agent", "env"] + keys + ["seeds ok/all"] + [TABLE_METRICS.get(m, (m,))[0] for m in metrics]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * 2 + "---:|" * (len(head) - 2)]
    for g in groups:
        cells = [g["agent"], g["env_id"]] + [format_value(g["point"][k]) if k in g["point"] else "-" for k in keys]
        cells.append(f"{g['n_finished']}/{g['n_trials']}")
        for m in metrics:
            _, scale, fmt = TABLE_METRICS.get(m, (m, 1.0, ".4g"))
            cells.append(_cell(g["stats"].get(m), scale, fmt))
        lines.append("| " + " | ".join(cells) + " |")
    counts = _counts(rows)
    text = [f"# sweep {sweep.name}", ""]
    if sweep.description:
        text += [sweep.description, ""]
    text += [f"{counts['finished']}/{len(rows)} trials finished, {counts['failed']} failed, "
             f"{counts['unfinished'] + counts['pending']} not finished"
             + (f"; this run took {wall:.0f} s" if wall is not None else "") + ".",
             "Each cell: mean ± standard deviation over the seeds (one value: one trial). References are "
             "deterministic and run once per env point; every trial is evaluated on the same screens "
             "(the file's evaluate.seed).", "", *lines, ""]
    bad = [r for r in rows if r["state"] == "failed"]
    if bad:
        text += ["## Failed trials", ""]
        text += [f"- `{r['trial']}` after {r['attempts']} attempt(s): {r['error']} "
                 f"(see trials/{r['trial']}/status.json)" for r in bad]
        text.append("")
    return "\n".join(text)


def _counts(rows: list[dict]) -> dict[str, int]:
    out = {"finished": 0, "failed": 0, "unfinished": 0, "pending": 0}
    for r in rows:
        out[r["state"] if r["state"] in out else "unfinished"] += 1
    return out


def _numeric(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def plot(sweep: Sweep, groups: list[dict], outdir: Path) -> dict[str, str]:
    """The metric against each swept keyword (one figure per keyword and env)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metric = sweep.metric
    header, scale, _ = TABLE_METRICS.get(metric, (metric, 1.0, ".4g"))
    if metric.startswith("strehl"):
        header, scale = metric.replace("_", " ").replace("strehl", "Strehl") + " (%)", 100.0
    figs = {}
    env_ids = list(dict.fromkeys(g["env_id"] for g in groups))
    for key in sweep.env_keys + sweep.agent_keys:
        for env_id in env_ids:
            gs = [g for g in groups if g["env_id"] == env_id and g["stats"].get(metric)]
            xs = {_x(g["point"][key]) for g in gs if key in g["point"]}
            if len(xs) < 2:
                continue
            lines: dict[tuple, list] = {}
            flat: list[dict] = []
            for g in gs:
                if key in g["point"]:
                    rest = tuple((k, format_value(v)) for k, v in g["point"].items() if k != key)
                    lines.setdefault((g["agent"], g["kind"], rest), []).append(g)
                else:  # a reference beside a swept agent setting: a horizontal line
                    flat.append(g)
            fig, ax = plt.subplots(figsize=(7, 4.5))
            for (agent, kind, rest), members in lines.items():
                members.sort(key=lambda g: _x(g["point"][key]))
                x = [_x(g["point"][key]) for g in members]
                y = [g["stats"][metric]["mean"] * scale for g in members]
                label = agent + (f" ({', '.join(f'{k}={v}' for k, v in rest)})" if rest else "")
                if kind == "reference":
                    ax.plot(x, y, "--", lw=1.5, label=label)
                else:
                    err = [g["stats"][metric]["std"] * scale for g in members]
                    ax.errorbar(x, y, yerr=err, marker="o", capsize=4, lw=1.8, label=label)
            for g in flat:
                rest = ", ".join(f"{k}={format_value(v)}" for k, v in g["point"].items())
                ax.axhline(g["stats"][metric]["mean"] * scale, ls="--", lw=1.2,
                           label=g["agent"] + (f" ({rest})" if rest else ""), color=None)
            ax.set_xlabel(key if all(isinstance(v, (int, float)) for v in xs) else f"{key} (category)")
            ax.set_ylabel(header)
            ax.set_title(f"{sweep.name}: {env_id}", fontsize=10)
            ax.grid(alpha=0.3)
            ax.legend(fontsize=7, loc="best")
            fig.tight_layout()
            name = f"{metric}_vs_{key}" + (f"_{env_id}" if len(env_ids) > 1 else "")
            path = outdir / "figures" / f"{name}.png"
            path.parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path, dpi=110)
            plt.close(fig)
            figs[name] = os.path.relpath(path, outdir)
    return figs


def _x(v: Any) -> Any:
    return v if _numeric(v) else format_value(v)


def write_report(sweep: Sweep, out: str | Path, *, figures: bool = True, wall: Optional[float] = None) -> dict:
    """Write OUT/summary.json, OUT/summary.md and the figures; return the JSON content."""
    out = Path(out)
    rows = collect(sweep, out)
    groups = aggregate(sweep, rows)
    figs = plot(sweep, groups, out) if figures else {}
    data = {"schema": "ncpa-bench-sweep", "schema_version": 1, "sweep": sweep.name, "metric": sweep.metric,
            "higher_is_better": sweep.higher_is_better, "env_keys": sweep.env_keys, "agent_keys": sweep.agent_keys,
            "counts": _counts(rows), "trials": rows, "groups": groups, "figures": figs}
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(data, indent=1, allow_nan=False), encoding="utf-8")
    tmp.replace(out / "summary.json")
    text = markdown(sweep, rows, groups, wall)
    if figs:
        text += "\n## Figures\n\n" + "\n".join(f"![{n}]({p})" for n, p in figs.items()) + "\n"
    (out / "summary.md").write_text(text, encoding="utf-8")
    return data
