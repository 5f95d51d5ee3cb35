"""What the component map-maker returns: a fixed-mixing solve, the outer steps of a fit
and the fit itself."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..mapmaking.pcg import PCGResult

__all__ = ["BetaFit", "ComponentSolution", "FitStep"]


@dataclass
class ComponentSolution:
    """One fixed-β solve: ``maps`` (ncomp, 3, npix) [µK_CMB] (zero outside the unknowns),
    ``pcg`` its :class:`~qubic_cl.mapmaking.pcg.PCGResult` (x packed (ncomp, 3, n)),
    ``chi2`` (d − H s)ᵀ N⁻¹ (d − H s) summed over the focal planes (dimensionless),
    ``chi2_per_sample`` it divided by the number of samples (Σ ndet × nsamp),
    ``mixing`` the W of each focal plane ((nsub, ncomp), or (nreg, nsub, ncomp) per β_d
    region for a β_d map), ``beta_d`` the β_d solved at (a float, a (nreg,) map, or None
    for a W given directly), ``external_mixing`` the mixing rows of the external
    channels ((nchannels, ncomp), or a list of (n, ncomp) per unknown pixel for a β_d map;
    None without external data)."""

    maps: np.ndarray
    pcg: PCGResult
    chi2: float
    chi2_per_sample: float
    mixing: list
    beta_d: float | np.ndarray | None = None
    external_mixing: object = None


@dataclass
class FitStep:
    """One outer step of a fit (one solve of s): the trial ``beta_d`` (a float; a (nreg,)
    map for :meth:`ComponentMapMaker.fit_beta_map`; None for the blind fit, whose trial
    W of each focal plane is ``mixing``), the χ² per sample of its solve, the PCG
    iterations it took and whether the PCG converged, the seconds of the step."""

    beta_d: float | np.ndarray | None
    chi2_per_sample: float
    niter: int
    converged: bool
    seconds: float
    mixing: list | None = None


@dataclass
class BetaFit:
    """A fit of the mixing: the best ``beta_d`` tried (a float for
    :meth:`ComponentMapMaker.fit_beta`; a (12 nside_beta²,) map, NaN in the regions
    without unknowns, for :meth:`ComponentMapMaker.fit_beta_map`; None for
    :meth:`ComponentMapMaker.fit_blind`, whose W is ``solution.mixing``), its solution,
    whether the stopping rule was met (the next step would move every parameter by less
    than the tolerance), the outer steps in order, the seconds."""

    beta_d: float | np.ndarray | None
    solution: ComponentSolution
    converged: bool
    history: list = field(default_factory=list)
    seconds: float = 0.0

    @property
    def pcg_iterations(self) -> list:
        """PCG iterations of each outer step."""
        return [s.niter for s in self.history]
