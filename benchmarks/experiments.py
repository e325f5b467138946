"""The paper's experiments (docs/env_contract.md, "The paper's numbers") and the Markdown tables of ``ncpa-bench``.

Each :class:`Experiment` names the env, its keywords and protocol, the headline metric and the
paper's reference numbers, so that a table can print them beside the measured ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping, Optional, Sequence

import numpy as np

from ncpa_gym.evaluation import EvaluationResult

__all__ = ["Experiment", "EXPERIMENTS", "R0_SWEEP", "PAPER_R0_RMS_NM", "contrast_gain",
           "agent_kind", "comparison_table", "sweep_table"]


@dataclass(frozen=True)
class Experiment:
    """One experiment of the paper."""

    name: str
    env_id: str
    description: str
    metric: str  # "strehl" | "coronagraphic_light" | "contrast_gain" | "r0_sweep"
    env_kwargs: Mapping[str, Any] = field(default_factory=dict)
    #: paper numbers per agent kind ("open-loop", "fitting", "fitting-delay", "po4ncpa"):
    #: metric -> value (fractions, not %), "rms_control_bmw" -> (best, median, worst) nm,
    #: "gain_1.5" / "gain_band" -> contrast gains over open loop
    paper: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)
    sweep: Optional[Sequence[float]] = None  # r0 values for the sweep

    @property
    def dynamic(self) -> bool:
        return "Dynamic" in self.env_id


#: the r0 values of the paper's larger-error study, and its median residual RMS (nm) there
R0_SWEEP = (95.0, 30.0, 20.0, 15.0, 10.0)
PAPER_R0_RMS_NM = (520.0, 1336.0, 1902.0, 2412.0, 3377.0)

EXPERIMENTS: dict[str, Experiment] = {
    "static-si": Experiment(
        "static-si", "NCPA-StaticSI-v0", "static NCPA, standard imaging (Strehl)", "strehl",
        paper={"open-loop": {"strehl": 0.956}, "fitting": {"strehl": 0.996, "rms_control_bmw": (0, 0, 0)},
               "po4ncpa": {"strehl": 0.994, "rms_control_bmw": (9, 17, 26)}}),
    "static-pc": Experiment(
        "static-pc", "NCPA-StaticPC-v0", "static NCPA, perfect coronagraph (coronagraphic light)",
        "coronagraphic_light",
        paper={"fitting": {"coronagraphic_light": 0.00104, "rms_control_bmw": (0, 0, 0)},
               "po4ncpa": {"coronagraphic_light": 0.00102, "rms_control_bmw": (2, 4, 5)}}),
    "dynamic-si": Experiment(
        "dynamic-si", "NCPA-DynamicSI-v0", "dynamic NCPA (10 m/s frozen flow), standard imaging (Strehl)",
        "strehl",
        paper={"open-loop": {"strehl": 0.954}, "fitting-delay": {"strehl": 0.996},
               "po4ncpa": {"strehl": 0.994}}),
    "dynamic-pc": Experiment(
        "dynamic-pc", "NCPA-DynamicPC-v0", "dynamic NCPA, perfect coronagraph (coronagraphic light)",
        "coronagraphic_light",
        paper={"open-loop": {"coronagraphic_light": 0.0275}, "fitting": {"coronagraphic_light": 0.00104},
               "fitting-delay": {"coronagraphic_light": 0.00257},
               "po4ncpa": {"coronagraphic_light": 0.00275}}),
    "metis-vvc": Experiment(
        "metis-vvc", "NCPA-DynamicVVC-v0",
        "dynamic NCPA, ELT pupil + vector vortex coronagraph + photon noise (raw contrast gain)",
        "contrast_gain",
        paper={"open-loop": {"gain_1.5": 1.0, "gain_band": 1.0},
               "po4ncpa": {"gain_1.5": 40.0, "gain_band": 10.0}}),
    "r0-sweep": Experiment(
        "r0-sweep", "NCPA-DynamicSI-v0",
        "larger errors: dynamic SI with tip/tilt kept, r0 = 95, 30, 20, 15, 10 m (Strehl vs r0)",
        "r0_sweep", env_kwargs={"remove_tip_tilt": False}, sweep=R0_SWEEP,
        paper={"open-loop": {"rms_nm_median": dict(zip(R0_SWEEP, PAPER_R0_RMS_NM))}}),
}


def agent_kind(result: EvaluationResult) -> str:
    """``open-loop`` / ``fitting`` / ``fitting-delay`` / the learned algorithm (``po4ncpa``, ``ppo``...)."""
    spec = str(result.metadata.get("spec", result.agent))
    return spec.partition(":")[0].strip().lower().replace("_", "-")


def contrast_gain(result: EvaluationResult, open_loop: EvaluationResult) -> tuple[float, float]:
    """Open-loop / agent raw residual contrast: at 1.5 lambda/D, and the mean ratio over 1.6-3 lambda/D.

    Uses ``contrast_residual`` (``|long-exposure image - unaberrated image|``, the paper's VVC raw
    residual contrast) where present, else the post-coronagraph ``contrast_image``.
    """
    key = "contrast_residual" if result.contrast_residual is not None and open_loop.contrast_residual is not None \
        else "contrast_image"
    sep = np.asarray(result.separation_lambda_d, dtype=np.float64)
    ref = np.asarray(getattr(open_loop, key), dtype=np.float64)
    cur = np.asarray(getattr(result, key), dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        at = float(np.interp(1.5, sep, ref) / np.interp(1.5, sep, cur))
        band = (sep >= 1.6) & (sep <= 3.0)
        g_band = float(np.mean(ref[band] / cur[band])) if band.any() else float("nan")
    return at, g_band


# ---------------------------------------------------------------------------- formatting
def _pct(x: Optional[float], digits: int = 3) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "-"
    return f"{100 * x:.{digits}g} %" if abs(100 * x) < 1 else f"{100 * x:.2f} %"


def _nm(x: Optional[float]) -> str:
    return "-" if x is None else f"{x:.1f}"


def _gain(x: Optional[float]) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"x{x:.3g}"


def _bmw(values) -> str:
    return " / ".join(f"{float(v):.1f}" for v in values)


def _stroke(r: EvaluationResult) -> str:
    """``k / n``: summary frames (static: episodes, by their last frame) with the DM command of some
    mode at its stroke limit (``metadata["stroke_clipped_frames"]``), of ``n``; ``-`` if not measured."""
    k = r.metadata.get("stroke_clipped_frames")
    return "-" if k is None else f"{k} / {r.metadata.get('n_summary_frames', '?')}"


def comparison_table(results: Sequence[EvaluationResult], experiment: Optional[Experiment] = None) -> str:
    """Markdown table, one row per agent; with ``experiment``, the paper's numbers beside them."""
    results = list(results)
    has_cl = any(r.coronagraphic_light_mean is not None for r in results)
    static = results[0].protocol == "static"
    open_loop = next((r for r in results if agent_kind(r) == "open-loop"), None)
    cols = ["agent", "Strehl mean"]
    paper = dict(experiment.paper) if experiment is not None else {}
    metric = experiment.metric if experiment is not None else None
    if metric == "strehl":
        cols.append("paper Strehl")
    if has_cl:
        cols.append("coronagraphic light mean")
        if metric == "coronagraphic_light":
            cols.append("paper coro. light")
    if metric == "contrast_gain" or (has_cl and open_loop is not None and not static):
        cols += ["contrast gain @1.5 l/D", "gain 1.6-3 l/D"]
        if metric == "contrast_gain":
            cols += ["paper gain @1.5 / 1.6-3"]
    cols += ["residual RMS median (nm)", "control-space RMS median (nm)"]
    if static:
        cols.append("control-space RMS best / median / worst (nm)")
        if experiment is not None and any("rms_control_bmw" in v for v in paper.values()):
            cols.append("paper control RMS b / m / w (nm)")
    cols += [f"{'episodes' if static else 'frames'} at DM stroke", "reward mean", "predict (ms)", "wall (s)"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "|".join(["---"] + ["---:"] * (len(cols) - 1)) + "|"]
    for r in results:
        kind = agent_kind(r)
        ref = paper.get(kind, {})
        cells = [r.agent, _pct(r.strehl_mean, 4)]
        if metric == "strehl":
            cells.append(_pct(ref.get("strehl"), 4) if "strehl" in ref else "-")
        if has_cl:
            cells.append(_pct(r.coronagraphic_light_mean))
            if metric == "coronagraphic_light":
                cells.append(_pct(ref.get("coronagraphic_light")) if "coronagraphic_light" in ref else "-")
        if "contrast gain @1.5 l/D" in cols:
            if open_loop is not None:
                g15, gb = contrast_gain(r, open_loop)
                cells += [_gain(g15), _gain(gb)]
            else:
                cells += ["-", "-"]
            if metric == "contrast_gain":
                cells.append(f"{_gain(ref['gain_1.5'])} / {'~' if kind == 'po4ncpa' else ''}{_gain(ref['gain_band'])}"
                             if "gain_1.5" in ref else "-")
        cells += [_nm(r.residual_rms_nm_median), _nm(r.residual_rms_control_nm_median)]
        if static:
            cells.append(_bmw(r.best_median_worst("residual_rms_control_nm")))
            if "paper control RMS b / m / w (nm)" in cols:
                cells.append(_bmw(ref["rms_control_bmw"]) if "rms_control_bmw" in ref else "-")
        cells += [_stroke(r), f"{r.reward_mean:.4g}", f"{r.metadata.get('predict_time_ms_mean', float('nan')):.3f}",
                  f"{r.metadata.get('wall_time_s', float('nan')):.2f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def sweep_table(values: Sequence[float], results: Mapping[str, Sequence[EvaluationResult]],
                paper_rms: Optional[Mapping[float, float]] = None) -> str:
    """Markdown table of a sweep over r0: one row per (r0, agent); an agent not run at an r0
    (None there) has no row."""
    lines = ["| r0 (m) | agent | Strehl mean | residual RMS median (nm) | paper median RMS (nm) | "
             "control-space RMS median (nm) | frames at DM stroke | reward mean | wall (s) |",
             "|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
    for k, v in enumerate(values):
        for lab, rs in results.items():
            r = rs[k]
            if r is None:
                continue
            p = "-"
            if paper_rms is not None and agent_kind(r) == "open-loop" and float(v) in paper_rms:
                p = f"{paper_rms[float(v)]:.0f}"
            lines.append(f"| {v:g} | {lab} | {_pct(r.strehl_mean, 4)} | {_nm(r.residual_rms_nm_median)} | {p} | "
                         f"{_nm(r.residual_rms_control_nm_median)} | {_stroke(r)} | {r.reward_mean:.4g} | "
                         f"{r.metadata.get('wall_time_s', float('nan')):.2f} |")
    return "\n".join(lines)
