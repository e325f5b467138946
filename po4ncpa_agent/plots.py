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
                        smooth: int = 50) -> Path:
    """Episode reward and last-step Strehl per training episode (raw and moving average),
    the end of the warm-up marked, optional horizontal reference Strehl lines (e.g. open loop,
    fitting, final evaluation)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ep = np.array([h["episode"] for h in history], float)
    reward = np.array([h["episode_reward"] for h in history], float)
    strehl = np.array([h["strehl_last"] for h in history], float)
    warm = np.array([h.get("warmup", 0.0) for h in history], float)
    wall = np.cumsum([h.get("time_env", 0) + h.get("time_dynamics", 0) + h.get("time_policy", 0)
                      for h in history]) / 60.0
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(8, 6.5), sharex=True)
    ax1.plot(ep, -reward, color="lightsteelblue", lw=0.6, label="raw")
    ax1.plot(ep, _smooth(-reward, smooth), color="navy", lw=1.5, label=f"moving average ({smooth})")
    ax1.set_yscale("log")
    ax1.set_ylabel("negative episode reward")
    ax2.plot(ep, 100 * strehl, color="lightsteelblue", lw=0.6)
    ax2.plot(ep, 100 * _smooth(strehl, smooth), color="navy", lw=1.5,
             label="training episodes, last step")
    colors = ["tab:red", "tab:green", "tab:orange", "tab:purple"]
    for (name, value), c in zip((references or {}).items(), colors):
        ax2.axhline(100 * value, color=c, ls="--", lw=1, label=f"{name}: {100 * value:.2f} %")
    if warm.any() and not warm.all():
        end = ep[np.argmax(warm == 0)]
        for ax in (ax1, ax2):
            ax.axvline(end, color="gray", ls=":", lw=1)
        ax1.text(end, ax1.get_ylim()[1], " end of warm-up", va="top", fontsize=8, color="gray")
    lo = np.nanpercentile(100 * strehl[warm == 0], 1) if (warm == 0).any() else 90
    ax2.set_ylim(max(min(lo, 95.0) - 0.5, 0), 100)
    ax2.set_xlabel("training episode")
    ax2.set_ylabel("Strehl ratio [%]")
    ax2.legend(fontsize=8, loc="lower right")
    ax1.legend(fontsize=8, loc="upper right")
    if len(wall) and wall[-1] > 0:
        sec = ax1.secondary_xaxis("top", functions=(
            lambda x: np.interp(x, ep, wall), lambda m: np.interp(m, wall, ep)))
        sec.set_xlabel("training time: env + dynamics + policy [min]")
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
