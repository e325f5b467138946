"""Figures of ``ncpa-bench`` (PNG, matplotlib Agg), drawn from :class:`EvaluationResult` objects.

Every figure carries a title naming the env and protocol, axis labels with units and a legend
naming the agents, so that it reads without the code:

- :func:`plot_traces`: per-step reward, Strehl (or coronagraphic light) and residual RMS (total
  and in the DM control space). Static protocol: the best / median / worst episode of each
  agent (ranked by last-step reward). Dynamic protocol: the whole long episode.
- :func:`plot_long_exposure`: the long-exposure PSFs (and post-coronagraph images) side by side,
  log colour scale shared per row, axes in lambda/D; below them the residual against the
  unaberrated image (``|long exposure - ideal|``), where the agents differ (near the diffraction
  limit the PSFs themselves look alike).
- :func:`plot_contrast`: raw contrast curves (azimuthal average / ideal peak) versus separation in
  lambda/D, log y; the diffraction-limited (unaberrated) curve for comparison, and the azimuthal
  profile of the residual ``|long exposure - ideal|``. Each agent has its own line style and
  marker, and the agents drawn first are drawn wider, so that coinciding curves stay visible.
- :func:`plot_modal_rms`: residual RMS of each DM mode, x = Noll index; the legend says how many
  summary frames (static: episodes) had the DM at its stroke limit, where even the fitting oracle
  leaves a residual.
- :func:`plot_sweep`: Strehl and residual RMS versus a swept env parameter (the r0 sweep).
"""

from __future__ import annotations

import os
from typing import Mapping, Optional, Sequence

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.colors import LogNorm  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from ncpa_gym.evaluation import EvaluationResult, radial_profile  # noqa: E402

__all__ = [
    "agent_colors",
    "plot_traces",
    "plot_long_exposure",
    "plot_contrast",
    "plot_modal_rms",
    "plot_sweep",
    "plot_all",
]

_FIXED = {"open-loop": "tab:gray", "fitting": "tab:green", "fitting-delay": "tab:orange"}
_CYCLE = ["tab:blue", "tab:red", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan"]
DPI = 110
RMS_FLOOR_NM = 0.01  # residuals below this (an oracle's numerical zero) are drawn at it on log axes


_LINESTYLES = ("-", "--", "-.", ":", (0, (5, 1, 1, 1, 1, 1)))
_MARKERS = "osD^vP*X"


def _line_style(k: int, n: int) -> dict:
    """Line style, marker and width of the ``k``-th of ``n`` agents: each its own dash and marker,
    the first drawn widest and lowest, so that the later ones show on top of coinciding curves."""
    widen = (n - 1 - k) / max(n - 1, 1)
    return {"ls": _LINESTYLES[k % len(_LINESTYLES)], "marker": _MARKERS[k % len(_MARKERS)],
            "lw": 1.2 + 2.2 * widen, "ms": 3.5 + 4.0 * widen, "zorder": 2 + k, "alpha": 0.9}


def _stroke_text(r: EvaluationResult) -> Optional[str]:
    """``"52 of 500 episodes at the DM stroke"`` (static) / ``"... frames ..."``, from the result's
    metadata; None when the evaluation did not measure it."""
    k = r.metadata.get("stroke_clipped_frames")
    if k is None:
        return None
    what = "episodes" if r.protocol == "static" else "summary frames"
    return f"{k} of {r.metadata.get('n_summary_frames', '?')} {what} at the DM stroke"


def agent_colors(labels: Sequence[str]) -> dict[str, str]:
    """A stable colour per agent: references fixed, learned agents from a cycle."""
    colors, k = {}, 0
    for lab in labels:
        if lab in _FIXED:
            colors[lab] = _FIXED[lab]
        else:
            colors[lab] = _CYCLE[k % len(_CYCLE)]
            k += 1
    return colors


def _run_text(r: EvaluationResult) -> str:
    if r.protocol == "static":
        return f"static protocol, {r.n_episodes} episodes x {r.n_steps} steps, seed {r.seed}"
    return f"dynamic protocol, one episode of {r.n_steps} steps (summaries from frame {r.discard}), seed {r.seed}"


def _save(fig, path: str) -> str:
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path


def _positive_floor(values: np.ndarray, default: float = 1e-12) -> float:
    v = np.asarray(values, dtype=np.float64)
    v = v[np.isfinite(v) & (v > 0)]
    return float(v.min()) if v.size else default


# ---------------------------------------------------------------------------- traces
def _trace_panels(results: Sequence[EvaluationResult]) -> list[tuple[str, str, float, str]]:
    """(trace name, y label, scale factor, y scale) of the trace panels."""
    has_cl = any(r.coronagraphic_light is not None for r in results)
    second = ("coronagraphic_light", "coronagraphic light (% of ideal PSF flux)", 100.0, "logcl") if has_cl \
        else ("strehl", "Strehl ratio (%)", 100.0, "linear")
    return [
        ("reward", "reward = -sum(o^2) of the frame", 1.0, "linear"),
        second,
        ("residual_rms_nm", "residual wavefront RMS, total (nm)", 1.0, "log"),
        ("residual_rms_control_nm", "residual RMS in DM control space (nm)", 1.0, "log"),
    ]


def plot_traces(results: Sequence[EvaluationResult], path: str, title: Optional[str] = None) -> str:
    """Per-step traces: best / median / worst episode (static) or the long episode (dynamic)."""
    results = list(results)
    labels = [r.agent for r in results]
    colors = agent_colors(labels)
    panels = _trace_panels(results)
    dynamic = results[0].protocol == "dynamic"
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5), sharex=True)
    styles = (("best", "--", 1.2), ("median", "-", 1.8), ("worst", ":", 1.6))
    n_agents = len(results)
    for ax, (name, ylabel, scale, yscale) in zip(axes.ravel(), panels):
        all_vals = []
        for k, r in enumerate(results):
            widen = 1.0 + 0.7 * (n_agents - 1 - k) / max(n_agents - 1, 1)  # earlier agents drawn wider, below
            if getattr(r, name) is None:
                continue
            tr = r.trace(name) * scale
            offset = 1 if name == "reward" else 0  # reward[t-1] belongs to frame t
            x = np.arange(tr.shape[1]) + offset
            if dynamic:
                y = np.maximum(tr[0], RMS_FLOOR_NM) if yscale == "log" else tr[0]
                ax.plot(x, y, color=colors[r.agent], lw=0.9 * widen, alpha=0.9)
                all_vals.append(tr[0])
            else:
                for rank, ls, lw in styles:
                    ep = getattr(r, f"{rank}_episode")
                    y = np.maximum(tr[ep], RMS_FLOOR_NM) if yscale == "log" else tr[ep]
                    ax.plot(x, y, color=colors[r.agent], ls=ls, lw=lw * widen, alpha=0.95)
                    all_vals.append(tr[ep])
        if yscale == "log":
            ax.set_yscale("log")
            vals = np.concatenate(all_vals) if all_vals else np.ones(1)
            if np.any(vals < RMS_FLOOR_NM):
                ylabel = f"{ylabel}\n(values < {RMS_FLOOR_NM:g} nm drawn at {RMS_FLOOR_NM:g} nm)"
        elif yscale == "logcl":
            ax.set_yscale("log")
        ax.set_ylabel(ylabel)
        ax.grid(True, which="both", alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
        if dynamic and results[0].discard > 0:
            ax.axvline(results[0].discard, color="k", lw=0.8, ls="-.", alpha=0.6)
    xlabel = "step (frame; 0 = reset with a flat DM)" if not dynamic else \
        "step (frame at 10 Hz; 0 = reset with a flat DM)"
    for ax in axes[-1]:
        ax.set_xlabel(xlabel)
    handles = [Line2D([], [], color=colors[lab], lw=2.5, label=lab) for lab in labels]
    extra = []
    if dynamic:
        if results[0].discard > 0:
            extra.append(Line2D([], [], color="k", ls="-.", lw=0.8,
                                label=f"summaries start (frame {results[0].discard})"))
    else:
        extra = [Line2D([], [], color="k", ls=ls, lw=lw, label=f"{rank} episode (by last-step reward)")
                 for rank, ls, lw in styles]
    leg = fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 6), frameon=False,
                     bbox_to_anchor=(0.5, 0.025), title="agents", title_fontsize=9)
    fig.add_artist(leg)
    if extra:
        fig.legend(handles=extra, loc="lower center", ncol=len(extra), frameon=False,
                   bbox_to_anchor=(0.5, -0.02), fontsize=9)
    for ax in axes.ravel():
        ax.set_xlim(-0.02 * results[0].n_steps, results[0].n_steps * 1.02)
    what = "best / median / worst episode" if not dynamic else "per-step traces of the long episode"
    fig.suptitle(title or f"{results[0].env_id}: {what}\n{_run_text(results[0])}", fontsize=12)
    fig.tight_layout(rect=(0, 0.09, 1, 1))
    return _save(fig, path)


# ---------------------------------------------------------------------------- long exposure
def _default_grid(n: int) -> np.ndarray:
    return (np.arange(n) - (n - 1) / 2) / 3.0


def _has_ideal(ideal) -> bool:
    """Whether the unaberrated image is worth subtracting (a perfect coronagraph leaves nothing)."""
    return ideal is not None and float(np.max(ideal)) > 1e-9


def plot_long_exposure(results: Sequence[EvaluationResult], path: str, grid_lambda_d=None,
                       title: Optional[str] = None, ideal_image=None) -> str:
    """Long-exposure PSFs side by side (one column per agent); a row of post-coronagraph images on
    coronagraphic envs; and, given the env's unaberrated image ``ideal_image``
    (``env.unwrapped.ideal_image``: the ideal PSF on SI, the unaberrated coronagraphic image on
    VVC), a row of the residual ``|long exposure - ideal_image|``, where the agents' differences
    show. Log colour scale shared along each row."""
    results = list(results)
    coronagraphic = any(r.coronagraphic_light is not None for r in results)
    ideal = None if ideal_image is None else np.asarray(ideal_image, dtype=np.float64)
    rows = [("long_exposure_psf", "non-coronagraphic PSF", None)]
    if coronagraphic:
        rows.append(("long_exposure_image", "post-coronagraph image", None))
    if _has_ideal(ideal):
        rows.append(("long_exposure_image" if coronagraphic else "long_exposure_psf",
                     "|image - unaberrated image|" if coronagraphic else "|PSF - unaberrated PSF|", ideal))
    n = len(results)
    psf0 = np.asarray(results[0].long_exposure_psf)
    grid = np.asarray(grid_lambda_d if grid_lambda_d is not None else _default_grid(psf0.shape[0]))
    half = (grid[1] - grid[0]) / 2
    extent = (grid[0] - half, grid[-1] + half, grid[0] - half, grid[-1] + half)
    fig, axes = plt.subplots(len(rows), n, figsize=(3.4 * n + 1.6, 3.9 * len(rows) + 0.9), squeeze=False,
                             layout="constrained")
    for i, (key, row_name, subtract) in enumerate(rows):
        imgs = [np.asarray(getattr(r, key), dtype=np.float64) for r in results]
        if subtract is not None:
            imgs = [np.abs(im - subtract) for im in imgs]
        vmax = max(float(np.max(im)) for im in imgs)
        depth = 1e-4 if subtract is not None else 1e-7  # residuals: four decades, not the pixels' noise
        vmin = max(_positive_floor(np.concatenate([im.ravel() for im in imgs]), vmax * depth), vmax * depth)
        norm = LogNorm(vmin=vmin, vmax=vmax)
        im_handle = None
        for j, (r, im) in enumerate(zip(results, imgs)):
            ax = axes[i, j]
            im_handle = ax.imshow(np.clip(im, vmin, None), origin="lower", extent=extent, norm=norm,
                                  cmap="inferno", interpolation="nearest")
            if subtract is not None:
                sub = f"residual: sum {np.sum(im):.3g}, max {np.max(im):.3g}"
            elif key == "long_exposure_psf":
                sub = f"long-exposure Strehl {100 * r.strehl_long_exposure:.2f} %"
            else:
                cl = r.coronagraphic_light_mean
                sub = "coronagraphic light " + ("-" if cl is None else f"{100 * cl:.3g} %")
            ax.set_title(f"{r.agent}\n{row_name}\n{sub}" if i == 0 else f"{row_name}\n{sub}", fontsize=9)
            if i == len(rows) - 1:
                ax.set_xlabel("x (lambda/D)")
            if j == 0:
                ax.set_ylabel("y (lambda/D)")
        cb = fig.colorbar(im_handle, ax=list(axes[i]), fraction=0.04, pad=0.02, shrink=0.9)
        cb.set_label("intensity / ideal PSF peak")
    what = "long-exposure PSF" + (" and post-coronagraph image" if coronagraphic else "")
    if _has_ideal(ideal):
        what += ", and the residual against the unaberrated one"
    fig.suptitle(title or f"{results[0].env_id}: {what} (log scale)\n{_run_text(results[0])}", fontsize=11)
    return _save(fig, path)


# ---------------------------------------------------------------------------- contrast
def plot_contrast(results: Sequence[EvaluationResult], path: str, ideal_image=None, grid_lambda_d=None,
                  title: Optional[str] = None) -> str:
    """Raw contrast (azimuthal average / ideal peak) versus separation, log y.

    Panels: the non-coronagraphic PSF; on coronagraphic envs the post-coronagraph image too; the
    residual against the unaberrated image where there is one (``ideal_image``, the env's
    ``env.unwrapped.ideal_image``): on SI ``|PSF - ideal PSF|``, which shows the agents apart where
    the PSFs themselves all follow the diffraction pattern; on VVC the results' ``contrast_residual``
    ``|image - unaberrated image|`` (the paper's raw residual contrast). The unaberrated curve is
    drawn in black. Each agent has its own line style and marker (the first drawn widest).
    """
    results = list(results)
    colors = agent_colors([r.agent for r in results])
    coronagraphic = any(r.coronagraphic_light is not None for r in results)
    ideal = None if ideal_image is None else np.asarray(ideal_image, dtype=np.float64)
    grid = None
    if ideal is not None:
        grid = np.asarray(grid_lambda_d if grid_lambda_d is not None else _default_grid(ideal.shape[0]))
    panels = [("contrast_psf", "non-coronagraphic PSF")]
    if coronagraphic:
        panels.append(("contrast_image", "post-coronagraph image"))
        residual_ok = all(r.contrast_residual is not None for r in results)
        if residual_ok and _has_ideal(ideal):
            panels.append(("contrast_residual", "|image - unaberrated image| (raw residual)"))
    elif _has_ideal(ideal):
        panels.append(("psf_residual", "|PSF - unaberrated PSF| (raw residual)"))

    def curve(r: EvaluationResult, key: str) -> tuple[np.ndarray, np.ndarray]:
        if key == "psf_residual":
            return radial_profile(np.abs(np.asarray(r.long_exposure_psf, dtype=np.float64) - ideal), grid)
        return np.asarray(r.separation_lambda_d), np.asarray(getattr(r, key), dtype=np.float64)

    fig, axes = plt.subplots(1, len(panels), figsize=(6.0 * len(panels), 4.8), squeeze=False)
    n = len(results)
    for ax, (key, name) in zip(axes[0], panels):
        for k, r in enumerate(results):
            sep, y = curve(r, key)
            ax.plot(sep, np.where(y > 0, y, np.nan), color=colors[r.agent], label=r.agent, **_line_style(k, n))
        # the unaberrated reference: the ideal PSF is the SI ideal image; the ideal coronagraphic
        # image only on the image panel
        if ideal is not None and grid is not None:
            draw = (key == "contrast_image") or (key == "contrast_psf" and not coronagraphic)
            if draw and _has_ideal(ideal):
                s, prof = radial_profile(ideal, grid)
                ax.plot(s, np.where(prof > 0, prof, np.nan), color="k", lw=1.2, ls="--", zorder=2 + n,
                        label="unaberrated (diffraction only)")
        ax.set_yscale("log")
        ax.set_xlabel("separation (lambda/D)")
        ax.set_ylabel("raw contrast (azimuthal mean / ideal PSF peak)")
        ax.set_title(name, fontsize=10)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title or f"{results[0].env_id}: raw contrast of the long exposure\n{_run_text(results[0])}",
                 fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------- modal RMS
def plot_modal_rms(results: Sequence[EvaluationResult], path: str, title: Optional[str] = None) -> str:
    """Residual RMS of each DM mode over the summary frames (x = Noll index, log y).

    The legend gives, per agent, the summary frames (static: episodes) with the DM command of some
    mode at its stroke limit (``metadata["stroke_clipped_frames"]``): an oracle's residual comes
    from those alone."""
    results = list(results)
    colors = agent_colors([r.agent for r in results])
    fig, ax = plt.subplots(figsize=(11, 4.8))
    allv = np.concatenate([np.asarray(r.modal_rms_nm, dtype=np.float64) for r in results])
    floor = 2 * RMS_FLOOR_NM
    any_zero = np.any(allv < RMS_FLOOR_NM)
    n = len(results)
    for k, r in enumerate(results):
        # a small horizontal dodge and shrinking markers keep coinciding agents visible
        noll = np.asarray(r.mode_indices, dtype=np.float64) + 0.12 * (k - (n - 1) / 2)
        y = np.asarray(r.modal_rms_nm, dtype=np.float64)
        stroke = _stroke_text(r)
        ax.plot(noll, np.maximum(y, floor * 0.5) if any_zero else y, color=colors[r.agent],
                marker=_MARKERS[k % len(_MARKERS)], ms=6 - 3 * k / max(n - 1, 1), lw=1.2,
                label=r.agent if stroke is None else f"{r.agent} ({stroke})")
    ax.set_yscale("log")
    ax.set_xlabel("Zernike mode (Noll index)")
    ax.set_ylabel("residual modal RMS (nm of wavefront)")
    notes = []
    if any_zero:
        notes.append(f"values < {RMS_FLOOR_NM:g} nm drawn at {RMS_FLOOR_NM:g} nm")
    if any(r.metadata.get("stroke_clipped_frames") for r in results):
        notes.append("at the DM stroke: the command of some mode at its limit z_max = 3 std of its NCPA, "
                     "where even the fitting oracle leaves a residual")
    ax.grid(True, which="both", alpha=0.3)
    leg = ax.legend(fontsize=8, ncol=min(len(results), 2), loc="upper center", bbox_to_anchor=(0.5, -0.13),
                    frameon=False)
    if notes:
        ax.annotate("\n".join(notes), xy=(0.0, 0.0), xycoords=leg, xytext=(0, -4), textcoords="offset points",
                    va="top", fontsize=8, alpha=0.8, annotation_clip=False)
    frames = "last frame of each episode" if results[0].protocol == "static" else \
        f"frames {results[0].discard}-{results[0].n_steps}"
    ax.set_title(title or f"{results[0].env_id}: residual RMS per DM mode (over the {frames})\n"
                          f"{_run_text(results[0])}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------- sweep
def plot_sweep(values: Sequence[float], results: Mapping[str, Sequence[EvaluationResult]], path: str,
               parameter: str = "r0", unit: str = "m", paper_rms: Optional[Sequence[float]] = None,
               title: Optional[str] = None) -> str:
    """Strehl and residual RMS versus a swept parameter, one line per agent.

    ``results[agent][k]`` is the result at ``values[k]`` (None: not run there); ``paper_rms``:
    the paper's median residual RMS (nm) at the same values, drawn as black crosses.
    """
    x = np.asarray(values, dtype=np.float64)
    colors = agent_colors(list(results))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.8))
    zero_ctrl: list[str] = []
    for lab, all_rs in results.items():
        run = [k for k, r in enumerate(all_rs) if r is not None]  # an agent may miss some values
        xs, rs = x[run], [all_rs[k] for k in run]
        s = [100 * r.strehl_mean for r in rs]
        a1.plot(xs, s, color=colors[lab], marker="o", lw=1.8, label=lab)
        a2.plot(xs, [r.residual_rms_nm_median for r in rs], color=colors[lab], marker="o", lw=1.8,
                label=f"{lab}: total")
        ctrl = np.array([r.residual_rms_control_nm_median for r in rs])
        if np.any(ctrl >= RMS_FLOOR_NM):
            a2.plot(xs, np.maximum(ctrl, RMS_FLOOR_NM), color=colors[lab], marker="s", lw=1.0, ls="--",
                    label=f"{lab}: control space")
        else:
            zero_ctrl.append(lab)
    if paper_rms is not None:
        a2.plot(x, paper_rms, "kx", ms=9, mew=2, ls="none", label="paper: median NCPA RMS")
    for ax in (a1, a2):
        ax.set_xscale("log")
        ax.set_xticks(x)
        ax.set_xticklabels([f"{v:g}" for v in x])
        ax.minorticks_off()
        ax.invert_xaxis()
        ax.set_xlabel(f"{parameter} ({unit}); stronger aberrations to the right")
        ax.grid(True, which="both", alpha=0.3)
    a1.set_ylabel("Strehl ratio (%), mean over summary frames")
    a1.set_title("Strehl ratio")
    a1.legend(fontsize=9)
    a2.set_yscale("log")
    a2.set_ylabel("residual wavefront RMS (nm), median")
    a2.set_title("residual RMS (solid: total, dashed: DM control space)")
    if zero_ctrl:
        a2.text(0.01, 0.02, f"control-space RMS < {RMS_FLOOR_NM:g} nm (not drawn): {', '.join(zero_ctrl)}",
                transform=a2.transAxes, fontsize=8, alpha=0.8)
    a2.legend(fontsize=7, ncol=2)
    first = next(iter(results.values()))[0]
    fig.suptitle(title or f"{first.env_id}: sweep over {parameter}\n{_run_text(first)}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


def plot_robustness(values: Sequence[float], results: Mapping[str, Sequence[EvaluationResult]], path: str,
                    error: str, unit: str, metric: str, metric_label: str) -> str:
    """The env's metric (``metric``, an :class:`EvaluationResult` attribute, in %) and the residual
    RMS versus the magnitude of one bench error, one line per agent (``results[agent][k]`` at
    ``values[k]``)."""
    x = np.asarray(values, dtype=np.float64)
    colors = agent_colors(list(results))
    fig, (a1, a2) = plt.subplots(1, 2, figsize=(13, 4.8))
    for lab, rs in results.items():
        a1.plot(x, [100 * getattr(r, metric) for r in rs], color=colors[lab], marker="o", lw=1.8, label=lab)
        a2.plot(x, [r.residual_rms_nm_median for r in rs], color=colors[lab], marker="o", lw=1.8, label=lab)
    if metric != "strehl_mean":
        a1.set_yscale("log")
    a2.set_yscale("log")
    for ax in (a1, a2):
        ax.set_xticks(x)
        ax.set_xlabel(f"{error} ({unit})")
        ax.grid(True, which="both", alpha=0.3)
    a1.set_ylabel(f"{metric_label}, mean over summary frames")
    a1.set_title(metric_label)
    a1.legend(fontsize=8)
    a2.set_ylabel("residual wavefront RMS (nm), median")
    a2.set_title("residual RMS (the true residual phase)")
    first = next(iter(results.values()))[0]
    fig.suptitle(f"{first.env_id}: controllers calibrated from the nominal design, bench with {error}\n"
                 f"{_run_text(first)}", fontsize=11)
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------- all of one run
def plot_all(results: Sequence[EvaluationResult], outdir: str, ideal_image=None, grid_lambda_d=None,
             prefix: str = "") -> list[str]:
    """The four standard figures of a comparison; returns their paths."""
    results = list(results)
    return [
        plot_traces(results, os.path.join(outdir, f"{prefix}traces.png")),
        plot_long_exposure(results, os.path.join(outdir, f"{prefix}long_exposure.png"), grid_lambda_d,
                           ideal_image=ideal_image),
        plot_contrast(results, os.path.join(outdir, f"{prefix}contrast.png"), ideal_image, grid_lambda_d),
        plot_modal_rms(results, os.path.join(outdir, f"{prefix}modal_rms.png")),
    ]
