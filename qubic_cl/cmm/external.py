"""External (Planck-like) frequency maps in component map-making.

As in frequency map-making (:mod:`qubic_cl.mapmaking.external`), each external channel f
is a map m_f (3, npix) [µK_CMB] of the sky at the channel's frequency ν_f, acquired by
the identity (no beam in the operator, no bandpass), with weights w_f = 1/σ_f² per pixel
and Stokes parameter [µK⁻²], zero inside the QUBIC patch. Its model is the components
mixed at ν_f, m_f(p) = Σ_c a_{f,c}(p) s_c(p) + n_f, a_f the mixing row at ν_f (CMB 1,
dust the MBB at the β_d of the pixel, or a free element in the blind fit). Its part of
the system, on the unknowns' pixels,

    A_ext x = Σ_f a_f ⊗ (w_f ∘ (a_f · x)),   b_ext = Σ_f a_f ⊗ (w_f ∘ m_f),
    χ²_ext = Σ_f Σ_{i,p} w_f (m_f − a_f · s)²,

is a term of the PCG system beside the focal planes (:class:`ExternalTerm`), its
per-pixel (3 ncomp)² blocks are added to the preconditioner's, and its derivative in a
mixing element enters the fits' gradients.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["ExternalChannel", "ExternalTerm"]


@dataclass
class ExternalChannel:
    """One external frequency map: ``nu`` its frequency [Hz], ``maps`` (3, npix) I, Q, U
    [µK_CMB], ``weight`` (3, npix) 1/σ² [µK⁻²] (0 where the channel is not used, e.g.
    inside the QUBIC patch), ``name`` a label (e.g. "Planck 143")."""

    nu: float
    maps: np.ndarray
    weight: np.ndarray
    name: str = ""


class ExternalTerm:
    """The external channels' term of the CMM system on the unknowns (module docstring):
    what ``SpectralImagingProblem`` uses of a term without convolution.

    channels : list of :class:`ExternalChannel`; pixels : the unknowns'
    :class:`~qubic_cl.mapmaking.problem.PixelSet`; ncomp : number of components. The
    mixing rows are set by :meth:`set_mixing` (the solver does it for each trial).
    """

    conv = None
    comm = None

    def __init__(self, channels, pixels, ncomp: int):
        self.channels = list(channels)
        self.pixels, self.ncomp = pixels, int(ncomp)
        self.map_slice = slice(0, self.ncomp)
        self.nu = np.array([float(c.nu) for c in self.channels])
        npix = pixels.npix
        for k, c in enumerate(self.channels):
            for name in ("maps", "weight"):
                v = np.asarray(getattr(c, name), np.float64)
                if v.shape != (3, npix) or not np.all(np.isfinite(v)):
                    raise ValueError(f"external: channel {k} ({c.name or c.nu}): {name} must "
                                     f"be a finite (3, {npix}) array, got shape {v.shape}")
            if np.any(np.asarray(c.weight) < 0):
                raise ValueError(f"external: channel {k} ({c.name or c.nu}): weight must be "
                                 f">= 0")
            if not (np.isfinite(c.nu) and 1e9 <= c.nu <= 1e13):
                raise ValueError(f"external: channel {k}: nu is in Hz and must lie in "
                                 f"[1e9, 1e13] (got {c.nu})")
        self.w = [pixels.pack(np.asarray(c.weight, np.float64)) for c in self.channels]
        self.m = [pixels.pack(np.asarray(c.maps, np.float64)) for c in self.channels]
        #: data values with a non-zero weight at the unknowns (what χ² per datum counts)
        self.ndata = int(sum(np.count_nonzero(w) for w in self.w))
        self.a = [np.ones(self.ncomp) for _ in self.channels]

    def set_mixing(self, rows):
        """One mixing row per channel: (ncomp,) for the whole sky or (n, ncomp) per unknown
        pixel."""
        rows = [np.asarray(r, np.float64) for r in rows]
        n = self.pixels.n
        if len(rows) != len(self.channels) or any(
                r.shape not in ((self.ncomp,), (n, self.ncomp)) or not np.all(np.isfinite(r))
                for r in rows):
            raise ValueError(f"external mixing: expected {len(self.channels)} finite rows of "
                             f"shape ({self.ncomp},) or ({n}, {self.ncomp})")
        self.a = rows

    def _rows(self, a):
        """(n, ncomp) view of a mixing row."""
        return np.broadcast_to(a, (self.pixels.n, self.ncomp))

    def reduce(self, y):
        return y

    # sums in a fixed order (not einsum, whose rounding may change with the arrays'
    # alignment): a resumed fit repeats its solves bit for bit
    def model(self, x, k: int) -> np.ndarray:
        """a_k · x (3, n) for the packed unknowns x (ncomp, 3, n)."""
        a = self._rows(self.a[k])
        out = np.zeros(np.shape(x)[1:])
        for c in range(self.ncomp):
            out += a[:, c] * x[c]
        return out

    def _spread(self, k: int, v) -> np.ndarray:
        """a_k ⊗ v (ncomp, 3, n) for v (3, n)."""
        a = self._rows(self.a[k])
        return np.stack([a[:, c] * v for c in range(self.ncomp)])

    def hthn_packed(self, x, pixels) -> np.ndarray:
        y = np.zeros_like(np.asarray(x, np.float64))
        for k, w in enumerate(self.w):
            y += self._spread(k, w * self.model(x, k))
        return y

    def hthn_packed_batch(self, X, pixels) -> np.ndarray:
        return np.array([self.hthn_packed(x, pixels) for x in X])

    def _b_packed(self, maps) -> np.ndarray:
        out = np.zeros((self.ncomp, 3, self.pixels.n))
        for k, (w, m) in enumerate(zip(self.w, maps)):
            out += self._spread(k, w * m)
        return out

    def rhs(self, nmaps, x_out=None) -> np.ndarray:
        """b_ext (ncomp, 3, npix) of the channels' maps."""
        if x_out is not None:
            raise ValueError("x_out: a sky fixed outside the unknowns is not supported with "
                             "external data in component map-making")
        return self.pixels.unpack(self._b_packed(self.m))

    def rhs_batch(self, nmaps, maps) -> np.ndarray:
        """b_ext of k sets of channel maps ``maps`` (k, nchannels, 3, npix)."""
        return np.array([self.pixels.unpack(self._b_packed([self.pixels.pack(m) for m in ms]))
                         for ms in maps])

    def residuals(self, x) -> list:
        """w_f ∘ (m_f − a_f · x) (3, n) of each channel [µK⁻¹]."""
        return [w * (m - self.model(x, k)) for k, (w, m) in enumerate(zip(self.w, self.m))]

    def chi2(self, x) -> float:
        return float(sum(np.vdot(m - self.model(x, k), r) for k, (m, r)
                         in enumerate(zip(self.m, self.residuals(x)))))

    def blocks(self) -> np.ndarray:
        """(n, coupled_entries(ncomp)) the per-pixel blocks of A_ext [µK⁻²], entries in the
        order of ``np.triu_indices(3 ncomp)`` over (c, i) → 3c + i."""
        n, nc = self.pixels.n, self.ncomp
        full = np.zeros((n, nc, 3, nc, 3))
        for k, w in enumerate(self.w):
            a = self._rows(self.a[k])
            for i in range(3):
                full[:, :, i, :, i] += a[:, :, None] * a[:, None, :] * w[i][:, None, None]
        r, c = np.triu_indices(3 * nc)
        return full.reshape(n, 3 * nc, 3 * nc)[:, r, c]
