"""Component map-making (CMM): the system of the focal planes and the fit of one dust
spectral index over the patch.

Data model of each focal plane (spec 3-4 with a mixing matrix):

    d = H_β s + n,   H_β s = Σ_j Δν_j 𝓗_{ν_j} Σ_c W_β[j, c] s_c,

s (ncomp, 3, npix) the component maps [µK_CMB at their reference frequencies], W_β the
mixing matrix of :func:`~qubic_cl.cmm.mixing.mixing_matrix` (CMB column 1, dust column
the MBB ratio at β), d (ndet, nsamp) [W], n Gaussian with the inverse covariance N⁻¹ of
the FMM (:class:`~qubic_cl.operators.invn.InvN`). The unknowns are the pixels the peaks
reach; external (Planck-like) maps, when given, constrain them too
(:mod:`qubic_cl.cmm.external`). A β_d map and the blind column are fitted by
:mod:`qubic_cl.cmm.fits`; this module's own fit is that of one β_d:

* At fixed β the component maps solve (Σ_bands H_βᵀ N⁻¹ H_β) s = Σ_bands H_βᵀ N⁻¹ d by PCG
  (:func:`~qubic_cl.mapmaking.pcg.pcg`), preconditioned by the inverses of the exact
  per-pixel (3 ncomp)² blocks of H_βᵀ N⁻¹ H_β (:mod:`qubic_cl.cmm.blocks`).
* β is the minimum of the profile χ²(β) = min_s (d − H_β s)ᵀ N⁻¹ (d − H_β s): every trial
  β re-solves s (warm-started from the s of the nearest β tried). This, not a β step at
  fixed s followed by a re-solve, because the dust amplitude and β are almost degenerate
  in the QUBIC bands: the dust TOD changes with β as ln(ν/ν₀) times itself, and the
  spread (standard deviation) of ln(ν/ν₀) is only ~9 % of its mean over the 150 band
  (~30 % over 150 + 220), so at fixed s a β step is pinned by the amplitude and
  alternating the two contracts |Δβ| by only ~ρ² ≈ 0.99 (0.92) per outer step, ρ the
  correlation of the amplitude and β derivatives. The profile puts the degeneracy in the linear
  solve, which handles it exactly, and its minimum is the joint minimum over (s, β).
* The 1-d minimisation: a downhill bracket from β₀ (steps growing by the golden ratio),
  then successive parabolic interpolation inside the bracket (a golden-section step when
  the parabola's vertex leaves it). Each outer step is one trial β (one PCG). It stops
  when the next step would move β by less than ``beta_tol`` from the best β tried.
"""
from __future__ import annotations

import hashlib
import time

import healpy as hp
import numpy as np

from ..mapmaking.blocks import coupled_block_diagonal, coupled_to_full
from ..mapmaking.cg import PCGResult
from ..mapmaking.pcg import pcg
from ..mapmaking.preconditioner import CoupledBlockPreconditioner
from ..mapmaking.problem import FocalPlaneTerm, PixelSet, SpectralImagingProblem
from ..operators.acquisition import Acquisition
from ..operators.invn import InvN
from ..sky.seds import NU0_DUST, T_D
from .blocks import component_blocks, subfrequency_acquisition
from .external import ExternalTerm
from .fits import fit_beta_map, fit_blind
from .mixing import BETA_RANGE, check_beta, check_components, mixing_matrix
from .results import BetaFit, ComponentSolution, FitStep
from .spatial import MixedTerm, PixelMixing, beta_regions, check_nside_beta, mixing_regions

__all__ = ["ComponentMapMaker"]

GOLDEN = 0.5 * (1 + 5 ** 0.5)


def _key(kind: str, arrays, x0) -> str:
    """SHA-1 naming one solve: what it is given (the mixing arrays) and its warm start."""
    h = hashlib.sha1(kind.encode())
    for a in arrays:
        h.update(np.ascontiguousarray(a, np.float64).tobytes())
    if x0 is not None:
        h.update(b"x0" + np.ascontiguousarray(x0, np.float64).tobytes())
    return h.hexdigest()


class ComponentMapMaker:
    """The CMM system of one or several focal planes observing the same components.

    Parameters
    ----------
    acqs : Acquisition or list of them, each built with ``mixing=W`` (nsub, ncomp) (any W
        of the right shape: the solver sets W for each β with ``set_mixing``).
    tods : (ndet, nsamp) data [W] of each acquisition.
    sigmas : (ndet,) white noise per sample [W] of each: the preconditioner blocks (white
        N⁻¹ = diag(1/σ²)), and N⁻¹ itself when ``invns`` is None.
    invns : InvN of each (e.g. with 1/f noise, the same nsamp_pad as its acquisition), or
        None for the white diag(1/σ²).
    components : component names of the mixing columns (:data:`~qubic_cl.cmm.COMPONENTS`).
    T_d [K], nu0 [Hz] : the dust SED's fixed temperature and reference frequency.
    pixels : sorted RING pixels of the unknowns; default every pixel some peak reaches.
    tol, maxiter : of each PCG (relative residual; iterations). rcond : truncation of the
        block inverses (:func:`~qubic_cl.mapmaking.preconditioner.invert_blocks`). The
        default, 1e-10, is lower than the FMM's 1e-6: the directions dropped stay at x0,
        and at 1e-6 the edge pixels' near-singular ones left a χ² floor (3e-15 per sample
        at the true β on the noiseless test case of tests/cmm, nside 16) that hid the
        profile's minimum (the χ² rise for Δβ = 0.001 is 7e-18 per sample); at 1e-10 the
        floor is 1e-20.
    external : None or a list of :class:`~qubic_cl.cmm.external.ExternalChannel`
        (Planck-like maps of the sky at their frequencies, weighted outside the patch):
        their term joins the system and the χ² (:mod:`qubic_cl.cmm.external`), and
        ``nsamples`` counts their weighted values at the unknowns as data too.

    Two attributes let a caller keep the solves of a fit (to resume it): ``steps``, None
    or a store with ``key in steps``, ``steps[key]`` (a mapping with ``x``, ``chi2``,
    ``niter``, ``converged``, ``seconds``) and ``steps.save(key, x, chi2, niter,
    converged, seconds, mixing)``, where ``key`` names what one solve is given (the
    mixing and the warm start): a solve found there is read back instead of solved, so
    a fit that reads its earlier solves back takes the same steps; ``on_solve``, None or
    ``f(solution, earlier_seconds)`` called after every solve (``earlier_seconds`` None
    for a solve of this run).
    """

    def __init__(self, acqs, tods, sigmas, invns=None, components=("cmb", "dust"),
                 T_d: float = T_D, nu0: float = NU0_DUST, pixels=None, tol: float = 1e-10,
                 maxiter: int = 1000, rcond: float = 1e-10, external=None):
        one = isinstance(acqs, Acquisition)
        acqs = [acqs] if one else list(acqs)
        tods = [tods] if one else list(tods)
        sigmas = [sigmas] if one else list(sigmas)
        invns = [invns] if one and invns is not None else invns
        self.components = check_components(components)
        self.ncomp = len(self.components)
        if not acqs or not all(isinstance(a, Acquisition) for a in acqs):
            raise ValueError("acqs: expected one or more Acquisition")
        for a in acqs:
            if a.mixing is None or a.mixing.shape[1] != self.ncomp:
                raise ValueError(f"acqs: every acquisition must be built with mixing=W of "
                                 f"{self.ncomp} columns (components {self.components})")
            if a.nside != acqs[0].nside:
                raise ValueError("acqs: all acquisitions must share nside")
        if len(tods) != len(acqs) or len(sigmas) != len(acqs) or (
                invns is not None and len(invns) != len(acqs)):
            raise ValueError(f"tods, sigmas, invns: one per acquisition ({len(acqs)})")
        self.T_d, self.nu0 = float(T_d), float(nu0)
        mixing_matrix(acqs[0].nu, 1.5, self.T_d, self.components, self.nu0)   # T_d, nu0
        self.acqs, self.tol, self.maxiter, self.rcond = acqs, float(tol), int(maxiter), rcond
        self.steps, self.on_solve = None, None
        self.sigmas, self.terms = [], []
        for k, (a, d, s) in enumerate(zip(acqs, tods, sigmas)):
            d = np.asarray(d, np.float64)
            if d.shape != a.shapeout or not np.all(np.isfinite(d)):
                raise ValueError(f"tods: entry {k} must be a finite {a.shapeout} array")
            s = np.asarray(s, np.float64)
            if s.shape != (a.ndet,) or not np.all(np.isfinite(s) & (s > 0)):
                raise ValueError(f"sigmas: entry {k} must be ({a.ndet},) finite and > 0 (W)")
            n = invns[k] if invns is not None else InvN(
                s, a.nsamp, a.pointing.period, nsamp_pad=a.nsamp_pad, dtype=a.dtype,
                device=a.device)
            self.sigmas.append(s)
            self.terms.append(FocalPlaneTerm(a, n, d, slice(0, self.ncomp)))
        self.nsamples = sum(a.ndet * a.nsamp for a in acqs)
        #: per focal plane, the FMM acquisition with one map per sub-frequency (H_sub)
        self.sub_acqs = [subfrequency_acquisition(a) for a in acqs]
        if pixels is None:
            pixels = self._reached()
        self.pixels = pixels if isinstance(pixels, PixelSet) else PixelSet(acqs[0].nside,
                                                                           pixels)
        self.external = ExternalTerm(external, self.pixels, self.ncomp) if external else None
        if self.external is not None:
            self.nsamples += self.external.ndata
        self.problem = SpectralImagingProblem(self._with_external(self.terms), self.pixels,
                                              self.ncomp)
        #: per focal plane, the W-independent sub-frequency blocks (n, nent_sub) [µK⁻²]
        self.sub_blocks = [coupled_block_diagonal(h, s, self.pixels.pixels)
                           for h, s in zip(self.sub_acqs, self.sigmas)]
        self._pixel_terms = None                  # built by the first β-map solve

    def _with_external(self, terms) -> list:
        return list(terms) + ([] if self.external is None else [self.external])

    def external_mixing(self, beta_d) -> np.ndarray | None:
        """(nchannels, ncomp) mixing rows of the external channels at a constant β_d (None
        without external data)."""
        if self.external is None:
            return None
        return mixing_matrix(self.external.nu, check_beta(beta_d), self.T_d, self.components,
                             self.nu0)

    def _reached(self) -> np.ndarray:
        """Pixels some peak of some focal plane reaches (Hᵀ of ones, any sub-frequency)."""
        seen = np.zeros(12 * self.acqs[0].nside ** 2, bool)
        for h in self.sub_acqs:
            seen |= np.abs(h.T(np.ones(h.shapeout)).reshape(h.nmap, 3, -1)[:, 0]).sum(0) > 0
        return np.flatnonzero(seen)

    # --- the mixing matrix -------------------------------------------------------------
    def mixing(self, beta_d) -> list:
        """W (nsub, ncomp) of each focal plane at β_d (in :data:`BETA_RANGE`)."""
        beta = check_beta(beta_d)
        return [mixing_matrix(a.nu, beta, self.T_d, self.components, self.nu0)
                for a in self.acqs]

    def _check_mixing(self, mixing) -> list:
        Ws = [mixing] if isinstance(mixing, np.ndarray) or (
            len(self.acqs) == 1 and np.ndim(mixing) == 2) else list(mixing)
        if len(Ws) != len(self.acqs):
            raise ValueError(f"mixing: expected one W per acquisition ({len(self.acqs)})")
        out = []
        for a, W in zip(self.acqs, Ws):
            W = np.asarray(W, np.float64)
            if W.shape != (a.nu.size, self.ncomp):
                raise ValueError(f"mixing: expected shape (nsub, ncomp) = ({a.nu.size}, "
                                 f"{self.ncomp}), got {W.shape}")
            if not np.all(np.isfinite(W)):
                raise ValueError("mixing: must be finite")
            out.append(W)
        return out

    def _blocks(self, Ws) -> list:
        blocks = [t.reduce(component_blocks(c, W))
                  for t, c, W in zip(self.terms, self.sub_blocks, Ws)]
        if self.external is not None:
            blocks.append(self.external.blocks())
        return blocks

    def preconditioner(self, mixing) -> CoupledBlockPreconditioner:
        """M = the inverses of the exact (3 ncomp)² blocks of Σ H_Wᵀ N⁻¹ H_W (white noise)
        at the unknowns, for the W of each focal plane (plus the external channels' blocks
        at their current mixing rows)."""
        return CoupledBlockPreconditioner(self._blocks(self._check_mixing(mixing)),
                                          self.pixels.pixels, self.ncomp, rcond=self.rcond)

    def _start(self, x0, blocks, M):
        """The warm start x0 projected on the directions M keeps, M B x0 (B the blocks of
        this mixing): the PCG moves x only inside them (x − x0 lies in the range of M),
        and the blocks' kept directions change with W, so components of a previous trial's
        x in directions this M drops would otherwise stay for good and leave a χ² floor
        (seen as a false minimum of the profile: a zero gradient at χ² > 0)."""
        if x0 is None:
            return None
        nc = self.ncomp
        full = coupled_to_full(np.sum(blocks, axis=0), nc)               # (n, 3nc, 3nc)
        v = np.asarray(x0, np.float64).reshape(3 * nc, -1)               # (3nc, n)
        # B x summed in a fixed order (a resumed fit repeats its solves bit for bit; the
        # einsum's reduction order may change with the arrays' alignment)
        Bx = np.zeros_like(v)
        for a in range(3 * nc):
            for b in range(3 * nc):
                Bx[a] += full[:, a, b] * v[b]
        return M.apply(Bx.reshape(nc, 3, -1))

    # --- the fixed-β solve ---------------------------------------------------------------
    def _residuals(self, x, terms=None):
        """(term, r, N⁻¹ r) of each focal plane for the packed unknowns x (ncomp, 3, n):
        r = d − H s [W] at the current mixing (float64)."""
        maps = self.pixels.unpack(x)
        for t in self.terms if terms is None else terms:
            m = t.E(maps) if isinstance(t, MixedTerm) else maps.reshape(t.acq.shapein)
            r = t.tod - np.asarray(t.acq(m), np.float64)
            yield t, r, t.invn(r)

    def chi2(self, x, terms=None) -> float:
        """Σ_bands (d − H s)ᵀ N⁻¹ (d − H s) (+ χ²_ext) for the packed unknowns x
        (ncomp, 3, n) at the acquisitions' current W (float64 residual and sum); ``terms``
        the β-map system's (:meth:`solve_map`) instead of the constant-W one."""
        total = sum(float(np.asarray(t.reduce(np.array([np.vdot(r, nr)])))[0])
                    for t, r, nr in self._residuals(x, terms))
        return total + (0.0 if self.external is None else self.external.chi2(x))

    def residual_maps(self, solution: ComponentSolution) -> list:
        """Per focal plane, y = H_subᵀ N⁻¹ (d − H s) (nsub, 3, npix) [µK⁻¹] at ``solution``
        (a :meth:`solve` or :meth:`solve_map` result, whose mixing the acquisitions hold):
        the derivative of χ² in an entry of W is ∂χ²/∂W_p[j, c] = −2 Σ_i s_c,i(p)
        y_j,i(p), since H s = H_sub(E s). At a solution of the normal equations it is also
        the derivative of the profile χ²(W) (``cmm.fits``): s's own change contributes
        nothing to first order."""
        beta_map = solution.beta_d is not None and np.ndim(solution.beta_d) == 1
        terms = self._pixel_terms[1] if beta_map else self.terms
        return [np.asarray(t.reduce(h.T(nr)), np.float64)
                for h, (t, _, nr) in zip([t.acq for t in terms] if beta_map else self.sub_acqs,
                                         self._residuals(solution.pcg.x, terms))]

    def solve(self, beta_d=None, mixing=None, x0=None, external_mixing=None
              ) -> ComponentSolution:
        """s at fixed β_d (in :data:`BETA_RANGE`) or fixed ``mixing`` (one (nsub, ncomp) W per
        focal plane; exactly one of the two; with external data, ``mixing`` needs
        ``external_mixing`` too: (nchannels, ncomp) rows); ``x0`` packed (ncomp, 3, n)
        initial guess."""
        if (beta_d is None) == (mixing is None):
            raise ValueError("beta_d, mixing: give exactly one")
        Ws = self.mixing(beta_d) if mixing is None else self._check_mixing(mixing)
        if self.external is not None:
            if mixing is not None and external_mixing is None:
                raise ValueError("external_mixing: needed with mixing when the system has "
                                 "external data")
            rows = self.external_mixing(beta_d) if mixing is None else external_mixing
            self.external.set_mixing(list(np.asarray(rows, np.float64)))
        for a, W in zip(self.acqs, Ws):
            a.set_mixing(W)
        ext = None if self.external is None else np.array(self.external.a)
        key = _key("W", Ws + ([] if ext is None else [ext]), x0)
        res, chi2, earlier = self._pcg(key, self.problem, lambda: self._blocks(Ws), x0,
                                       lambda x: self.chi2(x), Ws)
        sol = ComponentSolution(self.pixels.unpack(res.x), res, chi2, chi2 / self.nsamples,
                                Ws, None if beta_d is None else float(beta_d), ext)
        if self.on_solve is not None:
            self.on_solve(sol, earlier)
        return sol

    def _pcg(self, key, problem, blocks, x0, chi2, mixing):
        """(PCGResult, χ², seconds of an earlier run or None) of one solve at the mixing the
        operators hold: read back from ``steps`` when there, else solved (and saved)."""
        if self.steps is not None and key in self.steps:
            st = self.steps[key]
            res = PCGResult(np.asarray(st["x"], np.float64), bool(st["converged"]),
                            int(st["niter"]))
            return res, float(st["chi2"]), float(st["seconds"])
        t0 = time.perf_counter()
        blocks = blocks()
        M = CoupledBlockPreconditioner(blocks, self.pixels.pixels, self.ncomp, rcond=self.rcond)
        res = pcg(problem.A, problem.b(), M.apply, x0=self._start(x0, blocks, M), tol=self.tol,
                  maxiter=self.maxiter)
        c = chi2(res.x)
        if self.steps is not None:
            self.steps.save(key, res.x, c, res.niter, res.converged, time.perf_counter() - t0,
                            mixing)
        return res, c, None

    # --- a β_d map: the per-pixel mixing E on the host, H_β = H_sub E ---------------------
    def beta_region(self, nside_beta: int) -> np.ndarray:
        """(npix,) the region (RING pixel at ``nside_beta``) of every map pixel."""
        return beta_regions(self.acqs[0].nside, nside_beta)

    def _map_system(self, nside_beta: int):
        """(nside_beta, terms, problem) of the β-map system, built once per nside_beta:
        one :class:`~qubic_cl.cmm.spatial.MixedTerm` per focal plane, H_sub with the
        PixelMixing E on the unknowns (A = Σ Eᵀ H_subᵀ N⁻¹ H_sub E)."""
        if self._pixel_terms is None or self._pixel_terms[0] != nside_beta:
            region = self.beta_region(nside_beta)
            nreg = 12 * nside_beta ** 2
            terms = [MixedTerm(FocalPlaneTerm(h, t.invn, t.tod, slice(0, h.nmap), comm=t.comm),
                               PixelMixing(region, np.ones((nreg, h.nmap, self.ncomp))),
                               self.pixels.pixels)
                     for h, t in zip(self.sub_acqs, self.terms)]
            self._pixel_terms = (nside_beta, terms,
                                 SpectralImagingProblem(self._with_external(terms),
                                                        self.pixels, self.ncomp))
        return self._pixel_terms

    def solve_map(self, beta_map, x0=None) -> ComponentSolution:
        """s at a fixed β_d map: ``beta_map`` (12 nside_beta²,) RING, every value in
        :data:`BETA_RANGE` (regions without unknowns too: their value is unused);
        ``x0`` packed (ncomp, 3, n) initial guess. The preconditioner blocks are the exact
        ones of the pixel's own W (``component_blocks`` with one W per pixel)."""
        if "dust" not in self.components:
            raise ValueError("beta_map: a β_d map needs the 'dust' component")
        beta = np.asarray(beta_map, np.float64)
        nside_beta = hp.npix2nside(beta.size) if beta.ndim == 1 and hp.isnpixok(beta.size) \
            else None
        if nside_beta is None:
            raise ValueError(f"beta_map: expected a HEALPix map (12 nside_beta² values), got "
                             f"shape {beta.shape}")
        check_nside_beta(nside_beta, self.acqs[0].nside)
        for b in beta:
            check_beta(b, "beta_map")
        _, terms, problem = self._map_system(nside_beta)
        Ws = [mixing_regions(a.nu, beta, self.T_d, self.components, self.nu0)
              for a in self.acqs]
        for t, W in zip(terms, Ws):
            t.E.set_mixing(W)
        if self.external is not None:
            rows = mixing_regions(self.external.nu, beta, self.T_d, self.components,
                                  self.nu0)[terms[0].E.region[self.pixels.pixels]]
            self.external.set_mixing([rows[:, k] for k in range(rows.shape[1])])

        def blocks():
            out = [t.reduce(component_blocks(C, t.E.pixel_mixing(self.pixels.pixels)))
                   for t, C in zip(terms, self.sub_blocks)]
            return out + ([] if self.external is None else [self.external.blocks()])

        res, chi2, earlier = self._pcg(_key("beta_map", [beta], x0), problem, blocks, x0,
                                       lambda x: self.chi2(x, terms), Ws)
        ext = None if self.external is None else list(self.external.a)
        sol = ComponentSolution(self.pixels.unpack(res.x), res, chi2, chi2 / self.nsamples,
                                Ws, beta.copy(), ext)
        if self.on_solve is not None:
            self.on_solve(sol, earlier)
        return sol

    def fit_beta_map(self, beta0, nside_beta: int, beta_tol: float = 1e-3, step: float = 0.1,
                     max_outer: int = 100, bounds=BETA_RANGE) -> BetaFit:
        """β_d per pixel of a HEALPix map at ``nside_beta``, minimising the profile χ²
        (:func:`qubic_cl.cmm.fits.fit_beta_map`)."""
        return fit_beta_map(self, beta0, nside_beta, beta_tol, step, max_outer, bounds)

    def fit_blind(self, beta0, tol: float = 1e-3, step: float = 0.1, max_outer: int = 100,
                  anchors=None) -> BetaFit:
        """The dust column of W fitted per sub-frequency with no SED model
        (:func:`qubic_cl.cmm.fits.fit_blind`)."""
        return fit_blind(self, beta0, tol, step, max_outer, anchors)

    # --- the β fit -----------------------------------------------------------------------
    def fit_beta(self, beta0, beta_tol: float = 1e-3, step: float = 0.1,
                 max_outer: int = 30, bounds=BETA_RANGE) -> BetaFit:
        """β_d constant over the patch minimising the profile χ² (module docstring).

        beta0 : start, in ``bounds`` (default :data:`BETA_RANGE`); step : first trial
        offset, > 0; beta_tol : stop when the next step would move β by less, > 0;
        max_outer : at most this many trial β (each one PCG), >= 3.
        """
        lo, hi = (float(bounds[0]), float(bounds[1]))
        if not (BETA_RANGE[0] <= lo < hi <= BETA_RANGE[1]):
            raise ValueError(f"bounds: must satisfy {BETA_RANGE[0]} <= lo < hi <= "
                             f"{BETA_RANGE[1]} (got {bounds})")
        beta0 = check_beta(beta0, "beta0", (lo, hi))
        for name, v in (("beta_tol", beta_tol), ("step", step)):
            if not (np.isfinite(v) and 0 < v < hi - lo):
                raise ValueError(f"{name}: must lie in (0, {hi - lo}) (got {v})")
        if not (isinstance(max_outer, (int, np.integer)) and max_outer >= 3):
            raise ValueError(f"max_outer: must be an integer >= 3 (got {max_outer})")
        t_fit = time.perf_counter()
        tried, history = {}, []            # β -> ComponentSolution

        def f(beta):
            beta = float(np.clip(beta, lo, hi))
            if beta in tried:
                return tried[beta].chi2
            near = min(tried, key=lambda b: abs(b - beta)) if tried else None
            x0 = None if near is None else tried[near].pcg.x
            t0 = time.perf_counter()
            sol = self.solve(beta, x0=x0)
            tried[beta] = sol
            history.append(FitStep(beta, sol.chi2_per_sample, sol.pcg.niter,
                                   sol.pcg.converged, time.perf_counter() - t0))
            return sol.chi2

        def done(converged):
            best = min(tried, key=lambda b: tried[b].chi2)
            return BetaFit(best, tried[best], converged, history,
                           time.perf_counter() - t_fit)

        # bracket: a, b, c with f(b) <= f(a), f(c), going downhill from beta0
        a, b = beta0, float(np.clip(beta0 + step, lo, hi))
        if b == a:
            b = float(np.clip(beta0 - step, lo, hi))
        fa, fb = f(a), f(b)
        if fb > fa:
            a, b, fa, fb = b, a, fb, fa
        while True:
            c = float(np.clip(b + GOLDEN * (b - a), lo, hi))
            if c == b:                     # the minimum is at a bound of the range
                return done(False)
            fc = f(c)
            if fc >= fb:
                break
            if len(history) >= max_outer:
                return done(False)
            a, b, fa, fb = b, c, fb, fc
        if a > c:
            a, c, fa, fc = c, a, fc, fa
        # successive parabolic interpolation inside [a, c]
        while len(history) < max_outer:
            num = (b - a) ** 2 * (fb - fc) - (b - c) ** 2 * (fb - fa)
            den = (b - a) * (fb - fc) - (b - c) * (fb - fa)
            u = b - 0.5 * num / den if den != 0 else np.nan
            if not (np.isfinite(u) and a < u < c):          # golden step, larger side
                u = b + (c - b) / GOLDEN ** 2 if c - b > b - a else b - (b - a) / GOLDEN ** 2
            if abs(u - b) < beta_tol:
                return done(True)
            fu = f(u)
            if fu < fb:                    # u is the new best: shrink around it
                if u > b:
                    a, fa = b, fb
                else:
                    c, fc = b, fb
                b, fb = u, fu
            elif u > b:
                c, fc = u, fu
            else:
                a, fa = u, fu
        return done(False)
