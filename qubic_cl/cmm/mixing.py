"""The mixing matrix W of component map-making: which weight each sky component has in
the sky each sub-frequency sees (``Acquisition(..., mixing=W)``).

Components are maps in µK_CMB at their reference frequency: the CMB (the same in
µK_CMB at every ν, so its column is 1) and the dust at ν₀ (353 GHz by default,
``qubic_cl.sky.seds.NU0_DUST``), whose column is the modified black body
a_d(ν_j; β_d, T_d) = f_d(ν_j)/f_d(ν₀) in µK_CMB of :func:`qubic_cl.sky.seds.dust_sed`.
"""
from __future__ import annotations

import numpy as np

from ..config import CMM_BETA_RANGE, CMM_COMPONENTS
from ..sky.seds import NU0_DUST, T_D, dust_sed

__all__ = ["BETA_RANGE", "COMPONENTS", "check_beta", "check_components", "mixing_matrix"]

#: the component names :func:`mixing_matrix` knows, in no particular order (the
#: configuration's ``cmm.components`` are checked against the same tuple)
COMPONENTS = CMM_COMPONENTS
#: physical range of a dust spectral index accepted by the CMM solver (Planck measures
#: β_d ≈ 1.5-1.6 with a sky dispersion of ~0.1; outside [0.5, 3] the fit has gone wrong;
#: the range of ``cmm.beta_start`` too)
BETA_RANGE = CMM_BETA_RANGE


def check_components(components) -> tuple:
    """``components`` as a tuple of known, distinct names; ValueError naming the argument
    otherwise."""
    if isinstance(components, str):
        components = (components,)
    try:
        comps = tuple(components)
    except TypeError:
        raise ValueError(f"components: expected a sequence of names among {COMPONENTS}, "
                         f"got {components!r}") from None
    if not comps:
        raise ValueError("components: at least one component is needed")
    for c in comps:
        if c not in COMPONENTS:
            raise ValueError(f"components: unknown component {c!r} (known: "
                             f"{', '.join(COMPONENTS)})")
    if len(set(comps)) != len(comps):
        raise ValueError(f"components: each component may appear once (got {comps})")
    return comps


def check_beta(beta_d, name: str = "beta_d", bounds=BETA_RANGE) -> float:
    """``beta_d`` as a float inside ``bounds`` (default :data:`BETA_RANGE`); ValueError
    naming ``name`` otherwise."""
    try:
        b = float(beta_d)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: expected a number, got {beta_d!r}") from None
    lo, hi = bounds
    if not (np.isfinite(b) and lo <= b <= hi):
        raise ValueError(f"{name}: must lie in the physical range [{lo}, {hi}] (got {beta_d})")
    return b


def mixing_matrix(nus, beta_d, T_d: float = T_D, components=("cmb", "dust"),
                  nu0: float = NU0_DUST) -> np.ndarray:
    """(nsub, ncomp) float64 mixing matrix W, dimensionless.

    W[j, c] is the weight of component map c (µK_CMB at its reference frequency) in the
    sky map (µK_CMB) at the sub-frequency ν_j: 1 for ``"cmb"``; for ``"dust"`` the MBB
    ratio f_d(ν_j; β_d, T_d)/f_d(ν₀) in µK_CMB (:func:`qubic_cl.sky.seds.dust_sed`),
    1 at ν_j = ν₀. The sub-frequency sky is then Σ_c W[j, c] s_c.

    Parameters
    ----------
    nus : (nsub,) sub-frequencies ν_j [Hz] (e.g. ``SubBands.nu``).
    beta_d : dust spectral index (a finite number; the solver checks the physical range).
    T_d : dust temperature [K], > 0.
    components : names among :data:`COMPONENTS`, in the order of the columns.
    nu0 : dust reference frequency [Hz], > 0.
    """
    comps = check_components(components)
    nus = np.atleast_1d(np.asarray(nus, float))
    if nus.ndim != 1 or nus.size == 0 or not np.all(np.isfinite(nus)):
        raise ValueError(f"nus: expected a non-empty 1-d array of finite frequencies [Hz], "
                         f"got shape {nus.shape}")
    if np.any((nus < 1e9) | (nus > 1e13)):
        raise ValueError(f"nus: frequencies are in Hz and must lie in [1e9, 1e13] (got {nus})")
    beta = check_beta(beta_d, bounds=(-np.inf, np.inf))
    for name, v in (("T_d", T_d), ("nu0", nu0)):
        if not (np.isscalar(v) and np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a finite number > 0 (got {v!r})")
    cols = {"cmb": lambda: np.ones_like(nus),
            "dust": lambda: dust_sed(nus, beta, float(T_d), float(nu0))}
    return np.stack([cols[c]() for c in comps], axis=-1)
