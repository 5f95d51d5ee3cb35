"""The Gaussian BB-spectra likelihood and its emcee sampling (spec 8.4).

ln P(θ) = ln prior(θ) − ½ χ²(θ), χ² = (d − m(θ))ᵀ C⁻¹ (d − m(θ)), for the data vector d
(``covmat.data_vector``), the covariance C (``covmat.covariance`` or
``covmat.spectra_covariance``), the sky model m (``model.SkyModel``) and the
parameters θ (``priors.ParameterSet``); C⁻¹ is a ``covmat.InverseCovariance``: the
Cholesky factor of a plain matrix (``covmat.cholesky``, ``mc``/``knox``) or the one given,
e.g. ``InverseCovariance(cov, "pinv")`` for the reference's pseudo-inverse (``paper``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import emcee
import numpy as np

from .covmat import InverseCovariance, as_inverse, check_sizes
from .model import SkyModel
from .priors import ParameterSet

__all__ = ["GaussianLikelihood", "SampleResult", "sample"]


class GaussianLikelihood:
    """ln P(θ) = ln prior(θ) − ½ (d − m(θ))ᵀ C⁻¹ (d − m(θ)) (spec 8.4), vectorised.

    data : (nspec*nbins,) or (nspec, nbins) [µK²]; cov : (n, n) [µK⁴] (applied through
    its Cholesky factor) or an ``InverseCovariance`` (its method, e.g. 'pinv', used as
    is); model : SkyModel; params : ParameterSet or its config dict. Attributes
    ``cov`` (n, n) and ``inverse`` (the InverseCovariance). Calling the object with θ (nwalk, nfree)
    returns (nwalk,) ln P — the function handed to ``emcee.EnsembleSampler(...,
    vectorize=True)``; model evaluations are skipped for walkers outside the prior.
    """

    def __init__(self, data, cov, model: SkyModel, params):
        self.model = model
        self.params = params if isinstance(params, ParameterSet) else ParameterSet(params)
        d = np.asarray(data, float)
        if d.ndim == 2 and d.shape != (model.nspec, model.nbins):
            raise ValueError(f"data: shape {d.shape} but the model gives "
                             f"({model.nspec}, {model.nbins}) (mismatched binning?)")
        if d.ndim not in (1, 2):
            raise ValueError(f"data: need (n,) or (nspec, nbins) (got shape {d.shape})")
        self.data = d.ravel()
        c = cov.cov if isinstance(cov, InverseCovariance) else np.asarray(cov, float)
        check_sizes(self.data.size, c.shape, model)
        self.inverse = as_inverse(cov)
        self.cov = self.inverse.cov

    def chi2(self, theta) -> np.ndarray:
        """(nwalk,) χ² = rᵀ C⁻¹ r (``InverseCovariance.chi2``: ‖L⁻¹ r‖² for C = L Lᵀ, or
        rᵀ C⁺ r with the pseudo-inverse)."""
        theta = np.atleast_2d(theta)
        r = self.data - self.model.flat(self.params.full(theta))
        return self.inverse.chi2(r)

    def log_like(self, theta) -> np.ndarray:
        return -0.5 * self.chi2(theta)

    def log_prior(self, theta) -> np.ndarray:
        return self.params.log_prior(theta)

    def log_prob(self, theta):
        """ln prior + ln L for θ (nwalk, nfree) → (nwalk,), or θ (nfree,) → float."""
        single = np.ndim(theta) == 1
        theta = np.atleast_2d(np.asarray(theta, float))
        lp = self.params.log_prior(theta)
        ok = np.isfinite(lp)
        if ok.any():
            lp[ok] += self.log_like(theta[ok])
        return float(lp[0]) if single else lp

    __call__ = log_prob


@dataclass
class SampleResult:
    """emcee output. chain (nkept, nwalkers, nfree) after discard/thin; flat_chain
    (nkept*nwalkers, nfree); log_prob (nkept, nwalkers); acceptance_fraction (nwalkers,);
    autocorr_time (nfree,) in steps (emcee, quiet=True); summary: per free parameter
    mean, std, median, q16, q84, upper95 (95th percentile: the 95 % upper limit for r);
    likelihood: the sampled posterior (its ``chi2`` at any θ)."""

    names: tuple
    chain: np.ndarray
    flat_chain: np.ndarray
    log_prob: np.ndarray
    acceptance_fraction: np.ndarray
    autocorr_time: np.ndarray
    summary: dict
    sampler: emcee.EnsembleSampler = field(repr=False)
    likelihood: GaussianLikelihood = field(repr=False)


def sample(data, cov, model: SkyModel, params, nwalkers: int = 32, nsteps: int = 2000,
           discard: int | None = None, thin: int = 1, seed: int | None = None,
           initial=None, progress: bool = False) -> SampleResult:
    """Run emcee's EnsembleSampler (stretch move, ``vectorize=True``) on the posterior of
    ``GaussianLikelihood(data, cov, model, params)`` (cov: (n, n) or an
    ``InverseCovariance``).

    discard defaults to nsteps // 4; ``seed`` seeds both the starting points and emcee's
    moves (reproducible); ``initial`` (nwalkers, nfree) overrides the starting points.
    """
    like = GaussianLikelihood(data, cov, model, params)
    ps = like.params
    if nwalkers < 2 * ps.nfree:
        raise ValueError(f"nwalkers = {nwalkers}: emcee needs ≥ 2 × nfree = {2 * ps.nfree}")
    discard = nsteps // 4 if discard is None else int(discard)
    if not 0 <= discard < nsteps:
        raise ValueError(f"discard = {discard} must be in [0, nsteps = {nsteps})")
    rng = np.random.default_rng(seed)
    p0 = ps.initial(nwalkers, rng) if initial is None else np.asarray(initial, float)
    if p0.shape != (nwalkers, ps.nfree):
        raise ValueError(f"initial: need ({nwalkers}, {ps.nfree}) (got {p0.shape})")
    sampler = emcee.EnsembleSampler(nwalkers, ps.nfree, like, vectorize=True)
    sampler.random_state = np.random.RandomState(rng.integers(2**32)).get_state()
    sampler.run_mcmc(p0, nsteps, progress=progress)
    chain = sampler.get_chain(discard=discard, thin=thin)
    flat = chain.reshape(-1, ps.nfree)
    tau = sampler.get_autocorr_time(discard=discard, thin=thin, quiet=True)
    q = np.percentile(flat, [16, 50, 84, 95], axis=0)
    summary = {n: {"mean": float(flat[:, k].mean()), "std": float(flat[:, k].std(ddof=1)),
                   "median": float(q[1, k]), "q16": float(q[0, k]), "q84": float(q[2, k]),
                   "upper95": float(q[3, k])}
               for k, n in enumerate(ps.free_names)}
    return SampleResult(ps.free_names, chain, flat,
                        sampler.get_log_prob(discard=discard, thin=thin),
                        sampler.acceptance_fraction, tau, summary, sampler, like)
