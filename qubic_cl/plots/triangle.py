"""Triangle (corner) plot of an MCMC posterior chain, with an optional Fisher forecast
drawn over it for comparison."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .base import new_figure, save_png

__all__ = ["PARAM_LABELS", "plot_triangle"]

#: Axis labels of the likelihood's parameters (``analysis.model.PARAM_NAMES``); other
#: names are shown as given.
PARAM_LABELS = {"r": r"$r$", "A_lens": r"$A_\mathrm{lens}$", "A_d": r"$A_d$",
                "alpha_d": r"$\alpha_d$", "beta_d": r"$\beta_d$", "Delta_d": r"$\Delta_d$",
                "A_s": r"$A_s$", "alpha_s": r"$\alpha_s$", "beta_s": r"$\beta_s$",
                "Delta_s": r"$\Delta_s$", "eps": r"$\varepsilon$"}

#: Δχ² of the 2-d 68.3 % and 95.4 % regions of a Gaussian: the Fisher ellipses enclose
#: the same probability as the histogram contours they are compared with.
_DCHI2_2D = (2.30, 6.18)
_LEVELS_2D = (0.683, 0.954)


def _fmt_mean_std(mean, std):
    """'mean ± std' with two significant digits of std (mean to the same decimal)."""
    if not (np.isfinite(std) and std > 0):
        return f"{mean:.4g} ± 0"
    dec = int(max(0, 1 - np.floor(np.log10(std))))
    if dec > 6 or abs(mean) >= 1e6:
        return f"{mean:.3g} ± {std:.2g}"
    return f"{mean:.{dec}f} ± {std:.{dec}f}"


def _smooth2d(h):
    """[1, 2, 1] ⊗ [1, 2, 1] / 16 smoothing of a 2-d histogram (edges replicated)."""
    k = np.array([0.25, 0.5, 0.25])
    for axis in (0, 1):
        pad = np.pad(h, [(1, 1) if a == axis else (0, 0) for a in (0, 1)], mode="edge")
        sl = [slice(None), slice(None)]
        parts = []
        for off in range(3):
            sl[axis] = slice(off, off + h.shape[axis])
            parts.append(pad[tuple(sl)])
        h = k[0] * parts[0] + k[1] * parts[1] + k[2] * parts[2]
    return h


def _mass_levels(h, fractions):
    """Heights of ``h`` above which the bins hold the given fractions of the total,
    increasing and distinct (for ``contour``); those at or above the peak are dropped."""
    flat = np.sort(h.ravel())[::-1]
    cum = np.cumsum(flat)
    if cum[-1] <= 0:
        return []
    cum /= cum[-1]
    levels = [flat[min(np.searchsorted(cum, f), flat.size - 1)] for f in fractions]
    return sorted({float(v) for v in levels if 0 < v < flat[0]})


def plot_triangle(path, samples, names, truths=None, fisher_cov=None, title=None, *,
                  bins: int = 40) -> Path:
    """Triangle (corner) plot of an MCMC chain.

    Diagonal: 1-d marginal histograms (densities), titled "label = mean ± σ" (sample
    mean and standard deviation). Below it: 2-d histograms (grey, lightly smoothed) with
    the contours enclosing 68.3 % and 95.4 % of the samples. The upper triangle is empty.

    Parameters
    ----------
    path : output PNG.
    samples : (nsamples, nparams) chain (e.g. ``SampleResult.flat_chain``); (nsamples,)
        with one name.
    names : nparams parameter names; the likelihood's names (``r``, ``A_d``,
        ``alpha_d``, ...) get typeset labels (:data:`PARAM_LABELS`), others are kept.
    truths : optional (nparams,) true/fiducial values (None or NaN entries skipped),
        drawn as lines.
    fisher_cov : optional (nparams, nparams) Fisher covariance (``FisherResult.covariance``):
        its Gaussian is drawn for comparison, centred on ``truths`` where given, else on
        the sample mean — the 1-d density on the diagonal and, below it, the ellipses
        Δχ² = 2.30 and 6.18 ("1σ" and "2σ" of two parameters: the same 68.3 % and 95.4 %
        as the histogram contours).
    title : optional figure title.
    bins : number of histogram bins per axis (the 2-d histograms use
        ``round(bins / 1.5)``, at least 2).

    Returns the path of the PNG, written atomically. Raises ValueError on inconsistent
    shapes, non-finite samples, fewer than 2 samples or a non-symmetric / non-positive
    ``fisher_cov`` diagonal; nothing is written then.
    """
    names = [str(n) for n in names]
    n = len(names)
    if n == 0:
        raise ValueError("names: need at least one parameter name")
    x = np.asarray(samples, dtype=np.float64)
    if x.ndim == 1 and n == 1:
        x = x[:, None]
    if x.ndim != 2 or x.shape[1] != n:
        raise ValueError(f"samples must be (nsamples, nparams = {n}) for names {names}, "
                         f"got shape {x.shape}")
    if x.shape[0] < 2:
        raise ValueError(f"samples: need at least 2 samples, got {x.shape[0]}")
    if not np.all(np.isfinite(x)):
        raise ValueError("samples: non-finite values")
    bins = int(bins)
    if bins < 2:
        raise ValueError("bins must be >= 2")
    if truths is None:
        tr = np.full(n, np.nan)
    else:
        if len(truths) != n:
            raise ValueError(f"truths must have {n} entries (one per name), got {len(truths)}")
        tr = np.array([np.nan if t is None else float(t) for t in truths])
    fc = None
    if fisher_cov is not None:
        fc = np.atleast_2d(np.asarray(fisher_cov, dtype=np.float64))
        if fc.shape != (n, n):
            raise ValueError(f"fisher_cov must be ({n}, {n}), got {fc.shape}")
        if not np.all(np.isfinite(fc)):
            raise ValueError("fisher_cov: non-finite entries")
        if not np.allclose(fc, fc.T, rtol=1e-8, atol=0):
            raise ValueError("fisher_cov: not symmetric")
        if np.any(np.diag(fc) <= 0):
            raise ValueError("fisher_cov: variances (diagonal) must be > 0")

    mean = x.mean(axis=0)
    std = x.std(axis=0, ddof=1)
    centre = np.where(np.isfinite(tr), tr, mean)
    sig_f = np.sqrt(np.diag(fc)) if fc is not None else None

    # axis ranges: the bulk of the samples, widened to show truths and Fisher 2σ
    lo, hi = np.percentile(x, [0.2, 99.8], axis=0)
    for k in range(n):
        if np.isfinite(tr[k]):
            lo[k], hi[k] = min(lo[k], tr[k]), max(hi[k], tr[k])
        if sig_f is not None:
            lo[k] = min(lo[k], centre[k] - 2.6 * sig_f[k])
            hi[k] = max(hi[k], centre[k] + 2.6 * sig_f[k])
        width = hi[k] - lo[k]
        if not width > 0:
            width = max(abs(lo[k]) * 1e-2, 1e-12) * 20
        lo[k] -= 0.05 * width
        hi[k] += 0.05 * width
    labels = [PARAM_LABELS.get(nm, nm) for nm in names]

    from matplotlib.lines import Line2D
    side = 2.3 if n > 1 else 3.4
    fig = new_figure((side * n + 0.5, side * n + (0.4 if title else 0.1)))
    axes = fig.subplots(n, n, squeeze=False)
    c_truth, c_fisher = "C3", "C0"
    t = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(t), np.sin(t)])
    nb2 = max(2, round(bins / 1.5))

    for i in range(n):
        for j in range(n):
            ax = axes[i, j]
            if j > i:
                ax.set_axis_off()
                continue
            if i == j:
                ax.hist(x[:, i], bins=bins, range=(lo[i], hi[i]), density=True,
                        histtype="stepfilled", color="0.85", edgecolor="k", lw=0.8)
                for v in (mean[i] - std[i], mean[i] + std[i]):
                    ax.axvline(v, color="k", ls=":", lw=0.8)
                if sig_f is not None:
                    g = np.linspace(lo[i], hi[i], 300)
                    ax.plot(g, np.exp(-0.5 * ((g - centre[i]) / sig_f[i]) ** 2)
                            / (np.sqrt(2 * np.pi) * sig_f[i]), color=c_fisher, lw=1.2)
                if np.isfinite(tr[i]):
                    ax.axvline(tr[i], color=c_truth, lw=1.2)
                ax.set_yticks([])
                ax.set_title(f"{labels[i]} = {_fmt_mean_std(mean[i], std[i])}",
                             fontsize=9)
            else:
                h, xe, ye = np.histogram2d(x[:, j], x[:, i], bins=nb2,
                                           range=[[lo[j], hi[j]], [lo[i], hi[i]]])
                h = _smooth2d(h)
                ax.pcolormesh(xe, ye, h.T, cmap="Greys", shading="flat",
                              vmin=0, vmax=max(h.max(), 1e-30) * 1.3, rasterized=True)
                levels = _mass_levels(h, _LEVELS_2D[::-1])
                if levels:
                    xc, yc = 0.5 * (xe[1:] + xe[:-1]), 0.5 * (ye[1:] + ye[:-1])
                    ax.contour(xc, yc, h.T, levels=levels, colors="k",
                               linewidths=[0.8, 1.2][-len(levels):])
                if fc is not None:
                    sub = fc[np.ix_([j, i], [j, i])]
                    w, v = np.linalg.eigh(sub)
                    root = v * np.sqrt(np.clip(w, 0, None))
                    for dchi2, ls in zip(_DCHI2_2D, ("-", "--")):
                        pts = centre[[j, i], None] + np.sqrt(dchi2) * root @ circle
                        ax.plot(pts[0], pts[1], color=c_fisher, lw=1.1, ls=ls)
                if np.isfinite(tr[j]):
                    ax.axvline(tr[j], color=c_truth, lw=1.0)
                if np.isfinite(tr[i]):
                    ax.axhline(tr[i], color=c_truth, lw=1.0)
                if np.isfinite(tr[i]) and np.isfinite(tr[j]):
                    ax.plot(tr[j], tr[i], "s", color=c_truth, ms=3)
                ax.set_ylim(lo[i], hi[i])
                if j == 0:
                    ax.set_ylabel(labels[i])
                else:
                    ax.tick_params(labelleft=False)
            ax.set_xlim(lo[j], hi[j])
            if i == n - 1:
                ax.set_xlabel(labels[j])
                ax.tick_params(axis="x", labelrotation=45)
            else:
                ax.tick_params(labelbottom=False)
            ax.tick_params(labelsize=7)

    handles = [Line2D([], [], color="k", lw=1.0,
                      label="MCMC (68 %, 95 %)" if n > 1 else "MCMC, mean ± σ")]
    if fc is not None:
        handles.append(Line2D([], [], color=c_fisher, lw=1.1,
                              label="Fisher 1σ, 2σ" if n > 1 else "Fisher"))
    if np.any(np.isfinite(tr)):
        handles.append(Line2D([], [], color=c_truth, lw=1.2, label="truth"))
    if n > 1:
        axes[0, n - 1].legend(handles=handles, loc="upper right", fontsize=8,
                              frameon=False)
    elif len(handles) > 1:
        axes[0, 0].legend(handles=handles, loc="upper right", fontsize=7)
    if title:
        fig.suptitle(title, fontsize=10)
    return save_png(fig, path)
