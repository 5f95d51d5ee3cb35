"""PCG convergence figure: relative residual against iteration and wall time."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .base import new_figure, save_png

__all__ = ["plot_convergence"]


def _residuals(history):
    """-> (residual (n,), time (n,) [s] or None) from floats or dicts."""
    h = list(history)
    if h and isinstance(h[0], Mapping):
        res = np.array([float(e["residual"]) for e in h])
        t = (np.array([float(e["time"]) for e in h])
             if all("time" in e for e in h) else None)
        return res, t
    return np.asarray(h, dtype=np.float64).ravel(), None


def plot_convergence(path, history, tol: float | None = None) -> Path:
    """PCG convergence: relative residual ‖r_k‖/‖b‖ vs iteration k (log y).

    ``history`` : a sequence of floats (entry k after k iterations), or of dicts with key
    ``"residual"`` and optionally ``"time"`` [s, since the start]: when every entry has
    a time, a second panel shows the residual vs wall time. A mapping ``{label:
    history}`` overlays several runs. ``tol`` draws the stopping threshold. Returns the
    path of the PNG, written atomically.
    """
    runs = dict(history) if isinstance(history, Mapping) else {None: history}
    data = {lab: _residuals(h) for lab, h in runs.items()}
    timed = bool(data) and all(t is not None for _, t in data.values())
    fig = new_figure((9.0 if timed else 5.0, 3.6))
    axes = fig.subplots(1, 2 if timed else 1, squeeze=False)[0]
    for c, (lab, (res, t)) in enumerate(data.items()):
        axes[0].plot(np.arange(res.size), res, color=f"C{c}", marker=".", label=lab)
        if timed:
            axes[1].plot(t, res, color=f"C{c}", marker=".", label=lab)
    xlabels = ("iteration", "time [s]")
    for ax, xl in zip(axes, xlabels):
        ax.set_yscale("log")
        ax.set_xlabel(xl)
        ax.set_ylabel("‖r‖ / ‖b‖")
        ax.grid(True, which="both", alpha=0.3)
        if tol is not None:
            ax.axhline(tol, color="k", ls="--", lw=0.8, label="tolerance")
    if any(lab is not None for lab in data) or tol is not None:
        axes[0].legend(fontsize=8)
    fig.suptitle("PCG convergence", fontsize=10)
    return save_png(fig, path)
