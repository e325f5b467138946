"""Figures of :class:`baselines.evaluation.EvaluationResult` objects, in the paper's style.

- :func:`plot_traces`: per-step traces; static protocol: best / median / worst episodes (by
  last-step reward) of each result, as in the paper's Fig. 5; dynamic: the whole long episode.
- :func:`plot_contrast`: raw contrast curves (azimuthal average / ideal peak vs lambda/D) of the
  long-exposure images, one curve per result (Fig. 6, 9, 11).
- :func:`plot_modal_rms`: modal residual RMS per DM mode (Fig. 8).

Every function takes one result or a list of them (compared on the same axes) and returns the
matplotlib ``Figure``; pass ``path`` to save it. matplotlib is imported lazily (Agg backend when
no display is set).
"""

from __future__ import annotations

from typing import Optional, Sequence, Union

import numpy as np

from baselines.evaluation import EvaluationResult

Results = Union[EvaluationResult, Sequence[EvaluationResult]]

__all__ = ["plot_traces", "plot_contrast", "plot_modal_rms"]


def _plt():
    import matplotlib

    if matplotlib.get_backend().lower() not in ("agg", "pdf", "svg") and not _has_display():
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _has_display() -> bool:
    import os

    return bool(os.environ.get("DISPLAY"))


def _as_list(results: Results) -> list[EvaluationResult]:
    return [results] if isinstance(results, EvaluationResult) else list(results)


def _finish(fig, path: Optional[str]):
    fig.tight_layout()
    if path:
        fig.savefig(path, dpi=120)
    return fig


def plot_traces(results: Results, metrics: Sequence[str] = ("reward", "residual_rms_control_nm"),
                path: Optional[str] = None):
    """Per-step traces: best (solid), median (dashed), worst (dotted) episodes of each result."""
    plt = _plt()
    res_list = _as_list(results)
    fig, axes = plt.subplots(1, len(metrics), figsize=(5 * len(metrics), 3.6), squeeze=False)
    for ax, metric in zip(axes[0], metrics):
        for k, res in enumerate(res_list):
            tr = res.trace(metric)
            color = f"C{k}"
            x0 = 1 if metric == "reward" else 0  # rewards belong to frames 1..T
            if res.protocol == "static":
                for idx, style, label in ((res.best_episode, "-", "best"), (res.median_episode, "--", "median"),
                                          (res.worst_episode, ":", "worst")):
                    y = tr[idx]
                    ax.plot(np.arange(x0, x0 + y.size), y, style, color=color, label=f"{res.agent} ({label})")
            else:
                y = tr[0]
                ax.plot(np.arange(x0, x0 + y.size), y, color=color, lw=0.8, label=res.agent)
                ax.axvline(res.discard, color="0.6", lw=0.5)
        ax.set_xlabel("time step")
        ax.set_ylabel(metric.replace("_", " "))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    return _finish(fig, path)


def plot_contrast(results: Results, which: str = "contrast_image", path: Optional[str] = None):
    """Raw contrast curves (``contrast_psf``, ``contrast_image`` or ``contrast_residual``)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 3.8))
    for k, res in enumerate(_as_list(results)):
        y = getattr(res, which)
        if y is None:
            continue
        ax.semilogy(res.separation_lambda_d, np.maximum(np.asarray(y), 1e-12), color=f"C{k}", label=res.agent)
    ax.set_xlabel("separation [lambda/D]")
    ax.set_ylabel(f"raw contrast ({which.replace('contrast_', '')})")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _finish(fig, path)


def plot_modal_rms(results: Results, path: Optional[str] = None):
    """Residual RMS per DM mode (nm) over the summary frames, versus Noll index."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3.8))
    for k, res in enumerate(_as_list(results)):
        ax.semilogy(res.mode_indices, np.maximum(np.asarray(res.modal_rms_nm), 1e-6), "o-", ms=3,
                    color=f"C{k}", label=res.agent)
    ax.set_xlabel("Noll index")
    ax.set_ylabel("modal residual RMS [nm]")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    return _finish(fig, path)
