"""Foreground spectral energy distributions in K_CMB, relative to a reference frequency
(spec 8.3; the fgbuster forms).

Broadcasting: ``nu`` of any shape (e.g. the (nsub,) sub-frequencies) and spectral
parameters of any mutually broadcastable shapes (scalars, or (npix,) maps for a
spatially varying β) give an array of shape ``nu.shape + params.shape``, e.g.
(nsub, npix) for a β_d map.
"""
from __future__ import annotations

import numpy as np

from ..constants import h, k_B
from .units import rj_to_cmb

__all__ = ["dust_sed", "sync_sed", "BETA_D", "T_D", "NU0_DUST", "BETA_S", "NU0_SYNC"]

BETA_D = 1.54        # dust spectral index (spec 4.4, 8.3)
T_D = 20.0           # dust temperature [K]
NU0_DUST = 353e9     # dust reference frequency [Hz]
BETA_S = -3.0        # synchrotron spectral index (PySM s0)
NU0_SYNC = 23e9      # synchrotron reference frequency [Hz]


def _outer(nu, *params):
    """ν reshaped to nu.shape + (1,)*p.ndim and the parameters broadcast to one shape p."""
    params = np.broadcast_arrays(*[np.asarray(p, float) for p in params])
    nu = np.asarray(nu, float)
    return (nu.reshape(nu.shape + (1,) * params[0].ndim), *params)


def dust_sed(nu, beta_d=BETA_D, T_d=T_D, nu0=NU0_DUST):
    """Modified black body f_d(ν) in K_CMB, f_d(ν₀) = 1 (spec 8.3).

    f_d(ν) = (e^{x₀} − 1)/(e^{x} − 1) · (ν/ν₀)^{1+β_d} · K_RJ2K_CMB(ν)/K_RJ2K_CMB(ν₀),
    x = hν/(k T_d): the ratio of the intensities (ν/ν₀)^{β_d} B_ν(T_d)/B_ν₀(T_d) expressed
    in K_CMB (the reference code's fgbuster form; the paper's printed formula has the
    exponential ratio inverted). ``nu``, ``nu0`` [Hz]; ``beta_d`` and ``T_d`` [K] scalars
    or maps.
    """
    nu, beta_d, T_d = _outer(nu, beta_d, T_d)
    x = h * nu / (k_B * T_d)
    x0 = h * nu0 / (k_B * T_d)
    return (np.expm1(x0) / np.expm1(x) * (nu / nu0) ** (1 + beta_d)
            * rj_to_cmb(nu) / rj_to_cmb(nu0))


def sync_sed(nu, beta_s=BETA_S, nu0=NU0_SYNC):
    """Synchrotron power law f_s(ν) = (ν/ν₀)^{β_s} K_RJ2K_CMB(ν)/K_RJ2K_CMB(ν₀) in K_CMB,
    f_s(ν₀) = 1 (spec 8.3). ``nu``, ``nu0`` [Hz]; ``beta_s`` scalar or map."""
    nu, beta_s = _outer(nu, beta_s)
    return (nu / nu0) ** beta_s * rj_to_cmb(nu) / rj_to_cmb(nu0)
