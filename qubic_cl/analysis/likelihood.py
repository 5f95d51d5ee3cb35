"""BB-spectra likelihood: parameter configuration, covariance, Gaussian log-likelihood,
emcee sampling and Fisher forecasts (spec 8.4; decision 9).

Vectors are the flattened upper-triangle spectra, spectrum-major then ℓ:
``x[s * nbins + b]`` = D_b of pair s = (i, j), i ≤ j, row-major (``spectra.spectrum_pairs``).

Differences from the reference (documented choices):

* C⁻¹ is applied through a Cholesky factor C = L Lᵀ (``scipy.linalg.cholesky``;
  χ² = ‖L⁻¹ r‖² with L⁻¹ from a triangular solve), not ``np.linalg.pinv``. For a positive-definite C both give the same
  χ²; for a singular or indefinite C (e.g. a Monte-Carlo covariance from fewer
  realisations than the vector size) pinv silently drops/keeps the bad directions, while
  here it is a ValueError saying why.
* The sample-variance f_sky is a parameter: by default the measured effective f_sky of
  the apodised mask (``spectra.effective_fsky``; decision 9); ``PAPER_FSKY`` = 0.015 reproduces
  PAPER-ERA (gotcha 22).
* Fixed parameters' bounds are not checked (HEAD's ``log_prior`` checks them too).
* Walkers start at ``init + init_width · N(0, 1)`` redrawn inside the prior support
  (HEAD: N(init, width); PAPER-ERA: U[init, init + width]).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import emcee
import numpy as np
import scipy.linalg

from .model import PARAM_DEFAULTS, PARAM_NAMES, SkyModel
from .spectra import effective_fsky

__all__ = ["PAPER_FSKY", "Parameter", "ParameterSet", "upper_triangle", "data_vector",
           "noise_covariance", "sample_variance_covariance", "covariance", "cholesky",
           "GaussianLikelihood", "SampleResult", "sample", "FisherResult", "fisher"]

PAPER_FSKY = 0.015          # PAPER-ERA `_fill_sample_variance` hard-coded f_sky (gotcha 22)

_KEYS = {"free", "value", "prior", "min", "max", "mean", "sigma", "init", "init_width"}
_FREE_KEYS = _KEYS - {"free", "value"}


# ---------------------------------------------------------------------------------------
# Parameters
# ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Parameter:
    """One model parameter: fixed at ``value``, or free with a prior.

    prior 'uniform': flat on [min, max] (both required). prior 'gaussian': N(mean, sigma²),
    optionally truncated to [min, max]. ``init``/``init_width``: centre and Gaussian width
    of the walkers' starting points (defaults: the prior's centre; 1 % of the box or σ);
    ``init`` is also the fiducial of :func:`fisher`.
    """

    name: str
    free: bool
    value: float | None = None
    prior: str | None = None
    min: float = -math.inf
    max: float = math.inf
    mean: float | None = None
    sigma: float | None = None
    init: float | None = None
    init_width: float | None = None

    @classmethod
    def from_entry(cls, name: str, entry) -> "Parameter":
        if name not in PARAM_NAMES:
            raise ValueError(f"unknown parameter {name!r}; known: {', '.join(PARAM_NAMES)}")
        if isinstance(entry, Parameter):
            if entry.name != name:
                raise ValueError(f"{name}: given the Parameter of {entry.name!r}")
            if entry.free and entry.value is not None:
                raise ValueError(f"{name}: both fixed (value = {entry.value}) and free; a "
                                 f"free parameter takes 'init' as its starting point")
            if not entry.free and entry.value is None:
                raise ValueError(f"{name}: fixed parameter without a 'value'")
            return cls.from_entry(name, {k: v for k, v in entry.to_entry().items()
                                         if v is not None})    # re-validated
        if not isinstance(entry, Mapping):          # a bare number: fixed at that value
            try:
                return cls._fixed(name, float(entry))
            except (TypeError, ValueError):
                raise ValueError(f"{name}: need a number or a dict, got {entry!r}") from None
        bad = set(entry) - _KEYS
        if bad:
            raise ValueError(f"{name}: unknown key(s) {sorted(bad)}; allowed {sorted(_KEYS)}")
        has_prior = any(k in entry for k in _FREE_KEYS)
        free = entry.get("free")
        if free is None:
            if "value" in entry and has_prior:
                raise ValueError(f"{name}: both fixed ('value') and free (prior keys "
                                 f"{sorted(set(entry) & _FREE_KEYS)}); keep one of them")
            if not has_prior and "value" not in entry:
                raise ValueError(f"{name}: say 'free': true (with a prior) or false "
                                 f"(with a 'value')")
            free = has_prior
        if not isinstance(free, (bool, np.bool_)):
            raise ValueError(f"{name}: 'free' must be true or false (got {free!r})")
        if free and "value" in entry:
            raise ValueError(f"{name}: both fixed ('value') and free; a free parameter "
                             f"takes 'init' as its starting point")
        if not free:
            if has_prior:
                raise ValueError(f"{name}: fixed ('free': false) but given prior keys "
                                 f"{sorted(set(entry) & _FREE_KEYS)}; set 'free': true")
            if "value" not in entry:
                raise ValueError(f"{name}: fixed parameter without a 'value'")
            return cls._fixed(name, float(entry["value"]))
        return cls._free(name, entry)

    @classmethod
    def _fixed(cls, name, value):
        if not math.isfinite(value):
            raise ValueError(f"{name}: fixed value must be finite (got {value})")
        return cls(name, False, value=value)

    @classmethod
    def _free(cls, name, e):
        prior = e.get("prior")
        lo = float(e.get("min", -math.inf))
        hi = float(e.get("max", math.inf))
        if lo >= hi:
            raise ValueError(f"{name}: min = {lo} must be below max = {hi}")
        mean = sigma = None
        if prior == "uniform":
            if "min" not in e or "max" not in e or not (math.isfinite(lo) and math.isfinite(hi)):
                raise ValueError(f"{name}: uniform prior needs finite 'min' and 'max'")
            init = float(e.get("init", 0.5 * (lo + hi)))
            width = float(e.get("init_width", 0.01 * (hi - lo)))
        elif prior == "gaussian":
            if "mean" not in e or "sigma" not in e:
                raise ValueError(f"{name}: gaussian prior needs 'mean' and 'sigma'")
            mean, sigma = float(e["mean"]), float(e["sigma"])
            if not (sigma > 0 and math.isfinite(sigma) and math.isfinite(mean)):
                raise ValueError(f"{name}: gaussian prior needs finite mean and sigma > 0")
            init = float(e.get("init", min(max(mean, lo), hi)))
            width = float(e.get("init_width", sigma))
        else:
            raise ValueError(f"{name}: free parameter needs 'prior': 'uniform' (with "
                             f"'min', 'max') or 'gaussian' (with 'mean', 'sigma'); "
                             f"got {prior!r}")
        if not lo <= init <= hi:
            raise ValueError(f"{name}: init = {init} outside the prior bounds [{lo}, {hi}]")
        if not width > 0:
            raise ValueError(f"{name}: init_width must be > 0 (got {width})")
        return cls(name, True, prior=prior, min=lo, max=hi, mean=mean, sigma=sigma,
                   init=init, init_width=width)

    def to_entry(self) -> dict:
        """The config-dict entry of this parameter (round-trips through ``from_entry``)."""
        if not self.free:
            return {"free": False, "value": self.value}
        d = {"free": True, "prior": self.prior, "init": self.init,
             "init_width": self.init_width}
        if math.isfinite(self.min):
            d["min"] = self.min
        if math.isfinite(self.max):
            d["max"] = self.max
        if self.prior == "gaussian":
            d.update(mean=self.mean, sigma=self.sigma)
        return d


class ParameterSet:
    """The 11 model parameters (``model.PARAM_NAMES``), each fixed or free.

    ``ParameterSet(config)`` with config a mapping name → entry; an entry is a number
    (fixed value), a :class:`Parameter`, or a dict, e.g.::

        {"r":      {"free": True, "prior": "uniform", "min": -1, "max": 1,
                    "init": 0, "init_width": 0.02},
         "A_lens": {"free": False, "value": 1.0},
         "A_d":    {"free": True, "prior": "gaussian", "mean": 1, "sigma": 0.1, "min": 0},
         "beta_d": 1.54}

    Unlisted parameters are fixed at ``model.PARAM_DEFAULTS``. Free parameters keep the
    ``PARAM_NAMES`` order in θ (``free_names``).
    """

    def __init__(self, config: Mapping | None = None):
        config = {} if config is None else config
        if isinstance(config, ParameterSet):
            config = config.params
        if not isinstance(config, Mapping):
            raise ValueError(f"parameter config: need a mapping name → entry (got {config!r})")
        unknown = set(config) - set(PARAM_NAMES)
        if unknown:
            raise ValueError(f"unknown parameter(s) {sorted(unknown)}; "
                             f"known: {', '.join(PARAM_NAMES)}")
        self.params = {n: (Parameter.from_entry(n, config[n]) if n in config
                           else Parameter._fixed(n, PARAM_DEFAULTS[n])) for n in PARAM_NAMES}
        self.free = [p for p in self.params.values() if p.free]
        if not self.free:
            raise ValueError("no free parameter in the config")
        self.free_names = tuple(p.name for p in self.free)
        self.nfree = len(self.free)
        self._free_idx = np.array([PARAM_NAMES.index(n) for n in self.free_names])
        self._base = np.array([0.0 if p.free else p.value for p in self.params.values()])
        self._lo = np.array([p.min for p in self.free])
        self._hi = np.array([p.max for p in self.free])
        g = [k for k, p in enumerate(self.free) if p.prior == "gaussian"]
        self._g_idx = np.array(g, int)
        self._g_mean = np.array([self.free[k].mean for k in g])
        self._g_sigma = np.array([self.free[k].sigma for k in g])

    def to_dict(self) -> dict:
        return {n: p.to_entry() for n, p in self.params.items()}

    @property
    def fiducial(self) -> np.ndarray:
        """(nfree,) the free parameters' ``init`` values."""
        return np.array([p.init for p in self.free])

    def full(self, theta) -> np.ndarray:
        """θ (nfree,) or (nwalk, nfree) → full parameter arrays (…, 11) for the model."""
        theta = np.asarray(theta, float)
        if theta.shape[-1:] != (self.nfree,):
            raise ValueError(f"theta: last axis must be nfree = {self.nfree} "
                             f"({self.free_names}); got shape {theta.shape}")
        out = np.broadcast_to(self._base, theta.shape[:-1] + (len(PARAM_NAMES),)).copy()
        out[..., self._free_idx] = theta
        return out

    def log_prior(self, theta) -> np.ndarray:
        """ln prior (up to a constant) of θ (…, nfree); −inf outside the bounds."""
        theta = np.asarray(theta, float)
        inside = np.all((theta >= self._lo) & (theta <= self._hi), axis=-1)
        lp = np.zeros(theta.shape[:-1])
        if self._g_idx.size:
            z = (theta[..., self._g_idx] - self._g_mean) / self._g_sigma
            lp = lp - 0.5 * np.sum(z * z, axis=-1)
        return np.where(inside, lp, -np.inf)

    def initial(self, nwalkers: int, rng: np.random.Generator) -> np.ndarray:
        """(nwalkers, nfree) starting points init + init_width · N(0, 1) inside the bounds."""
        c = self.fiducial
        w = np.array([p.init_width for p in self.free])
        x = c + w * rng.standard_normal((nwalkers, self.nfree))
        for _ in range(100):
            bad = (x < self._lo) | (x > self._hi)
            if not bad.any():
                break
            x[bad] = (c + w * rng.standard_normal(x.shape))[bad]
        return np.clip(x, self._lo, self._hi)


# ---------------------------------------------------------------------------------------
# Spectra vectors and covariances
# ---------------------------------------------------------------------------------------
def upper_triangle(spectra) -> np.ndarray:
    """(…, nmaps, nmaps, nbins) symmetric spectra (the reference's storage, spec 8.2) →
    (…, nspec, nbins) in row-major upper-triangle order."""
    s = np.asarray(spectra, float)
    if s.ndim < 3 or s.shape[-2] != s.shape[-3]:
        raise ValueError(f"spectra: need (..., nmaps, nmaps, nbins) (got {s.shape})")
    i, j = np.triu_indices(s.shape[-2])
    return s[..., i, j, :]


def _flat_realisations(x, name) -> np.ndarray:
    x = np.asarray(x, float)
    if x.ndim == 3:
        return x.reshape(len(x), -1)
    if x.ndim == 2:
        return x
    raise ValueError(f"{name}: need (nreal, nspec, nbins) or (nreal, nspec*nbins) "
                     f"(got shape {x.shape})")


def data_vector(signal_spectra, noise_spectra=None) -> np.ndarray:
    """(nspec*nbins,) data: mean over realisations of the signal spectra minus the mean of
    the noise spectra (noise-bias removal, spec 8.4). Inputs (nreal, nspec, nbins) or
    flattened (nreal, nspec*nbins)."""
    d = _flat_realisations(signal_spectra, "signal_spectra").mean(axis=0)
    if noise_spectra is not None:
        n = _flat_realisations(noise_spectra, "noise_spectra")
        if n.shape[1] != d.size:
            raise ValueError(f"noise spectra length {n.shape[1]} != signal spectra length "
                             f"{d.size} (different binning or number of spectra?)")
        s_shape, n_shape = np.shape(signal_spectra)[1:], np.shape(noise_spectra)[1:]
        if len(s_shape) == len(n_shape) == 2 and s_shape != n_shape:
            raise ValueError(f"noise spectra (nspec, nbins) = {n_shape} != signal spectra "
                             f"{s_shape} (different binning or number of spectra?)")
        d = d - n.mean(axis=0)
    return d


def noise_covariance(noise_spectra, mode: str = "full") -> np.ndarray:
    """(n, n) Monte-Carlo noise covariance ``np.cov`` of the realisations (spec 8.4).

    noise_spectra : (nreal, nspec, nbins) residual-map spectra [µK²] (or flattened
        (nreal, n) for mode 'full'/'diag').
    mode : 'full' (all ℓ–ℓ' and spectrum–spectrum terms), 'ell' (the reference's
        ``diagonal`` option: only ℓ = ℓ' elements, all spectrum pairs), or 'diag' (only the
        variances).
    """
    x = np.asarray(noise_spectra, float)
    flat = _flat_realisations(x, "noise_spectra")
    if len(flat) < 2:
        raise ValueError("noise_spectra: need at least 2 realisations")
    cov = np.atleast_2d(np.cov(flat, rowvar=False))
    if mode == "full":
        return cov
    if mode == "diag":
        return np.diag(np.diag(cov))
    if mode == "ell":
        if x.ndim != 3:
            raise ValueError("mode 'ell' needs the (nreal, nspec, nbins) shape")
        nspec, nbins = x.shape[1:]
        b = np.arange(nspec * nbins) % nbins
        return np.where(b[:, None] == b[None, :], cov, 0.0)
    raise ValueError(f"mode: 'full', 'ell' or 'diag' (got {mode!r})")


def sample_variance_covariance(signal, ell_eff, delta_ell, fsky) -> np.ndarray:
    """(n, n) Gaussian sample variance of the cross-spectra (spec 8.4, gotcha 22)::

        Cov[(i1 i2) b, (j1 j2) b'] = δ_bb' [D^{i1 j1}_b D^{i2 j2}_b + D^{i1 j2}_b D^{i2 j1}_b]
                                      / ((2ℓ_b + 1) f_sky Δℓ)

    filled for every pair of spectra. signal : (nspec, nbins) noise-debiased mean signal
    spectra [µK²] (or flattened with ``len(ell_eff)`` bins); ell_eff (nbins,); delta_ell
    scalar or (nbins,); fsky a number or an apodised mask (→ ``spectra.effective_fsky``).
    """
    ell = np.atleast_1d(np.asarray(ell_eff, float))
    nbins = len(ell)
    if np.ndim(signal) == 1 and np.size(signal) % nbins:
        raise ValueError(f"signal: {np.size(signal)} values is not a multiple of nbins = "
                         f"{nbins} = len(ell_eff) (mismatched binning?)")
    D = np.asarray(signal, float).reshape(-1, nbins) if np.ndim(signal) == 1 else \
        np.asarray(signal, float)
    if D.ndim != 2 or D.shape[1] != nbins:
        raise ValueError(f"signal: need (nspec, nbins = {nbins}) (got {np.shape(signal)})")
    nspec = D.shape[0]
    nmaps = int(round((math.sqrt(8 * nspec + 1) - 1) / 2))
    if nmaps * (nmaps + 1) // 2 != nspec:
        raise ValueError(f"signal: {nspec} spectra is not n(n+1)/2 for any n")
    if np.ndim(fsky) > 0:
        fsky = effective_fsky(fsky)
    if not 0 < fsky <= 1:
        raise ValueError(f"fsky must be in (0, 1] (got {fsky})")
    try:
        dl = np.broadcast_to(np.asarray(delta_ell, float), ell.shape)
    except ValueError:
        raise ValueError(f"delta_ell: need a scalar or ({nbins},) like ell_eff (got shape "
                         f"{np.shape(delta_ell)})") from None
    full = np.empty((nmaps, nmaps, nbins))                 # symmetric D^{ij}
    i, j = np.triu_indices(nmaps)
    full[i, j] = D
    full[j, i] = D
    a, b = i, j                                            # spectrum s = (a_s, b_s)
    blocks = (full[a[:, None], a[None, :]] * full[b[:, None], b[None, :]]
              + full[a[:, None], b[None, :]] * full[b[:, None], a[None, :]])   # (s, t, nbins)
    blocks /= (2 * ell + 1) * fsky * dl
    cov = np.zeros((nspec, nbins, nspec, nbins))
    kb = np.arange(nbins)
    cov[:, kb, :, kb] = blocks.transpose(2, 0, 1)
    return cov.reshape(nspec * nbins, nspec * nbins)


def covariance(noise_spectra, signal=None, *, ell_eff=None, delta_ell=30.0, fsky=None,
               mode: str = "full") -> np.ndarray:
    """Total covariance: ``noise_covariance(noise_spectra, mode)`` plus, if ``signal``
    (nspec, nbins) is given, ``sample_variance_covariance(signal, ell_eff, delta_ell,
    fsky)`` (fsky required: the measured effective fsky, a mask, or ``PAPER_FSKY``).
    Checked positive definite (``cholesky``); the shapes of the inputs are checked before
    any computation."""
    x = np.asarray(noise_spectra, float)
    nreal = len(x) if x.ndim else 0
    sv = None
    if signal is not None:
        if ell_eff is None or fsky is None:
            raise ValueError("sample variance needs ell_eff and fsky (the measured "
                             "effective fsky of the apodised mask, or PAPER_FSKY = 0.015)")
        nb = np.size(ell_eff)
        if x.ndim == 3 and x.shape[2] != nb:
            raise ValueError(f"ell_eff has {nb} bins but the noise spectra {x.shape[2]} "
                             f"(mismatched binning)")
        if x.ndim == 3 and np.ndim(signal) == 2 and np.shape(signal) != x.shape[1:]:
            raise ValueError(f"signal spectra (nspec, nbins) = {np.shape(signal)} != noise "
                             f"spectra {x.shape[1:]} (different binning or spectra?)")
        sv = sample_variance_covariance(signal, ell_eff, delta_ell, fsky)
        n = int(np.prod(x.shape[1:])) if x.ndim in (2, 3) else None
        if n is not None and sv.shape[0] != n:
            raise ValueError(f"signal spectra give a {sv.shape[0]}-vector, noise spectra a "
                             f"{n}-vector (different binning or spectra?)")
    cov = noise_covariance(x, mode)
    if sv is not None:
        cov = cov + sv
    cholesky(cov, nreal=nreal if mode == "full" else None)
    return cov


#: A Cholesky pivot L_kk² below this fraction of C_kk means element k is (to rounding) a
#: linear combination of the previous ones: C is singular although the factorisation
#: succeeded (a rank-deficient C passes about half the time, with pivots ~1e-16).
_PIVOT_RTOL = 1e-12


def cholesky(cov, nreal: int | None = None) -> np.ndarray:
    """Lower Cholesky factor of a symmetric positive-definite covariance; ValueError (with
    the reason and advice) if it is not square, finite, symmetric or positive definite
    (including numerically singular: a relative pivot L_kk² / C_kk < 1e-12)."""
    c = np.asarray(cov, float)
    if c.ndim != 2 or c.shape[0] != c.shape[1]:
        raise ValueError(f"covariance: need a square matrix (got shape {c.shape})")
    if not np.all(np.isfinite(c)):
        raise ValueError("covariance: non-finite entries")
    scale = np.max(np.abs(c)) or 1.0
    if np.max(np.abs(c - c.T)) > 1e-10 * scale:
        raise ValueError("covariance: not symmetric")
    n = len(c)
    advice = ("a Monte-Carlo covariance from nreal realisations has rank ≤ nreal − 1: "
              "use nreal well above the vector size, mode='ell' or 'diag', or fewer "
              "bins/spectra; duplicated maps or spectra also make it singular")
    if nreal is not None and nreal - 1 < n:
        advice = (f"only {nreal} realisations for a {n}-element vector (rank ≤ "
                  f"{nreal - 1} < {n}): use nreal ≫ {n}, mode='ell' or 'diag', or fewer "
                  f"bins/spectra")
    try:
        L = scipy.linalg.cholesky(c, lower=True, check_finite=False)
    except np.linalg.LinAlgError:
        ev = np.linalg.eigvalsh(c)
        raise ValueError(f"covariance ({n}×{n}) is not positive definite: Cholesky failed; "
                         f"eigenvalues in [{ev[0]:.3g}, {ev[-1]:.3g}], "
                         f"{int(np.sum(ev <= 0))} ≤ 0. {advice}") from None
    pivot = np.diag(L) ** 2 / np.diag(c)
    k = int(np.argmin(pivot))
    if pivot[k] < _PIVOT_RTOL:
        raise ValueError(f"covariance ({n}×{n}) is not positive definite (numerically "
                         f"singular): element {k} is a linear combination of the previous "
                         f"ones to a relative {pivot[k]:.2g}. {advice}")
    return L


def _check_sizes(data_size, cov_shape, model):
    if len(cov_shape) != 2 or cov_shape[0] != cov_shape[1]:
        raise ValueError(f"covariance: need a square matrix (got shape {cov_shape})")
    if data_size is not None and data_size != cov_shape[0]:
        raise ValueError(f"data vector has {data_size} elements but the covariance is "
                         f"{cov_shape[0]}×{cov_shape[1]} (mismatched binning or spectra)")
    if model.size != cov_shape[0]:
        raise ValueError(f"model gives {model.nspec} spectra × {model.nbins} bins = "
                         f"{model.size} elements but the covariance is {cov_shape[0]}×"
                         f"{cov_shape[1]} (mismatched binning, ℓ range or map list)")


# ---------------------------------------------------------------------------------------
# Likelihood
# ---------------------------------------------------------------------------------------
class GaussianLikelihood:
    """ln P(θ) = ln prior(θ) − ½ (d − m(θ))ᵀ C⁻¹ (d − m(θ)) (spec 8.4), vectorised.

    data : (nspec*nbins,) or (nspec, nbins) [µK²]; cov : (n, n); model : SkyModel;
    params : ParameterSet or its config dict. Calling the object with θ (nwalk, nfree)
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
        cov = np.asarray(cov, float)
        _check_sizes(self.data.size, cov.shape, model)
        self.cov = cov
        L = cholesky(cov)
        # L⁻¹ once (triangular solve against I): χ² = ‖L⁻¹ r‖² is then one matrix product
        # per call (per-call triangular solves are ~1000x slower under threaded BLAS).
        self._Linv_T = scipy.linalg.solve_triangular(L, np.eye(len(L)), lower=True).T

    def chi2(self, theta) -> np.ndarray:
        """(nwalk,) χ² = rᵀ C⁻¹ r = ‖L⁻¹ r‖², C = L Lᵀ (Cholesky)."""
        theta = np.atleast_2d(theta)
        r = self.data - self.model.flat(self.params.full(theta))
        z = r @ self._Linv_T
        return np.sum(z * z, axis=1)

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
    mean, std, median, q16, q84, upper95 (95th percentile: the 95 % upper limit for r)."""

    names: tuple
    chain: np.ndarray
    flat_chain: np.ndarray
    log_prob: np.ndarray
    acceptance_fraction: np.ndarray
    autocorr_time: np.ndarray
    summary: dict
    sampler: emcee.EnsembleSampler = field(repr=False)


def sample(data, cov, model: SkyModel, params, nwalkers: int = 32, nsteps: int = 2000,
           discard: int | None = None, thin: int = 1, seed: int | None = None,
           initial=None, progress: bool = False) -> SampleResult:
    """Run emcee's EnsembleSampler (stretch move, ``vectorize=True``) on the posterior.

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
                        sampler.acceptance_fraction, tau, summary, sampler)


# ---------------------------------------------------------------------------------------
# Fisher
# ---------------------------------------------------------------------------------------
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

    fiducial : mapping name → value or (nfree,) array; default the config's ``init``.
    steps : mapping name → step or (nfree,); default 10⁻³ × (max − min) for uniform
        priors, 10⁻² σ for Gaussian ones. Gaussian priors add 1/σ² to F (include_priors);
        uniform boxes are ignored.
    """
    ps = params if isinstance(params, ParameterSet) else ParameterSet(params)
    cov = np.asarray(cov, float)
    _check_sizes(None, cov.shape, model)
    L = cholesky(cov)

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
    z = scipy.linalg.solve_triangular(L, deriv.T, lower=True)       # L⁻¹ ∂m
    F = z.T @ z
    if include_priors:
        for k, p in enumerate(ps.free):
            if p.prior == "gaussian":
                F[k, k] += 1.0 / p.sigma ** 2
    try:
        Finv = np.linalg.inv(F)
    except np.linalg.LinAlgError:
        raise ValueError(f"singular Fisher matrix: parameters {ps.free_names} are "
                         f"degenerate at the fiducial (e.g. A_d = 0 with α_d free)") from None
    sig = np.sqrt(np.diag(Finv))
    if not np.all(np.isfinite(sig)):
        raise ValueError("Fisher matrix not positive definite (degenerate parameters)")
    return FisherResult(ps.free_names, theta0, F, Finv, sig, deriv)
