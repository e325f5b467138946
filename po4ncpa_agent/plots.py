"""Learning-curve figure of a PO4NCPA run (from ``agent.history`` or a checkpoint)."""

from __future__ import annotations

from pathlib import Path
from typing import Any, Sequence

import numpy as np


def _smooth(y: np.ndarray, width: int) -> np.ndarray:
    if len(y) < 2 or width <= 1:
        return y
    width = min(width, len(y))
    kernel = np.ones(width) / width
    pad = np.concatenate([np.full(width - 1, y[0]), y])
    return np.convolve(pad, kernel, mode="valid")


def plot_learning_curve(history: Sequence[dict[str, Any]], path: str | Path, *,
                        references: dict[str, float] | None = None, title: str = "",
                        smooth: int = 50,
                        light_references: dict[str, float] | None = None) -> Path:
    """Episode reward and last-step Strehl per training episode (raw and moving average),
    the end of the warm-up and the switch to continuing episodes (dynamic envs) marked,
    optional horizontal reference Strehl lines (e.g. open loop, fitting, final evaluation);
    on coronagraphic envs a third panel with the last-step coronagraphic light and its
    ``light_references``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = np.array([h["episode"] for h in history], float)
    reward = np.array([h["episode_reward"] for h in history], float)
    strehl = np.array([h["strehl_last"] for h in history], float)
    warm = np.array([h.get("warmup", 0.0) for h in history], float)
    wall_label = "training time: env + dynamics + policy [min]"
    wall = np.cumsum([h.get("time_env", 0) + h.get("time_dynamics", 0) + h.get("time_policy", 0)
                      for h in history]) / 60.0
    train_s = np.array([h.get("train_seconds", np.nan) for h in history], float)
    if len(train_s) and np.isfinite(train_s).all():
        wall, wall_label = train_s / 60.0, "training wall time [min]"
    light = np.array([h.get("coronagraphic_light_last", np.nan) for h in history], float)
    has_light = bool(np.isfinite(light).any())
    # a history may hold the coronagraphic light alone: then no Strehl panel
    has_strehl = bool(np.isfinite(strehl).any()) or not has_light
    panels = 1 + has_strehl + has_light
    fig, axes = plt.subplots(panels, 1, figsize=(8, 2.5 + 2.0 * panels + (panels == 3) * 0.5),
                             sharex=True)
    ax1 = axes[0]
    ax2 = axes[1] if has_strehl else None
    ax1.plot(ep, -reward, color="lightsteelblue", lw=0.6, label="raw")
    ax1.plot(ep, _smooth(-reward, smooth), color="navy", lw=1.5, label=f"moving average ({smooth})")
    ax1.set_yscale("log")
    ax1.set_ylabel("negative episode reward")
    colors = ["tab:red", "tab:green", "tab:orange", "tab:purple"]
    if has_strehl:
        ax2.plot(ep, 100 * strehl, color="lightsteelblue", lw=0.6)
        ax2.plot(ep, 100 * _smooth(strehl, smooth), color="navy", lw=1.5,
                 label="training episodes, last step")
        for (name, value), c in zip((references or {}).items(), colors):
            ax2.axhline(100 * value, color=c, ls="--", lw=1, label=f"{name}: {100 * value:.2f} %")
    if has_light:
        ax3 = axes[-1]
        ax3.plot(ep, 100 * light, color="lightsteelblue", lw=0.6)
        ax3.plot(ep, 100 * _smooth(light, smooth), color="navy", lw=1.5,
                 label="training episodes, last step")
        for (name, value), c in zip((light_references or {}).items(), colors):
            ax3.axhline(100 * value, color=c, ls="--", lw=1, label=f"{name}: {100 * value:.3g} %")
        ax3.set_yscale("log")
        ax3.set_ylabel("coronagraphic light [%]")
        ax3.legend(fontsize=8, loc="upper right")
    if warm.any() and not warm.all():
        end = ep[np.argmax(warm == 0)]
        for ax in axes:
            ax.axvline(end, color="gray", ls=":", lw=1)
        ax1.text(end, ax1.get_ylim()[1], " end of warm-up", va="top", fontsize=8, color="gray")
    flat = np.array([h.get("flatten_dm", 1.0) for h in history], float)
    if flat.any() and not flat.all():  # the dynamic envs' continuing schedule
        switch = ep[np.argmax(flat == 0)]
        for ax in axes:
            ax.axvline(switch, color="tab:brown", ls=":", lw=1)
        ax1.text(switch, ax1.get_ylim()[1], " continuing episodes", va="top", fontsize=8,
                 color="tab:brown")
    if has_strehl:
        lo = np.nanpercentile(100 * strehl[warm == 0], 1) if (warm == 0).any() else 90
        ax2.set_ylim(max(min(lo, 95.0) - 0.5, 0), 100)
        ax2.set_ylabel("Strehl ratio [%]")
        ax2.legend(fontsize=8, loc="lower right")
    axes[-1].set_xlabel("training episode")
    ax1.legend(fontsize=8, loc="upper right")
    if len(wall) and wall[-1] > 0:
        sec = ax1.secondary_xaxis("top", functions=(
            lambda x: np.interp(x, ep, wall), lambda m: np.interp(m, wall, ep)))
        sec.set_xlabel(wall_label)
        # the mapping is clamped at the last episode: ticks past the end would pile up there
        from matplotlib.ticker import MaxNLocator
        ticks = MaxNLocator(7).tick_values(0.0, float(wall[-1]))
        sec.set_xticks(ticks[(ticks >= 0) & (ticks <= wall[-1])])
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
