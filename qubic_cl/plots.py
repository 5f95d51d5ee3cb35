"""Figures of the map-making results: sub-band IQU maps, residual radial profiles, PCG
convergence, correlation matrices.

Conventions: maps ``(nrec, 3, npix)`` (I, Q, U) in µK_CMB, HEALPix RING, galactic;
``center`` = (lon, lat) galactic in degrees; angular distances in degrees.

Every ``plot_*`` function draws on a :class:`matplotlib.figure.Figure` rendered by the Agg
canvas (no pyplot, no display, the global backend untouched), writes the PNG atomically
(temporary file in the destination folder, then ``os.replace``) and returns its path.
:func:`radial_profile` is the numeric part, used by the acceptance tests.
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from .io import _atomic

__all__ = ["angular_distance", "plot_maps", "radial_profile", "plot_radial_profile", "plot_convergence",
           "plot_correlation_matrix", "plot_bb_spectra", "plot_triangle"]

STOKES = ("I", "Q", "U")
_UNSEEN = -1.6375e30  # healpy.UNSEEN


# ----------------------------------------------------------------------------- helpers

def _figure(figsize):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    fig = Figure(figsize=figsize, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path, dpi=110) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)

    def write(tmp):
        # the temporary name ends in ".part": the format must be explicit
        fig.savefig(tmp, format="png", dpi=dpi)
    return _atomic(path, write)


def _nside(npix: int) -> int:
    import healpy as hp
    return hp.npix2nside(int(npix))  # raises ValueError for a non-HEALPix size


def _as_mask(mask, npix):
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != (npix,):
        raise ValueError(f"mask must have shape ({npix},), got {mask.shape}")
    return mask.astype(bool)


def _valid(x):
    """Pixels carrying a value: finite and not healpy's UNSEEN."""
    return np.isfinite(x) & (x != _UNSEEN)


def angular_distance(nside: int, center) -> np.ndarray:
    """Angular distance [deg] from ``center`` = (lon, lat) [deg] to the centre of every
    RING pixel, shape (npix,)."""
    import healpy as hp
    c = hp.ang2vec(float(center[0]), float(center[1]), lonlat=True)
    v = np.array(hp.pix2vec(nside, np.arange(hp.nside2npix(nside))))
    # arctan2(|c x v|, c.v) is accurate at all distances (arccos is not near 0)
    cross = np.linalg.norm(np.cross(c, v.T), axis=1)
    return np.degrees(np.arctan2(cross, c @ v))


# ----------------------------------------------------------------------- radial profile

def radial_profile(maps, center, mask=None, nbins: int = 20, rmax: float | None = None):
    """RMS of maps in concentric annuli around ``center``.

    Parameters
    ----------
    maps : array (..., npix)
        HEALPix RING maps (any leading shape, e.g. (nrec, 3, npix) residuals in µK).
    center : (lon, lat)
        Galactic longitude and latitude of the centre [deg].
    mask : bool array (npix,), optional
        Pixels to use (True = observed); pixels outside it are ignored. Pixels whose value
        is NaN, ±inf or healpy UNSEEN are also ignored, map by map.
    nbins : int
        Number of annuli, of equal width ``rmax / nbins``.
    rmax : float, optional
        Outer radius [deg]. Default: the largest distance to ``center`` of a used pixel
        (of a mask pixel, or 180 deg without mask), so the last annulus reaches the edge.

    Returns
    -------
    r : array (nbins,)
        Annulus centres [deg]: ``(edges[k] + edges[k+1]) / 2`` with
        ``edges = linspace(0, rmax, nbins + 1)``.
    rms : array (..., nbins)
        ``sqrt(mean(m**2))`` over the used pixels whose centre lies at a distance d with
        ``edges[k] <= d < edges[k+1]`` (the last annulus also holds d == rmax; pixels
        beyond rmax are left out). It is the root mean square, not the standard deviation:
        a mean offset counts. NaN where an annulus holds no used pixel. Same units as
        ``maps``; float64.
    """
    maps = np.asarray(maps, dtype=np.float64)
    if maps.ndim < 1:
        raise ValueError("maps must have a last axis of npix pixels")
    npix = maps.shape[-1]
    nside = _nside(npix)
    nbins = int(nbins)
    if nbins < 1:
        raise ValueError("nbins must be >= 1")
    mask = _as_mask(mask, npix)
    use = np.ones(npix, bool) if mask is None else mask

    dist = angular_distance(nside, center)
    if rmax is None:
        rmax = float(dist[use].max()) if use.any() else 180.0
    rmax = float(rmax)
    if not rmax > 0:
        raise ValueError("rmax must be > 0")
    edges = np.linspace(0.0, rmax, nbins + 1)
    r = 0.5 * (edges[:-1] + edges[1:])

    # annulus of each pixel, exact with respect to ``edges``: edges[k] <= d < edges[k+1]
    k = np.searchsorted(edges, dist, side="right") - 1
    k[dist == rmax] = nbins - 1  # closed outer edge
    k[(dist > rmax) | ~use] = -1

    lead = maps.shape[:-1]
    flat = maps.reshape(-1, npix)
    ok = _valid(flat)
    sq = np.where(ok, flat, 0.0) ** 2
    sel = k >= 0
    ks = k[sel]
    sums = np.zeros((flat.shape[0], nbins))
    counts = np.zeros((flat.shape[0], nbins))
    for row in range(flat.shape[0]):
        sums[row] = np.bincount(ks, weights=sq[row, sel], minlength=nbins)
        counts[row] = np.bincount(ks, weights=ok[row, sel], minlength=nbins)
    with np.errstate(invalid="ignore", divide="ignore"):
        rms = np.sqrt(sums / counts)
    rms[counts == 0] = np.nan
    return r, rms.reshape(lead + (nbins,))


# ---------------------------------------------------------------------------- map views

def _gnomonic(maps, center, reso_arcmin, xsize, mask):
    """Gnomonic images of maps (n, npix) -> masked array (n, xsize, xsize), astro
    convention (longitude increasing to the left), row 0 at the bottom; and the extent
    (left, right, bottom, top) in degrees of offset from the centre."""
    import healpy as hp
    nside = _nside(maps.shape[-1])
    proj = hp.projector.GnomonicProj(rot=(float(center[0]), float(center[1]), 0.0),
                                     coord="G", xsize=int(xsize), reso=float(reso_arcmin))
    imgs = []
    for m in maps:
        m = np.array(m, dtype=np.float64)
        if mask is not None:
            m[~mask] = _UNSEEN
        img = proj.projmap(m, lambda x, y, z: hp.vec2pix(nside, x, y, z))
        imgs.append(np.ma.masked_where(~_valid(img), img))
    half = 0.5 * xsize * reso_arcmin / 60.0
    return np.ma.stack(imgs), (half, -half, -half, half)


def _limits(*imgs, symmetric=False):
    """Colour range from the 0.5–99.5 percentiles of the shown pixels; symmetric about 0
    when asked or when the range straddles 0 (CMB-like fields)."""
    vals = np.concatenate([np.ma.compressed(i) for i in imgs])
    if vals.size == 0:
        return -1.0, 1.0
    lo, hi = np.percentile(vals, [0.5, 99.5])
    if symmetric or lo < 0 < hi:
        a = max(abs(lo), abs(hi))
        lo, hi = -a, a
    if not hi > lo:
        a = max(abs(hi), 1e-30)
        lo, hi = lo - a, hi + a
    return float(lo), float(hi)


def _ghz(nu):
    nu = float(nu)
    return nu / 1e9 if nu > 1e6 else nu  # values above 1e6 are taken as Hz


def plot_maps(path, input_maps, output_maps, center, reso_arcmin: float = 15,
              xsize: int = 200, titles=None, nus=None, mask=None) -> Path:
    """Input, reconstructed and residual IQU maps of every sub-band, gnomonic views.

    Layout: ``nrec`` blocks of 3 rows (input, output, residual = output − input) × 3
    columns (I, Q, U). Input and output of one sub-band and Stokes share a colour scale;
    the residual has its own, symmetric about 0. Each panel has its colour bar [µK_CMB].

    Parameters
    ----------
    path : output PNG.
    input_maps, output_maps : arrays (nrec, 3, npix) [µK_CMB], RING, galactic; (3, npix)
        is taken as nrec = 1.
    center : (lon, lat) galactic [deg], centre of the views.
    reso_arcmin : pixel size of the views [arcmin]; ``xsize`` : pixels per side (the
        field is ``xsize * reso_arcmin / 60`` deg wide).
    titles : optional sequence of nrec labels, one per sub-band block.
    nus : optional sequence of nrec frequencies, in GHz (values above 1e6 are taken as
        Hz), shown as ν_i in the panel titles.
    mask : optional bool (npix,): pixels outside it are blank.
    """
    inp = np.asarray(input_maps, dtype=np.float64)
    out = np.asarray(output_maps, dtype=np.float64)
    inp = inp[None] if inp.ndim == 2 else inp
    out = out[None] if out.ndim == 2 else out
    if inp.shape != out.shape or inp.ndim != 3 or inp.shape[1] != 3:
        raise ValueError(f"input and output maps must both be (nrec, 3, npix), got "
                         f"{inp.shape} and {out.shape}")
    nrec, _, npix = inp.shape
    mask = _as_mask(mask, npix)
    if titles is not None and len(titles) != nrec:
        raise ValueError(f"titles must have {nrec} entries")
    if nus is not None and len(nus) != nrec:
        raise ValueError(f"nus must have {nrec} entries")

    from matplotlib import colormaps as cmaps
    fig = _figure((3 * 3.3, nrec * 3 * 2.75))
    axes = fig.subplots(3 * nrec, 3, squeeze=False)
    kinds = ("input", "output", "residual")
    for i in range(nrec):
        label = []
        if titles is not None:
            label.append(str(titles[i]))
        if nus is not None:
            label.append(f"ν$_{{{i}}}$ = {_ghz(nus[i]):.1f} GHz")
        label = ", ".join(label) if label else f"sub-band {i}"
        imgs_in, ext = _gnomonic(inp[i], center, reso_arcmin, xsize, mask)
        imgs_out, _ = _gnomonic(out[i], center, reso_arcmin, xsize, mask)
        imgs_res = imgs_out - imgs_in
        for s in range(3):
            lim_io = _limits(imgs_in[s], imgs_out[s])
            lim_res = _limits(imgs_res[s], symmetric=True)
            for row, (img, lim) in enumerate(((imgs_in[s], lim_io), (imgs_out[s], lim_io),
                                              (imgs_res[s], lim_res))):
                ax = axes[3 * i + row, s]
                cmap = cmaps["RdBu_r" if lim[0] == -lim[1] else "viridis"]
                im = ax.imshow(img, origin="lower", extent=ext,
                               cmap=cmap.with_extremes(bad="white"), vmin=lim[0],
                               vmax=lim[1], interpolation="nearest")
                ax.set_title(f"{STOKES[s]} {kinds[row]} — {label}", fontsize=8)
                ax.set_xticks([])
                ax.set_yticks([])
                cb = fig.colorbar(im, ax=ax, shrink=0.85, pad=0.02)
                cb.ax.tick_params(labelsize=7)
                if s == 2:
                    cb.set_label("µK$_\\mathrm{CMB}$", fontsize=7)
    width = xsize * reso_arcmin / 60.0
    fig.suptitle(f"gnomonic views centred on (l, b) = ({center[0]:g}°, {center[1]:g}°), "
                 f"{width:.3g}° × {width:.3g}°, {reso_arcmin:g}′/pixel", fontsize=9)
    return _save(fig, path)


# -------------------------------------------------------------------------- line plots

def plot_radial_profile(path, profiles: Mapping, stokes=("I", "Q", "U"),
                        ylabel: str = "residual RMS [µK]", log: bool = True) -> Path:
    """Residual RMS vs distance from the patch centre, one panel per Stokes parameter.

    ``profiles`` maps a label (e.g. "QUBIC only", "QUBIC + external data") to ``(r, rms)``
    as returned by :func:`radial_profile`: ``r`` (nbins,) [deg], ``rms`` (..., nstokes,
    nbins) with ``nstokes = len(stokes)`` (or (nbins,) when one Stokes). Leading axes
    (e.g. nrec sub-bands) give one line each, same colour, varying line style. Empty
    annuli (NaN) leave gaps.
    """
    stokes = tuple(stokes)
    ns = len(stokes)
    fig = _figure((4.0 * ns, 3.4))
    axes = np.atleast_1d(fig.subplots(1, ns, sharex=True, squeeze=False)[0])
    styles = ("-", "--", ":", "-.")
    for c, (label, (r, rms)) in enumerate(profiles.items()):
        r = np.asarray(r, dtype=np.float64)
        rms = np.asarray(rms, dtype=np.float64)
        if rms.ndim == 1:
            rms = rms[None]
        if rms.shape[-2:] != (ns, r.size):
            raise ValueError(f"profile {label!r}: rms must be (..., {ns}, {r.size}), got "
                             f"{rms.shape}")
        lines = rms.reshape(-1, ns, r.size)
        for j, line in enumerate(lines):
            lab = label if len(lines) == 1 else f"{label} [{j}]"
            for s, ax in enumerate(axes):
                ax.plot(r, line[s], color=f"C{c}", ls=styles[j % len(styles)],
                        marker="o", ms=2.5, label=lab if s == 0 else None)
    for s, ax in enumerate(axes):
        ax.set_title(stokes[s])
        ax.set_xlabel("distance from centre [deg]")
        if log:
            ax.set_yscale("log")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel(ylabel)
    if profiles:
        axes[0].legend(fontsize=8)
    return _save(fig, path)


def _residuals(history):
    """-> (residual (n,), time (n,) or None) from floats or dicts."""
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
    history}`` overlays several runs. ``tol`` draws the stopping threshold.
    """
    runs = dict(history) if isinstance(history, Mapping) else {None: history}
    data = {lab: _residuals(h) for lab, h in runs.items()}
    timed = bool(data) and all(t is not None for _, t in data.values())
    fig = _figure((9.0 if timed else 5.0, 3.6))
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
    return _save(fig, path)


def plot_correlation_matrix(path, matrix, labels, title: str | None = None) -> Path:
    """A (n, n) matrix (e.g. noise correlations between sub-bands or detectors) as an
    image with a colour bar, colour scale symmetric about 0 (±max|matrix|), ``labels``
    (n,) on both axes (thinned to about 30 ticks for large n)."""
    m = np.asarray(matrix, dtype=np.float64)
    if m.ndim != 2 or m.shape[0] != m.shape[1]:
        raise ValueError(f"matrix must be square, got {m.shape}")
    n = m.shape[0]
    labels = [str(lab) for lab in labels]
    if len(labels) != n:
        raise ValueError(f"labels must have {n} entries")
    finite = m[np.isfinite(m)]
    vmax = float(np.abs(finite).max()) if finite.size else 1.0
    vmax = vmax if vmax > 0 else 1.0
    side = min(3.0 + 0.3 * n, 10.0)
    fig = _figure((side + 1.2, side))
    ax = fig.subplots()
    im = ax.imshow(m, cmap="RdBu_r", vmin=-vmax, vmax=vmax, interpolation="nearest")
    step = max(1, int(np.ceil(n / 30)))
    ticks = np.arange(0, n, step)
    rotation = 90 if max(map(len, labels), default=0) > 3 else 0
    ax.set_xticks(ticks, [labels[i] for i in ticks], rotation=rotation, fontsize=8)
    ax.set_yticks(ticks, [labels[i] for i in ticks], fontsize=8)
    fig.colorbar(im, ax=ax, shrink=0.85)
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_bb_spectra(path, ell_eff, spectra: Mapping, labels) -> Path:
    """BB auto-spectra D_ℓ [µK²] vs ℓ_eff, one panel per map.

    ``spectra`` maps a label (e.g. "maps", "residuals") to an (nmaps, nmaps, nbins)
    array of cross-spectra (the diagonal is drawn); ``labels`` names the nmaps maps."""
    labels = list(labels)
    n = len(labels)
    fig = _figure((3.6 * n, 3.2))
    axes = np.atleast_1d(fig.subplots(1, n, squeeze=False)[0])
    for c, (name, D) in enumerate(spectra.items()):
        D = np.asarray(D, dtype=np.float64)
        if D.shape[:2] != (n, n) or D.shape[2] != len(ell_eff):
            raise ValueError(f"spectra {name!r}: expected ({n}, {n}, {len(ell_eff)}), got {D.shape}")
        for i, ax in enumerate(axes):
            ax.plot(ell_eff, D[i, i], color=f"C{c}", marker="o", ms=2.5, label=name)
    for i, ax in enumerate(axes):
        ax.set_title(labels[i])
        ax.set_xlabel(r"$\ell_{\rm eff}$")
        ax.axhline(0, color="k", lw=0.5)
        ax.grid(True, alpha=0.3)
    axes[0].set_ylabel(r"$D_\ell^{BB}$ [µK$^2$]")
    axes[0].legend(fontsize=8)
    return _save(fig, path)


# ------------------------------------------------------------------------ triangle plot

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
    bins : number of histogram bins per axis (the 2-d histograms use ``bins // 1.5``).

    Raises ValueError on inconsistent shapes, non-finite samples, fewer than 2 samples
    or a non-symmetric / non-positive ``fisher_cov`` diagonal; nothing is written then.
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
    fig = _figure((side * n + 0.5, side * n + (0.4 if title else 0.1)))
    axes = fig.subplots(n, n, squeeze=False)
    c_truth, c_fisher = "C3", "C0"
    t = np.linspace(0, 2 * np.pi, 200)
    circle = np.stack([np.cos(t), np.sin(t)])
    nb2 = max(2, int(round(bins / 1.5)))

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
    return _save(fig, path)


def plot_bb_data_model(path, ell_eff, data, err, model, labels, ncols: int = 6) -> Path:
    """Debiased BB cross-spectra with 1σ errors and a model, one panel per spectrum.

    ell_eff (nbins,); data, err, model (nspec, nbins) D_ℓ [µK²]; labels (nspec,) names
    of the spectra (e.g. "Q150×P353")."""
    data, err, model = (np.asarray(x, dtype=np.float64) for x in (data, err, model))
    labels = list(labels)
    nspec = len(labels)
    shape = (nspec, len(ell_eff))
    for name, x in (("data", data), ("err", err), ("model", model)):
        if x.shape != shape:
            raise ValueError(f"{name}: expected {shape} (spectra, bins), got {x.shape}")
    ncols = min(ncols, nspec)
    nrows = -(-nspec // ncols)
    fig = _figure((2.6 * ncols, 2.2 * nrows))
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
    return _save(fig, path)
