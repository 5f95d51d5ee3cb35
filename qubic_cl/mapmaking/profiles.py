"""Radial profiles of maps around the patch centre: the RMS of (residual) maps in
concentric annuli (:func:`radial_profile`), from the angular distance of every pixel to
the centre (:func:`angular_distance`).

Maps are HEALPix RING, galactic; ``center`` = (lon, lat) galactic [deg]; distances [deg].
Pixels whose value is NaN, ±inf or healpy UNSEEN carry no value and are ignored.
"""
from __future__ import annotations

import numpy as np

__all__ = ["angular_distance", "as_mask", "has_value", "radial_profile"]

_UNSEEN = -1.6375e30  # healpy.UNSEEN


def _nside(npix: int) -> int:
    import healpy as hp
    return hp.npix2nside(int(npix))  # raises ValueError for a non-HEALPix size


def as_mask(mask, npix):
    """(npix,) bool of ``mask`` (None stays None); ValueError for another shape."""
    if mask is None:
        return None
    mask = np.asarray(mask)
    if mask.shape != (npix,):
        raise ValueError(f"mask must have shape ({npix},), got {mask.shape}")
    return mask.astype(bool)


def has_value(x):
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
        (of a mask pixel, of any pixel without mask; 180 deg if the mask is empty), so
        the last annulus reaches the edge.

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
    mask = as_mask(mask, npix)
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
    ok = has_value(flat)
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
