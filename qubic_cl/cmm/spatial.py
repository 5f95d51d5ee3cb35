"""A dust spectral index varying over the sky: the low-resolution β_d regions and the
per-pixel mixing E that turns component maps into sub-frequency maps.

β_d is one value per pixel of a HEALPix map at ``nside_beta`` (a *region*: the 4^k map
pixels at ``nside`` inside it, k = log2(nside / nside_beta)). The sub-frequency sky is

    m_j(p) = Σ_c W_{r(p)}[j, c] s_c(p),   r(p) the region of pixel p,

with W_r the mixing matrix at β_d of region r (:func:`~qubic_cl.cmm.mixing.mixing_matrix`).
The mixing is applied on the host to full-sky maps, and the acquisition that follows is
the FMM one with a map per sub-frequency (``cmm.subfrequency_acquisition``): a per-pixel
W cannot ride in the kernel as the constant one does (docs/cmm.md gives the costs).
"""
from __future__ import annotations

import healpy as hp
import numpy as np

from ..operators.core import Operator
from ..sky.seds import NU0_DUST, T_D, dust_sed
from .mixing import check_components

__all__ = ["PixelMixing", "beta_regions", "check_nside_beta", "mixing_regions"]


def check_nside_beta(nside_beta, nside: int) -> int:
    """``nside_beta`` as an int, a power of 2 in [1, nside]; ValueError naming it."""
    ok = isinstance(nside_beta, (int, np.integer)) and not isinstance(nside_beta, bool)
    n = int(nside_beta) if ok else 0
    if not ok or n < 1 or n > nside or n & (n - 1):
        raise ValueError(f"nside_beta: must be a power of 2 in [1, nside = {nside}] "
                         f"(got {nside_beta!r})")
    return n


def beta_regions(nside: int, nside_beta: int) -> np.ndarray:
    """(12 nside²,) int64: the RING pixel at ``nside_beta`` containing each RING pixel at
    ``nside`` (its HEALPix parent)."""
    nside_beta = check_nside_beta(nside_beta, nside)
    shift = 2 * (int(nside).bit_length() - nside_beta.bit_length())
    nest = hp.ring2nest(nside, np.arange(12 * nside ** 2))
    return hp.nest2ring(nside_beta, nest >> shift).astype(np.int64)


def mixing_regions(nus, betas, T_d: float = T_D, components=("cmb", "dust"),
                   nu0: float = NU0_DUST) -> np.ndarray:
    """(nreg, nsub, ncomp) float64: the mixing matrix of every region, the dust column at
    the region's β_d (``betas`` (nreg,)); CMB column 1 (as ``mixing_matrix``)."""
    comps = check_components(components)
    nus = np.asarray(nus, float)
    betas = np.atleast_1d(np.asarray(betas, float))
    cols = []
    for c in comps:
        if c == "cmb":
            cols.append(np.ones((betas.size, nus.size)))
        else:
            cols.append(dust_sed(nus, betas, T_d, nu0).T)        # (nreg, nsub)
    return np.stack(cols, axis=-1)


class PixelMixing(Operator):
    """E: (ncomp, 3, npix) component maps → (nsub, 3, npix) sub-frequency maps,
    m_j(p) = Σ_c W[r(p), j, c] s_c(p) (module docstring); exact transpose
    s_c(p) = Σ_j W[r(p), j, c] y_j(p). float64.

    region : (npix,) int, the region of each pixel (:func:`beta_regions`).
    mixing : (nreg, nsub, ncomp), the W of each region (:func:`mixing_regions`);
    ``set_mixing`` replaces it (same shape).
    """

    def __init__(self, region, mixing):
        self.region = np.asarray(region, np.int64)
        self.dtype = np.dtype(np.float64)
        W = np.asarray(mixing, np.float64)
        if W.ndim != 3 or self.region.min() < 0 or self.region.max() >= W.shape[0]:
            raise ValueError(f"mixing: expected (nreg, nsub, ncomp) with nreg > "
                             f"max(region) = {self.region.max()}, got shape {W.shape}")
        self.nreg, self.nsub, self.ncomp = W.shape
        npix = self.region.size
        self.shapein, self.shapeout = (self.ncomp, 3, npix), (self.nsub, 3, npix)
        self.set_mixing(W)

    def set_mixing(self, mixing):
        W = np.asarray(mixing, np.float64)
        if W.shape != (self.nreg, self.nsub, self.ncomp) or not np.all(np.isfinite(W)):
            raise ValueError(f"mixing: expected a finite {(self.nreg, self.nsub, self.ncomp)} "
                             f"array, got shape {W.shape}")
        self.mixing = W

    def pixel_mixing(self, pixels) -> np.ndarray:
        """(n, nsub, ncomp): the W of each of ``pixels``."""
        return self.mixing[self.region[pixels]]

    def _apply(self, x):
        out = np.zeros(self.shapeout)
        for c in range(self.ncomp):
            w = self.mixing[:, :, c].T[:, self.region]            # (nsub, npix)
            out += w[:, None, :] * x[c][None]
        return out

    def _apply_transpose(self, y):
        out = np.empty(self.shapein)
        for c in range(self.ncomp):
            w = self.mixing[:, :, c].T[:, self.region]
            out[c] = np.einsum("jp,jip->ip", w, y)
        return out


class MixedTerm:
    """One focal plane of the β-map system, H_β = H_sub E, on the unknowns' pixels: the
    per-pixel W of the unknowns applied to the packed maps (ncomp, 3, n) → (nsub, 3, n)
    around the FMM term ``inner`` of H_sub (a ``FocalPlaneTerm`` with one map per
    sub-frequency), so no full-sky map is made inside the PCG. Offers what
    ``SpectralImagingProblem`` uses of a term without convolution (``hthn_packed``,
    its batch, ``rhs``, ``rhs_batch``, ``reduce``, ``map_slice``, ``conv`` None).

    inner : the H_sub term; mixing : the :class:`PixelMixing` E (its W is set by the
    solver); pixels : sorted RING pixels of the unknowns.
    """

    conv = None

    def __init__(self, inner, mixing: PixelMixing, pixels):
        self.inner, self.E = inner, mixing
        self.pixels = np.asarray(pixels, np.int64)
        self.acq, self.invn, self.tod, self.comm = inner.acq, inner.invn, inner.tod, inner.comm
        self.map_slice = slice(0, mixing.ncomp)

    def reduce(self, y):
        return self.inner.reduce(y)

    def _Wp(self):
        return self.E.pixel_mixing(self.pixels)                  # (n, nsub, ncomp)

    @staticmethod
    def _mix(Wp, x):
        """(..., ncomp, 3, n) → (..., nsub, 3, n), summed over c in order (fixed rounding:
        a resumed fit repeats its solves bit for bit)."""
        out = np.zeros(x.shape[:-3] + (Wp.shape[1],) + x.shape[-2:])
        for c in range(Wp.shape[2]):
            out += Wp[:, :, c].T[:, None, :] * x[..., c:c + 1, :, :]
        return out

    @staticmethod
    def _unmix(Wp, y):
        """(..., nsub, 3, n) → (..., ncomp, 3, n), the transpose of :meth:`_mix`."""
        out = np.zeros(y.shape[:-3] + (Wp.shape[2],) + y.shape[-2:])
        for j in range(Wp.shape[1]):
            out += Wp[:, j, :].T[:, None, :] * y[..., j:j + 1, :, :]
        return out

    def hthn_packed(self, x, pixels) -> np.ndarray:
        """Eᵀ H_subᵀ N⁻¹ H_sub E x for x (ncomp, 3, n) on ``pixels`` (the unknowns')."""
        Wp = self._Wp()
        return self._unmix(Wp, self.inner.hthn_packed(self._mix(Wp, x), pixels))

    def hthn_packed_batch(self, X, pixels) -> np.ndarray:
        Wp = self._Wp()
        return self._unmix(Wp, self.inner.hthn_packed_batch(self._mix(Wp, X), pixels))

    def rhs(self, nmaps, x_out=None) -> np.ndarray:
        """Eᵀ H_subᵀ N⁻¹ d (ncomp, 3, npix) (no sky fixed outside the unknowns)."""
        if x_out is not None:
            raise ValueError("x_out: a sky fixed outside the unknowns is not supported with a "
                             "β_d map")
        return self.E.T(self.inner.rhs(self.E.nsub))

    def rhs_batch(self, nmaps, tods) -> np.ndarray:
        return np.array([self.E.T(y) for y in self.inner.rhs_batch(self.E.nsub, tods)])
