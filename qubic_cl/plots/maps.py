"""Map figures: gnomonic views of input, reconstructed and residual IQU sub-band maps
(:func:`plot_maps`), and residual RMS against the distance from the patch centre
(:func:`plot_radial_profile`, drawing :func:`qubic_cl.mapmaking.profiles.radial_profile`).

Maps ``(nrec, 3, npix)`` (I, Q, U) in µK_CMB, HEALPix RING, galactic; ``center`` =
(lon, lat) galactic [deg]; distances [deg].
"""
from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import numpy as np

from ..instrument.bands import ghz_label
from ..mapmaking.profiles import as_mask, has_value
from .base import STOKES, UNSEEN, new_figure, save_png

__all__ = ["plot_maps", "plot_radial_profile"]


def _nside(npix: int) -> int:
    import healpy as hp
    return hp.npix2nside(int(npix))  # raises ValueError for a non-HEALPix size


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
            m[~mask] = UNSEEN
        img = proj.projmap(m, lambda x, y, z: hp.vec2pix(nside, x, y, z))
        imgs.append(np.ma.masked_where(~has_value(img), img))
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

    Returns the path of the PNG, written atomically.
    """
    inp = np.asarray(input_maps, dtype=np.float64)
    out = np.asarray(output_maps, dtype=np.float64)
    inp = inp[None] if inp.ndim == 2 else inp
    out = out[None] if out.ndim == 2 else out
    if inp.shape != out.shape or inp.ndim != 3 or inp.shape[1] != 3:
        raise ValueError(f"input and output maps must both be (nrec, 3, npix), got "
                         f"{inp.shape} and {out.shape}")
    nrec, _, npix = inp.shape
    mask = as_mask(mask, npix)
    if titles is not None and len(titles) != nrec:
        raise ValueError(f"titles must have {nrec} entries")
    if nus is not None and len(nus) != nrec:
        raise ValueError(f"nus must have {nrec} entries")

    from matplotlib import colormaps as cmaps
    fig = new_figure((3 * 3.3, nrec * 3 * 2.75))
    axes = fig.subplots(3 * nrec, 3, squeeze=False)
    kinds = ("input", "output", "residual")
    for i in range(nrec):
        label = []
        if titles is not None:
            label.append(str(titles[i]))
        if nus is not None:
            label.append(f"ν$_{{{i}}}$ = {ghz_label(nus[i])}")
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
    return save_png(fig, path)


def plot_radial_profile(path, profiles: Mapping, stokes=("I", "Q", "U"),
                        ylabel: str = "residual RMS [µK]", log: bool = True) -> Path:
    """Residual RMS vs distance from the patch centre, one panel per Stokes parameter.

    ``profiles`` maps a label (e.g. "QUBIC only", "QUBIC + external data") to ``(r, rms)``
    as returned by :func:`qubic_cl.mapmaking.profiles.radial_profile`: ``r`` (nbins,)
    [deg], ``rms`` (..., nstokes, nbins) with ``nstokes = len(stokes)`` (or (nbins,) when
    one Stokes). Leading axes (e.g. nrec sub-bands) give one line each, same colour,
    varying line style. Empty annuli (NaN) leave gaps. Returns the path of the PNG.
    """
    stokes = tuple(stokes)
    ns = len(stokes)
    fig = new_figure((4.0 * ns, 3.4))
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
    return save_png(fig, path)
