"""The likelihood's parameters, each fixed or free with a prior (spec 8.4).

A :class:`ParameterSet` maps the free parameters θ (nfree,) to the 11-element parameter
vector of :class:`~qubic_cl.analysis.model.SkyModel` (``model.PARAM_NAMES`` order) and
gives their ln prior and the walkers' starting points.

Differences from the reference (documented choices):

* Fixed parameters' bounds are not checked (the reference's current ``log_prior`` checks
  them too).
* Walkers start at ``init + init_width · N(0, 1)`` redrawn inside the prior support (the
  reference's current code: N(init, width); the code of the paper: U[init, init + width]).
"""
from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from .model import PARAM_DEFAULTS, PARAM_NAMES

__all__ = ["Parameter", "ParameterSet"]

#: the keys of a parameter's config entry, and those that only a free parameter takes
_KEYS = {"free", "value", "prior", "min", "max", "mean", "sigma", "init", "init_width"}
_FREE_KEYS = _KEYS - {"free", "value"}


@dataclass(frozen=True)
class Parameter:
    """One model parameter: fixed at ``value``, or free with a prior.

    prior 'uniform': flat on [min, max] (both required). prior 'gaussian': N(mean, sigma²),
    optionally truncated to [min, max]. ``init``/``init_width``: centre and Gaussian width
    of the walkers' starting points (defaults: the prior's centre; 1 % of the box or σ);
    ``init`` is also the fiducial of ``fisher.fisher``.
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
    def from_entry(cls, name: str, entry) -> Parameter:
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
