"""The outer steps of a component map-making fit: β_d tried at each step, and the profile
χ²(β_d) they trace."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import new_figure, save_png

__all__ = ["plot_beta_history"]


def plot_beta_history(path, beta, chi2_per_sample, beta_fit=None, beta_true=None) -> Path:
    """β_d against the outer step (left) and χ² per sample minus its smallest value against
    β_d (right, the profile of the fit, log scale where positive).

    beta : (nstep,) β_d tried at each outer step, in order; chi2_per_sample : (nstep,)
    the χ² per sample of each (dimensionless). beta_fit : the β_d found; beta_true : the
    β_d of the simulated sky (each drawn as a line when given). Returns the path of the
    PNG, written atomically."""
    beta = np.asarray(beta, np.float64)
    chi2 = np.asarray(chi2_per_sample, np.float64)
    if beta.shape != chi2.shape or beta.ndim != 1 or beta.size == 0:
        raise ValueError(f"beta, chi2_per_sample: one value per outer step (got shapes "
                         f"{beta.shape} and {chi2.shape})")
    fig = new_figure((9.0, 3.6))
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(np.arange(beta.size), beta, color="C0", marker="o")
    ax1.set_xlabel("outer step")
    ax1.set_ylabel("β$_d$ tried")
    d = chi2 - chi2.min()
    order = np.argsort(beta)
    ax2.plot(beta[order], d[order], color="C0", marker="o", ls="-")
    if np.any(d > 0):
        ax2.set_yscale("symlog", linthresh=max(float(d[d > 0].min()), 1e-300))
    ax2.set_xlabel("β$_d$")
    ax2.set_ylabel("χ² per sample − its minimum")
    for ax, vertical in ((ax1, False), (ax2, True)):
        for value, label, style in ((beta_fit, "fitted", "--"), (beta_true, "true", ":")):
            if value is None:
                continue
            (ax.axvline if vertical else ax.axhline)(value, color="k", ls=style, lw=0.9,
                                                     label=f"{label} {value:.4f}")
        ax.grid(True, alpha=0.3)
    if beta_fit is not None or beta_true is not None:
        ax1.legend(fontsize=8)
    return save_png(fig, path)
