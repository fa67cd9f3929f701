"""Figures as PNG files (matplotlib, headless "Agg" backend), written atomically.

- :func:`plot_cost_history`: open-loop cost per iteration (``d2c train --plot``);
- :func:`plot_noise`: terminal error (mean and spread) vs noise level, the
  paper's Fig. 2 (``d2c evaluate --plot``, ``d2c compare``);
- :func:`plot_learning`: noiseless cost (relative to D2C's) vs training time,
  log-log, the paper's Fig. 1 (``d2c compare``).
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Sequence

import numpy as np

from d2c import fileio

COLORS = {"D2C closed loop": "tab:blue", "D2C open loop": "tab:green", "D2C replanning": "tab:purple", "DDPG": "tab:red",
          "TD3": "tab:orange", "SAC": "tab:brown", "D2C": "tab:blue"}


def _figure(width: float = 6.4, height: float = 4.4):
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt.subplots(figsize=(width, height), dpi=120)


def _save(fig, path: str | Path) -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png")
    plt.close(fig)
    fileio.write_bytes(path, buf.getvalue())
    return path


def plot_cost_history(history: Sequence[float], path: str | Path, title: str = "") -> Path:
    """Open-loop cost after every iteration (iteration 0: the initial guess), log cost axis."""
    h = np.asarray(history, dtype=float)
    if h.size == 0:
        raise ValueError("no cost history to plot")
    fig, ax = _figure()
    ax.plot(np.arange(h.size), h, marker="o" if h.size <= 60 else None, ms=3, color="tab:blue")
    if np.all(h > 0):
        ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("open-loop cost")
    ax.set_title(title or "D2C open-loop cost per iteration")
    ax.grid(True, which="both", alpha=0.3)
    return _save(fig, path)


def noise_curve(evaluation: dict, loop: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(levels, mean, std) of one loop of an evaluation dict (NaN where every run diverged)."""
    levels, mean, std = [], [], []
    for e in evaluation["levels"]:
        s = e[loop]
        levels.append(e["noise"])
        mean.append(np.nan if s["mean"] is None else s["mean"])
        std.append(np.nan if s["std"] is None else s["std"])
    return np.asarray(levels), np.asarray(mean), np.asarray(std)


def plot_noise(curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]], path: str | Path, title: str = "",
               runs: int | None = None) -> Path:
    """Terminal error mean (line) and mean +- std (band) vs noise level in % of max |ubar|."""
    if not curves:
        raise ValueError("no noise curves to plot")
    fig, ax = _figure()
    for name, (levels, mean, std) in curves.items():
        x = 100.0 * np.asarray(levels)
        c = COLORS.get(name)
        ax.plot(x, mean, marker="o", ms=3, label=name, color=c)
        ax.fill_between(x, np.maximum(mean - std, 0.0), mean + std, alpha=0.2, color=c, linewidth=0)
    ax.set_xlabel("noise level (% of the maximum nominal control)")
    ax.set_ylabel("terminal error (mean ± std)")
    ax.set_title(title or "Terminal error vs process noise")
    ax.set_ylim(bottom=0.0)
    ax.grid(True, alpha=0.3)
    ax.legend(title=f"{runs} runs per level" if runs else None)
    return _save(fig, path)


def plot_learning(curves: dict[str, tuple], path: str | Path, title: str = "", legend_title: str | None = None) -> Path:
    """Noiseless episode cost relative to D2C's final cost vs training seconds, log-log (the paper's Fig. 1).

    Args:
        curves: name -> (seconds, cost fraction, low, high); low / high (or None) bound a band, e.g. the
            spread over seeds. Points at t <= 0 cannot show on a log axis and are left out.
    """
    if not curves:
        raise ValueError("no training curves to plot")
    fig, ax = _figure()
    for name, (t, frac, low, high) in curves.items():
        t, frac = np.asarray(t, dtype=float), np.asarray(frac, dtype=float)
        keep = (t > 0) & np.isfinite(frac) & (frac > 0)
        c = COLORS.get(name)
        ax.plot(t[keep], frac[keep], marker=".", ms=3, lw=1.2, label=name, color=c)
        if low is not None and high is not None:
            ax.fill_between(t[keep], np.asarray(low)[keep], np.asarray(high)[keep], alpha=0.2, color=c, linewidth=0)
    ax.axhline(1.0, color="k", lw=0.8, alpha=0.5)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("training time (s, log scale)")
    ax.set_ylabel("noiseless episode cost / D2C's final cost")
    ax.set_title(title or "Cost during training")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(title=legend_title, fontsize="small", title_fontsize="small")
    return _save(fig, path)
