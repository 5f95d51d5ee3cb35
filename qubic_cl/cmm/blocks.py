"""Exact per-pixel (3 ncomp)² blocks of Hᵀ N⁻¹ H for an acquisition with a mixing matrix.

The FMM block code (:mod:`qubic_cl.mapmaking.blocks`) runs the FMM build of the kernels
(``kernel_args()``): given a mixing acquisition it would see every sub-frequency on map 0
and ignore W, a wrong block diagonal. The blocks here follow from the identity the
mixing kernels satisfy (tests/operators/test_mixing.py):

    H_W s = H_sub (E s),   (E s)_j = Σ_c W[j, c] s_c,

H_sub the FMM acquisition with one map per sub-frequency (map_index = 0 … nsub − 1) on
the same geometry. E acts pixel by pixel (E_p = W ⊗ 1₃), so the diagonal block of
H_Wᵀ N⁻¹ H_W at pixel p is

    B(p)[(c, i), (c', k)] = Σ_{j, j'} W[j, c] W[j', c'] C_sub(p)[(j, i), (j', k)],

C_sub(p) the exact (3 nsub)² block of H_subᵀ N⁻¹ H_sub (``coupled_block_diagonal``,
which merges the hits of one (d, t) in one pixel, the cross terms of the sub-frequencies'
coinciding central peaks). C_sub does not depend on W: it is computed once per geometry
and each new β only costs the contraction. White noise N⁻¹ = diag(1/σ_d²), as in FMM.
Units µK⁻² (H in W/µK_CMB, σ in W; W dimensionless).
"""
from __future__ import annotations

import numpy as np

from ..mapmaking.blocks import (
    check_pixels,
    coupled_block_diagonal,
    coupled_entries,
    coupled_to_full,
)
from ..operators.acquisition import Acquisition

__all__ = ["component_blocks", "subfrequency_acquisition", "subfrequency_blocks"]


def subfrequency_acquisition(acq: Acquisition) -> Acquisition:
    """The FMM acquisition H_sub with one input map per sub-frequency on the geometry of
    the mixing acquisition ``acq`` (same instrument, pointing, nside, ν_j, Δν_j, dtype,
    Hᵀ mode, device and grouping)."""
    if not isinstance(acq, Acquisition) or acq.mixing is None:
        raise ValueError("acq: expected an Acquisition built with mixing=W")
    return Acquisition(acq.instrument, acq.pointing, acq.nside, acq.nu, acq.dnu,
                       map_index=np.arange(acq.nu.size), dtype=acq.dtype,
                       transpose=acq.transpose_mode, device=acq.device, grouping=acq.grouping)


def subfrequency_blocks(acq: Acquisition, sigma, pixels) -> np.ndarray:
    """(n, coupled_entries(nsub)) float64 [µK⁻²]: the (3 nsub)² blocks C_sub of
    :func:`subfrequency_acquisition` at the sorted RING ``pixels`` (n,), white noise σ
    (ndet,) [W] (entries as :func:`qubic_cl.mapmaking.blocks.coupled_block_diagonal`)."""
    pixels = check_pixels(pixels, acq.npix)
    return coupled_block_diagonal(subfrequency_acquisition(acq), sigma, pixels)


def component_blocks(sub_blocks, mixing, chunk: int = 8192) -> np.ndarray:
    """(n, coupled_entries(ncomp)) float64 [µK⁻²]: the exact component blocks B(p) of the
    module docstring from the sub-frequency blocks ``sub_blocks`` (n, coupled_entries(nsub))
    and the mixing matrix ``mixing``: one (nsub, ncomp) W for every pixel, or (n, nsub,
    ncomp), the W of each pixel (a β_d map); entries in the order of
    ``np.triu_indices(3 ncomp)`` over (c, i) → 3c + i (``coupled_to_full`` unpacks them,
    ``CoupledBlockPreconditioner`` inverts them). Processed ``chunk`` pixels at a time."""
    W = np.asarray(mixing, np.float64)
    if W.ndim not in (2, 3) or W.shape[-1] < 1 or not np.all(np.isfinite(W)):
        raise ValueError(f"mixing: expected a finite (nsub, ncomp) or (n, nsub, ncomp) array, "
                         f"got shape {W.shape}")
    nsub, ncomp = W.shape[-2:]
    C = np.asarray(sub_blocks, np.float64)
    if C.ndim != 2 or C.shape[1] != coupled_entries(nsub):
        raise ValueError(f"sub_blocks: expected shape (n, {coupled_entries(nsub)}) for "
                         f"nsub = {nsub} (the rows of mixing), got {C.shape}")
    if W.ndim == 3 and W.shape[0] != C.shape[0]:
        raise ValueError(f"mixing: one W per pixel expected ({C.shape[0]}), got {W.shape[0]}")
    r, c = np.triu_indices(3 * ncomp)
    out = np.empty((C.shape[0], r.size))
    for p0 in range(0, C.shape[0], chunk):
        full = coupled_to_full(C[p0:p0 + chunk], nsub).reshape(-1, nsub, 3, nsub, 3)
        if W.ndim == 2:
            B = np.einsum("ja,njikl,kb->naibl", W, full, W, optimize=True)
        else:
            Wp = W[p0:p0 + chunk]
            B = np.einsum("nja,njikl,nkb->naibl", Wp, full, Wp, optimize=True)
        out[p0:p0 + chunk] = B.reshape(-1, 3 * ncomp, 3 * ncomp)[:, r, c]
    return out
