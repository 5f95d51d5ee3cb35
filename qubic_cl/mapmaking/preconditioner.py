"""Block-Jacobi preconditioner of the map-making PCG: exact per-pixel 3×3 blocks of
Hᵀ N⁻¹ H for white noise, and their inverses.

For white noise N⁻¹ = diag(1/σ_d²) the diagonal 3×3 block of Hᵀ N⁻¹ H at pixel p of map
m is

    B_m(p) = Σ_{d, t < nsamp} S_dt S_dtᵀ / σ_d²,
    S_dt   = Σ_{j: map_index[j] = m} Σ_{peaks k of d at ν_j landing in p at t} val v,
    v      = (1, cos(2ψ + 4θ_hwp), sin(2ψ + 4θ_hwp)),

with val and the angles exactly as in the forward kernel. Several hits of one (d, t)
in one pixel are summed before the outer product (the cross terms). That happens at
every sample when several sub-frequencies see one map: the central peak (k = 0) points
along the detector's n at every ν_j, so all of them hit the same pixel. Low-order peaks
of neighbouring ν_j also meet at low nside. The kernel merges these hits exactly, so the
blocks equal the diagonal blocks of the explicit Hᵀ N⁻¹ H (checked against the NumPy
twin). A plain sum of val² v vᵀ over (d, t, j, k) would miss them, by up to a factor
nsub on the brightest peak. This improves on the reference's heuristic diagonal
preconditioners (spec 7.4), which leave out N⁻¹ and the Q/U structure.

Units: B in µK⁻² (val in W/µK_CMB, σ in W). Blocks are stored as the 6 unique entries
(II, IQ, IU, QQ, QU, UU).
"""
from __future__ import annotations

import numpy as np

from ..operators.acquisition import DualBandOperator
from ..operators.core import Operator

__all__ = ["block_diagonal", "invert_blocks", "BlockPreconditioner", "BLOCK_ENTRIES"]

#: order of the 6 unique entries of a symmetric 3×3 (I, Q, U) block
BLOCK_ENTRIES = ("II", "IQ", "IU", "QQ", "QU", "UU")
_ROW = np.array([0, 0, 0, 1, 1, 2])
_COL = np.array([0, 1, 2, 1, 2, 2])


def _check_sigma(sigma, ndet: int) -> np.ndarray:
    s = np.asarray(sigma, np.float64)
    if s.ndim == 0:
        s = np.full(ndet, float(s))
    if s.shape != (ndet,):
        raise ValueError(f"sigma: expected shape ({ndet},) (one σ per detector), "
                         f"got {s.shape}")
    if not np.all(np.isfinite(s) & (s > 0)):
        raise ValueError("sigma: white-noise levels must be finite and > 0 (W)")
    return s


def block_diagonal(acq, sigma) -> np.ndarray:
    """Exact 3×3 diagonal blocks of Hᵀ N⁻¹ H for white noise N⁻¹ = diag(1/σ_d²).

    Parameters
    ----------
    acq : Acquisition (or DualBandOperator: σ of both focal planes concatenated, blocks
        of the 150-band maps then the 220-band ones).
    sigma : (ndet,) white noise per sample [W] (a scalar is broadcast).

    Returns
    -------
    (nmap, npix, 6) float64 [µK⁻²], entries ``BLOCK_ENTRIES``, full sky RING (zero
    outside the pixel window the peaks can reach, and on pixels never hit).

    Computed on the device by ``project_block_diagonal`` (kernels/preconditioner.cl) with
    the deterministic partition of Hᵀ, so it is bit-reproducible on a given device.
    Padded samples (t >= nsamp) do not contribute. Precision: val/σ is ~1e-2 but val and
    1/σ alone are ~1e-21 and ~1e19, so val² and val²/σ² under/overflow float32. The
    kernel therefore gets g_d = 2^e/σ_d with one power of 2 chosen so that
    max_dj w_dj g_d ≈ 1 (w_dj bounds val), accumulates (val g)² products in the
    accumulator type (float64 when the device has it), and the host multiplies by
    2^(−2e) in float64, which is exact.
    """
    if isinstance(acq, DualBandOperator):
        a150, a220 = acq.bands
        s = _check_sigma(sigma, a150.ndet + a220.ndet)
        return np.concatenate([block_diagonal(a150, s[:a150.ndet]),
                               block_diagonal(a220, s[a150.ndet:])], axis=0)
    sigma = _check_sigma(sigma, acq.ndet)
    out = np.zeros((acq.nmap, acq.npix, 6))
    if acq.npeak_total == 0:
        return out
    dev, dt, acc = acq.device, acq.dtype, acq.acc_dtype
    # one power of 2 bringing the largest val·g to ~1 (val <= w_dj: exp(...) <= 1)
    amp = np.abs(acq.weight).max(axis=1) / sigma
    top = float(amp.max())
    e = -int(np.round(np.log2(top))) if top > 0 else 0
    g = np.ldexp(1.0 / sigma, e)
    counts = np.stack([pk.counts for pk in acq.peaks], axis=1)          # (ndet, nfreq)
    maxhits = max(1, int(counts.sum(axis=1).max()))
    nwin = acq.nmap * acq.npix_acc
    per = nwin * 8 * acc.itemsize
    nq = max(1, min(acq.npartials(), dev.max_alloc // per))
    lanes = acq.samples_per_item
    partials = dev.zeros((nq, nwin * 8), acc)
    scratch = dev.zeros((nq, nwin * 4), acc)
    hit_pix = dev.empty((nq * maxhits * lanes,), np.int32)
    hit_s = dev.empty((nq * maxhits * lanes * 2,), dt)
    hit_w = dev.empty((nq * maxhits,), dt)
    hit_map = dev.empty((nq * maxhits,), np.int32)
    k = dev.kernel(dt, "project_block_diagonal")
    k(dev.queue, (nq,), (1,), *acq.kernel_args(), dev.to_device(g, dt).data,
      np.int32(acq.nsamp), partials.data, np.int32(acq.nmap), np.int32(acq.pix0),
      np.int32(acq.npix_acc), scratch.data, hit_pix.data, hit_s.data, hit_w.data,
      hit_map.data, np.int32(maxhits))
    n = nwin * 8
    red = dev.empty((n,), acc)
    r = dev.kernel(dt, "reduce_partials")
    r(dev.queue, (n,), None, partials.data, np.int32(nq), np.int64(n), red.data)
    win = red.get().reshape(acq.nmap, acq.npix_acc, 8)[..., :6].astype(np.float64)
    out[:, acq.pix0:acq.pix0 + acq.npix_acc] = np.ldexp(win, -2 * e)
    return out


def _full_blocks(blocks) -> np.ndarray:
    """(..., 6) or (..., 3, 3) → (..., 3, 3) float64."""
    b = np.asarray(blocks, np.float64)
    if b.ndim >= 1 and b.shape[-1] == 6:
        full = np.empty(b.shape[:-1] + (3, 3))
        full[..., _ROW, _COL] = b
        full[..., _COL, _ROW] = b
        return full
    if b.ndim >= 2 and b.shape[-2:] == (3, 3):
        return b
    raise ValueError(f"blocks: expected shape (..., 6) or (..., 3, 3), got {b.shape}")


def invert_blocks(blocks, rcond: float = 1e-6) -> np.ndarray:
    """Inverse of each symmetric 3×3 block, truncated on ill-determined directions.

    Parameters
    ----------
    blocks : (..., 6) entries ``BLOCK_ENTRIES`` (as from :func:`block_diagonal`) or
        (..., 3, 3) symmetric matrices.
    rcond : relative eigenvalue cut, in (0, 1).

    Returns
    -------
    (..., 3, 3) float64. Where every |eigenvalue| of a block exceeds rcond · max |λ|,
    this is its inverse. Otherwise it is the pseudo-inverse restricted to the
    well-determined eigen-subspace: eigenvalues with |λ| <= rcond · max |λ| are dropped,
    as in ``np.linalg.pinv(B, rcond, hermitian=True)``. All-zero blocks give zero.

    Why this choice: a pixel seen under a single polarisation angle has
    B = w v vᵀ (rank 1). The direction orthogonal to v then gives zero in every row of H,
    so it is in the null space of Hᵀ N⁻¹ H. The truncated inverse is zero there, and the
    PCG (whose iterates stay in x0 + range(M)) leaves that unobservable combination at
    x0 instead of amplifying rounding noise. It keeps I + cQ + sU, which the data do
    measure. The I-only alternative would discard that. The price is that an almost (but
    not exactly) degenerate direction is never updated either; such pixels are usually
    cut from the unknowns anyway.
    """
    return _invert(blocks, rcond)[0]


def _invert(blocks, rcond):
    """invert_blocks and the rank kept of each block (0 for zero blocks)."""
    if not 0 < rcond < 1:
        raise ValueError(f"rcond: must lie in (0, 1) (got {rcond})")
    full = _full_blocks(blocks)
    shape = full.shape
    full = full.reshape(-1, 3, 3)
    out = np.zeros_like(full)
    rank = np.zeros(full.shape[0], int)
    scale = np.abs(full).max(axis=(1, 2))
    nz = np.nonzero(scale > 0)[0]
    if nz.size:
        b = full[nz] / scale[nz, None, None]                 # eigh on O(1) numbers
        b = 0.5 * (b + b.transpose(0, 2, 1))
        lam, vec = np.linalg.eigh(b)
        keep = np.abs(lam) > rcond * np.abs(lam).max(axis=1, keepdims=True)
        inv_lam = np.where(keep, 1.0 / np.where(keep, lam, 1.0), 0.0)
        inv = np.einsum("nik,nk,njk->nij", vec, inv_lam, vec)
        out[nz] = 0.5 * (inv + inv.transpose(0, 2, 1)) / scale[nz, None, None]
        rank[nz] = keep.sum(axis=1)
    return out.reshape(shape), rank.reshape(shape[:-2])


class BlockPreconditioner(Operator):
    """Block-Jacobi preconditioner M = (blockdiag A)⁻¹ on a pixel subset.

    Parameters
    ----------
    blocks : (nmap, npix, 6) full-sky blocks (entries ``BLOCK_ENTRIES``, e.g. from
        :func:`block_diagonal`), or a sequence of such arrays, which are summed. Use the
        sequence when several data sets constrain the same maps (A = Σ_k H_kᵀ N_k⁻¹ H_k,
        e.g. QUBIC plus the external-data weights as II, QQ, UU). A (npix, 6) array
        means nmap = 1.
    pixels : sorted, unique RING pixel indices of the unknowns, (n,).
    rcond : see :func:`invert_blocks`.
    stokes_axis : layout of the unknowns x: -1 (default) for (nmap, n, 3), 1 for
        (nmap, 3, n) (the layout of ``mapmaking.problem``).

    ``apply(x)`` (or ``M(x)``) returns M x in the layout of x, float64. A flat x of
    nmap·n·3 values is accepted too, and gives a flat result. M is symmetric
    (``M.T`` is M), and ``aslinearoperator()`` gives the scipy form for
    ``scipy.sparse.linalg.cg(..., M=...)``.
    """

    def __init__(self, blocks, pixels, rcond: float = 1e-6, stokes_axis: int = -1):
        if isinstance(blocks, (list, tuple)):
            if not blocks:
                raise ValueError("blocks: empty sequence")
            arrs = [np.asarray(b, np.float64) for b in blocks]
            if any(a.shape != arrs[0].shape for a in arrs):
                raise ValueError("blocks: all arrays of the sequence must have one shape "
                                 f"(got {[a.shape for a in arrs]})")
            blocks = np.sum(arrs, axis=0)
        b = np.asarray(blocks, np.float64)
        if b.ndim == 2:
            b = b[None]
        if b.ndim != 3 or b.shape[-1] != 6:
            raise ValueError(f"blocks: expected shape (nmap, npix, 6), got {b.shape}")
        pix = np.asarray(pixels)
        if pix.ndim != 1 or not np.issubdtype(pix.dtype, np.integer):
            raise ValueError("pixels: expected a 1-d integer array")
        if pix.size and (pix[0] < 0 or pix[-1] >= b.shape[1] or np.any(np.diff(pix) <= 0)):
            raise ValueError(f"pixels: must be sorted, unique and in [0, {b.shape[1]})")
        if stokes_axis not in (-1, 1):
            raise ValueError(f"stokes_axis: must be -1 ((nmap, n, 3)) or 1 ((nmap, 3, n)), "
                             f"got {stokes_axis}")
        self.pixels = pix.astype(np.int64)
        self.nmap, self.n = b.shape[0], pix.size
        self.stokes_axis = stokes_axis
        self.blocks = b[:, self.pixels]                                  # (nmap, n, 6)
        self.inverse, rank = _invert(self.blocks, rcond)                 # (nmap, n, 3, 3)
        nonzero = np.abs(self.blocks).max(axis=-1) > 0
        #: number of non-zero blocks inverted on a truncated subspace (rank < 3)
        self.ntruncated = int(np.count_nonzero(nonzero & (rank < 3)))
        self.shapein = self.shapeout = ((self.nmap, self.n, 3) if stokes_axis == -1
                                        else (self.nmap, 3, self.n))
        self.dtype = np.dtype(np.float64)

    def apply(self, x) -> np.ndarray:
        """M x for x of ``shapein`` (or flat), float64."""
        a = np.asarray(x, np.float64)
        flat = a.ndim == 1
        if flat:
            if a.size != np.prod(self.shapein):
                raise ValueError(f"x: expected {int(np.prod(self.shapein))} values, "
                                 f"got {a.size}")
            a = a.reshape(self.shapein)
        elif a.shape != self.shapein:
            raise ValueError(f"x: expected shape {self.shapein}, got {a.shape}")
        if self.stokes_axis == -1:
            y = np.einsum("mpij,mpj->mpi", self.inverse, a)
        else:
            y = np.einsum("mpij,mjp->mip", self.inverse, a)
        return y.ravel() if flat else y

    def _apply(self, x):
        return self.apply(x)

    _apply_transpose = _apply

    @property
    def T(self):
        return self
