"""Fisher forecast of the BB-spectra likelihood (spec 8.4): F_ab = ∂_a mᵀ C⁻¹ ∂_b m at a
fiducial, by central finite differences of the sky model, and the marginalised σ; C⁻¹ is
the likelihood's (``covmat.InverseCovariance``: Cholesky, or the pseudo-inverse of
``paper``)."""
from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .covmat import InverseCovariance, as_inverse, check_sizes
from .model import SkyModel
from .priors import ParameterSet

__all__ = ["FisherResult", "fisher"]


@dataclass
class FisherResult:
    """names (free parameters), fiducial (nfree,), matrix F (nfree, nfree), covariance
    F⁻¹, sigma (nfree,) marginalised σ = √diag F⁻¹, derivatives (nfree, n) ∂m/∂θ."""

    names: tuple
    fiducial: np.ndarray
    matrix: np.ndarray
    covariance: np.ndarray
    sigma: np.ndarray
    derivatives: np.ndarray

    def as_dict(self) -> dict:
        return {n: float(s) for n, s in zip(self.names, self.sigma)}


def fisher(model: SkyModel, params, cov, fiducial=None, steps=None,
           include_priors: bool = True) -> FisherResult:
    """Fisher matrix F_ab = ∂_a mᵀ C⁻¹ ∂_b m at the fiducial, by central finite
    differences of the model (one vectorised call), and the marginalised σ.

    cov : (n, n) [µK⁴] (applied through its Cholesky factor) or an ``InverseCovariance``
        (e.g. the pseudo-inverse of ``paper``; pass the likelihood's ``inverse`` so both
        use the same C⁻¹).

    fiducial : mapping name → value or (nfree,) array; default the config's ``init``.
    steps : mapping name → step or (nfree,); default 10⁻³ × (max − min) for uniform
        priors, 10⁻² σ for Gaussian ones. Gaussian priors add 1/σ² to F (include_priors);
        uniform boxes are ignored.
    """
    ps = params if isinstance(params, ParameterSet) else ParameterSet(params)
    c = cov.cov if isinstance(cov, InverseCovariance) else np.asarray(cov, float)
    check_sizes(None, c.shape, model)
    icov = as_inverse(cov)

    def per_param(x, default, name):
        if x is None:
            return default
        if isinstance(x, Mapping):
            bad = set(x) - set(ps.free_names)
            if bad:
                raise ValueError(f"{name}: {sorted(bad)} are not free parameters "
                                 f"{ps.free_names}")
            return np.array([float(x.get(n, v)) for n, v in zip(ps.free_names, default)])
        x = np.asarray(x, float)
        if x.shape != (ps.nfree,):
            raise ValueError(f"{name}: need ({ps.nfree},) for {ps.free_names}")
        return x

    theta0 = per_param(fiducial, ps.fiducial, "fiducial")
    h_default = np.array([1e-3 * (p.max - p.min) if p.prior == "uniform" else 1e-2 * p.sigma
                          for p in ps.free])
    h = per_param(steps, h_default, "steps")
    if np.any(h <= 0):
        raise ValueError("steps must be > 0")
    pts = np.concatenate([theta0 + np.diag(h), theta0 - np.diag(h)])
    m = model.flat(ps.full(pts))
    deriv = (m[:ps.nfree] - m[ps.nfree:]) / (2 * h[:, None])         # (nfree, n)
    F = icov.form(deriv)                                            # ∂mᵀ C⁻¹ ∂m
    if include_priors:
        for k, p in enumerate(ps.free):
            if p.prior == "gaussian":
                F[k, k] += 1.0 / p.sigma ** 2
    try:
        Finv = np.linalg.inv(F)
    except np.linalg.LinAlgError:
        raise ValueError(f"singular Fisher matrix: parameters {ps.free_names} are "
                         f"degenerate at the fiducial (e.g. A_d = 0 with α_d free)") from None
    Finv = 0.5 * (Finv + Finv.T)                 # F is symmetric; inv() only to rounding
    with np.errstate(invalid="ignore"):          # a negative variance: refused below
        sig = np.sqrt(np.diag(Finv))
    if not np.all(np.isfinite(sig)):
        raise ValueError("Fisher matrix not positive definite (degenerate parameters)")
    return FisherResult(ps.free_names, theta0, F, Finv, sig, deriv)
