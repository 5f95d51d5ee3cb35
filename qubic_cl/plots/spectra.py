"""BB power-spectrum figures: auto-spectra of maps, and the debiased cross-spectra against
a model. Spectra are D_ℓ = ℓ(ℓ+1)C_ℓ/2π [µK²] in bins of effective multipole ℓ_eff."""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .base import new_figure, save_png

__all__ = ["plot_bb_data_model", "plot_bb_spectra"]


def plot_bb_spectra(path, ell_eff, spectra: Mapping, labels) -> Path:
    """BB auto-spectra D_ℓ [µK²] vs ℓ_eff, one panel per map.

    ``ell_eff`` (nbins,); ``spectra`` maps a label (e.g. "maps", "residuals") to an
    (nmaps, nmaps, nbins) array of cross-spectra (the diagonal is drawn); ``labels``
    names the nmaps maps. Returns the path of the PNG, written atomically."""
    labels = list(labels)
    n = len(labels)
    fig = new_figure((3.6 * n, 3.2))
    axes = np.atleast_1d(fig.subplots(1, n, squeeze=False)[0])
    for c, (name, D) in enumerate(spectra.items()):
        D = np.asarray(D, dtype=np.float64)
        if D.shape[:2] != (n, n) or D.shape[2] != len(ell_eff):
            raise ValueError(f"spectra {name!r}: expected ({n}, {n}, {len(ell_eff)}), "
                             f"got {D.shape}")
        for i, ax in enumerate(axes):
            ax.plot(ell_eff, D[i, i], color=f"C{c}", marker="o", ms=2.5, label=name)
    for i, ax in enumerate(axes):
        ax.set_title(labels[i])
        ax.set_xlabel(r"$\ell_{\rm eff}$")
        ax.axhline(0, color="k", lw=0.5)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(r"$D_\ell^{BB}$ [µK$^2$]")
    axes[0].legend(fontsize=8)
    return save_png(fig, path)


def plot_bb_data_model(path, ell_eff, data, err, model, labels, ncols: int = 6) -> Path:
    """Debiased BB cross-spectra with 1σ errors and a model, one panel per spectrum.

    ell_eff (nbins,); data, err, model (nspec, nbins) D_ℓ [µK²]; labels (nspec,) names
    of the spectra (e.g. "Q150×P353"); at most ``ncols`` panels per row. Returns the path
    of the PNG, written atomically."""
    data, err, model = (np.asarray(x, dtype=np.float64) for x in (data, err, model))
    labels = list(labels)
    nspec = len(labels)
    shape = (nspec, len(ell_eff))
    for name, x in (("data", data), ("err", err), ("model", model)):
        if x.shape != shape:
            raise ValueError(f"{name}: expected {shape} (spectra, bins), got {x.shape}")
    ncols = min(ncols, nspec)
    nrows = -(-nspec // ncols)
    fig = new_figure((2.6 * ncols, 2.2 * nrows))
    axes = np.atleast_1d(fig.subplots(nrows, ncols, squeeze=False).ravel())
    for s, ax in enumerate(axes):
        if s >= nspec:
            ax.set_visible(False)
            continue
        ax.errorbar(ell_eff, data[s], yerr=err[s], fmt="o", ms=2.5, color="C0", lw=0.8)
        ax.plot(ell_eff, model[s], color="C3", lw=1)
        ax.axhline(0, color="k", lw=0.5)
        ax.set_title(labels[s], fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].set_ylabel(r"$D_\ell^{BB}$ [µK$^2$]", fontsize=8)
    fig.suptitle("data (noise-debiased mean, 1σ) and fiducial model", fontsize=9)
    return save_png(fig, path)
