"""CMB angular power spectra and Gaussian CMB maps (spec 4.5, 8.3).

The templates are the table ``data/cmb_spectra_planck2018.npz`` made by
``scripts/make_cmb_spectra.py`` with camb at the Planck 2018 best fit, τ = 0.054: lensed
scalar C_ℓ and r = 1 tensor C_ℓ, ℓ = 0..4000, µK_CMB². Arrays are indexed by the true ℓ
(C[ℓ] is C_ℓ, without the ≈1 offset in ℓ of the reference's template interpolation).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from ._gaussian import synfast

__all__ = ["CMBSpectra", "cmb_spectra", "cmb_cls", "cmb_map", "CMB_SPECTRA_FILE"]

CMB_SPECTRA_FILE = Path(__file__).resolve().parent / "data" / "cmb_spectra_planck2018.npz"


@dataclass(frozen=True)
class CMBSpectra:
    """The CMB template table.

    Attributes
    ----------
    ell : (nell,) int, ℓ = 0..lmax.
    lensed_scalar : (4, nell) float64, TT, EE, BB, TE lensed scalar C_ℓ [µK²] (r = 0).
    tensor_r1 : (4, nell) float64, TT, EE, BB, TE tensor C_ℓ for r = 1 [µK²] (unlensed;
        zero above ℓ = params['tensor_lmax']).
    params : cosmological and camb parameters the table was made with.
    """

    ell: np.ndarray
    lensed_scalar: np.ndarray
    tensor_r1: np.ndarray
    params: dict

    @property
    def lmax(self) -> int:
        return len(self.ell) - 1


@lru_cache(maxsize=1)
def cmb_spectra() -> CMBSpectra:
    """Load the committed CMB template table (read once, arrays read-only)."""
    with np.load(CMB_SPECTRA_FILE, allow_pickle=False) as f:
        arrays = [f[k] for k in ("ell", "lensed_scalar", "tensor_r1")]
        params = json.loads(str(f["params"]))
    for a in arrays:
        a.flags.writeable = False
    return CMBSpectra(*arrays, params)


def cmb_cls(r: float = 0.0, A_lens: float = 1.0, lmax: int | None = None) -> np.ndarray:
    """(4, lmax+1) TT, EE, BB, TE C_ℓ [µK_CMB²], index = ℓ (spec 8.3).

    BB = A_lens · lensed_BB + r · tensor_BB: A_lens scales the lensing B modes only (the
    scalar BB is pure lensing). TT, EE, TE = lensed scalar + r · tensor, A_lens not applied
    (unlike the current reference code's map generation, which applies A_lens to all
    spectra; A_lens = 1 makes no difference).
    ``lmax`` defaults to the table's 4000.
    """
    s = cmb_spectra()
    lmax = s.lmax if lmax is None else int(lmax)
    if not 0 <= lmax <= s.lmax:
        raise ValueError(f"lmax: must be in [0, {s.lmax}] (got {lmax})")
    cls = s.lensed_scalar[:, :lmax + 1] + r * s.tensor_r1[:, :lmax + 1]
    cls[2] += (A_lens - 1.0) * s.lensed_scalar[2, :lmax + 1]
    return cls


def cmb_map(nside: int, r: float = 0.0, A_lens: float = 1.0, *, seed: int,
            lmax: int | None = None) -> np.ndarray:
    """(3, npix) Gaussian CMB I, Q, U [µK_CMB], HEALPix RING, galactic (spec 4.5).

    ``healpy.synfast(cmb_cls(r, A_lens), nside, lmax, new=True)`` after
    ``np.random.seed(seed)`` as the reference, without disturbing NumPy's global random
    state; ``lmax`` defaults to 3 nside − 1, no pixel window. Give every sky component its
    own seed: equal seeds give correlated fields.
    """
    return synfast(cmb_cls(r, A_lens), nside, seed, lmax)
