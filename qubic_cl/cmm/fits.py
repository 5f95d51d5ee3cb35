"""Fits of many mixing parameters: β_d per low-resolution pixel, and the blind dust column.

Both minimise the profile χ²(θ) = min_s (d − H_θ s)ᵀ N⁻¹ (d − H_θ s) over the mixing
parameters θ, as the constant-β fit does (the dust amplitude and its SED are almost
degenerate in the QUBIC bands, so s is re-solved at every trial θ rather than alternated
with θ steps at fixed s). With many parameters the 1-d bracket of the constant fit gives
way to L-BFGS-B (scipy) with the exact gradient of the profile (variable projection: at
the solution s*(θ) of the normal equations ∂χ²/∂s = 0, so dχ²/dθ = ∂χ²/∂θ at fixed s*),

    ∂χ²/∂W_p[j, c] = −2 Σ_i s_c,i(p) y_j,i(p),  y = H_subᵀ N⁻¹ (d − H_θ s)

(``ComponentMapMaker.residual_maps``): one H_sub forward and transpose per trial on top of
its PCG. Every trial θ is one PCG, warm-started from the solution of the trial before.
The parameters are scaled so that one unit is ``step`` (L-BFGS-B's first step has unit
length); the fit stops when an iteration moves every parameter by less than the
tolerance (``converged``), or after ``max_outer`` trials, and returns the best trial.

* **β_d map** (:func:`fit_beta_map`): θ = β_d of every region (pixel at ``nside_beta``)
  holding unknowns; ∂W[j, dust]/∂β_d = ln(ν_j/ν₀) W[j, dust] (the MBB's (ν/ν₀)^{1+β_d}).
* **Blind** (:func:`fit_blind`): θ = the dust column W[j, dust] of every sub-frequency of
  every focal plane, with no SED, the CMB column staying 1. The TOD alone fix that column
  only up to a scale and a shift: with s_cmb' = s_cmb + κ s_dust, s_dust' = λ s_dust and
  W'[j, dust] = (W[j, dust] − κ)/λ the sky of every sub-frequency, hence the TOD, is
  unchanged. Two *anchors* remove both: the dust column is held at the starting MBB at
  two sub-frequencies (by default the lowest and the highest), which sets the dust map's
  scale (µK_CMB at ν₀ as the starting SED extrapolates it) and κ. An anchor at the wrong
  value leaks κ s_dust into the CMB: the blind fit frees the SED between the anchors,
  not at them.
"""
from __future__ import annotations

import time

import numpy as np
from scipy.optimize import minimize

from ..mapmaking.blocks import coupled_to_full
from .mixing import BETA_RANGE, check_beta, mixing_matrix
from .results import BetaFit, FitStep

__all__ = ["fit_beta_map", "fit_blind", "minimise_profile"]

#: the blind dust column is kept inside [BLIND_RANGE[0], BLIND_RANGE[1]] × its start
BLIND_RANGE = (0.05, 20.0)


def _check_fit_args(tol, step, max_outer, tol_name):
    for name, v in ((tol_name, tol), ("step", step)):
        if not (isinstance(v, (int, float, np.floating)) and np.isfinite(v) and v > 0):
            raise ValueError(f"{name}: must be a finite number > 0 (got {v!r})")
    if not (isinstance(max_outer, (int, np.integer)) and max_outer >= 3):
        raise ValueError(f"max_outer: must be an integer >= 3 (got {max_outer!r})")


def minimise_profile(fun, theta0, lo, hi, tol, max_outer: int, first=None) -> bool:
    """L-BFGS-B on ``fun(θ) -> (f, ∂f/∂θ)`` from ``theta0`` inside [lo, hi]; True when an
    iteration moved every θ_k by less than ``tol`` (a number or one per parameter; or
    L-BFGS-B met its own test), False after ``max_outer`` evaluations of ``fun``. ``fun``
    keeps what it needs of each trial; ``first`` its value at ``theta0`` if already known.

    f is divided by the largest |∂f/∂θ| at ``theta0``: L-BFGS-B's first step is the
    gradient itself, so the largest parameter moves by one unit (one ``step`` of the
    fits) whatever the scale of χ².
    """
    theta0 = np.array(theta0, float)
    f0, g0 = fun(theta0) if first is None else first
    scale = float(np.max(np.abs(g0))) if np.size(g0) else 0.0
    if not (np.isfinite(scale) and scale > 0):
        return True                               # flat: nothing to fit
    state = {"prev": theta0.copy(), "converged": False}

    def scaled(theta):
        if np.array_equal(theta, theta0):
            return f0 / scale, np.asarray(g0) / scale
        f, g = fun(theta)
        return f / scale, np.asarray(g) / scale

    def callback(intermediate_result):
        x = intermediate_result.x
        if np.all(np.abs(x - state["prev"]) < tol):
            state["converged"] = True
            raise StopIteration
        state["prev"] = np.array(x, float)

    res = minimize(scaled, theta0, jac=True, method="L-BFGS-B", bounds=list(zip(lo, hi)),
                   callback=callback, options={"maxfun": max_outer - 1,
                                               "maxiter": max_outer, "ftol": 0.0,
                                               "gtol": 0.0})
    return state["converged"] or bool(res.success)


class _Trials:
    """The trials of a fit: warm starts, the history, the best one."""

    def __init__(self, mm, max_outer):
        self.mm, self.max_outer = mm, max_outer
        self.history, self.best, self.last = [], None, None

    def record(self, sol, seconds, beta=None, mixing=None):
        self.history.append(FitStep(beta, sol.chi2_per_sample, sol.pcg.niter,
                                    sol.pcg.converged, seconds, mixing))
        self.last = sol
        if self.best is None or sol.chi2 < self.best.chi2:
            self.best = sol

    @property
    def x0(self):
        return None if self.last is None else self.last.pcg.x


def fit_beta_map(mm, beta0, nside_beta: int, beta_tol: float = 1e-3, step: float = 0.1,
                 max_outer: int = 100, bounds=BETA_RANGE) -> BetaFit:
    """β_d per region (RING pixel at ``nside_beta``) minimising the profile χ² (module
    docstring), for the :class:`~qubic_cl.cmm.ComponentMapMaker` ``mm``.

    beta0 : start, a number or a (12 nside_beta²,) map, in ``bounds`` (default
        :data:`~qubic_cl.cmm.BETA_RANGE`); beta_tol : stop when an iteration moves every
        β_d by less, > 0; step : β_d of one parameter unit (the first step's scale), > 0;
        max_outer : at most this many trials (each one PCG), >= 3.

    Returns a :class:`~qubic_cl.cmm.BetaFit` whose ``beta_d`` is the (12 nside_beta²,) map
    of the best trial, NaN in the regions without unknowns; each history step holds its
    trial map (regions without unknowns at their start).
    """
    _check_fit_args(beta_tol, step, max_outer, "beta_tol")
    lo, hi = float(bounds[0]), float(bounds[1])
    if not (BETA_RANGE[0] <= lo < hi <= BETA_RANGE[1]):
        raise ValueError(f"bounds: must satisfy {BETA_RANGE[0]} <= lo < hi <= "
                         f"{BETA_RANGE[1]} (got {bounds})")
    region = mm.beta_region(nside_beta)
    nreg = 12 * int(nside_beta) ** 2
    b0 = np.broadcast_to(np.asarray(beta0, float), (nreg,)).copy() if np.ndim(beta0) == 0 \
        else np.asarray(beta0, float)
    if b0.shape != (nreg,):
        raise ValueError(f"beta0: expected a number or {nreg} values (nside_beta "
                         f"{nside_beta}), got shape {np.shape(beta0)}")
    for b in b0:
        check_beta(b, "beta0", (lo, hi))
    pix = mm.pixels.pixels
    reg = region[pix]
    free = np.unique(reg)                          # regions holding unknowns
    d = mm.components.index("dust")
    lnnu = [np.log(a.nu / mm.nu0) for a in mm.acqs]
    trials = _Trials(mm, max_outer)
    t_fit = time.perf_counter()
    units = np.full(free.size, float(step))       # β_d of one parameter unit, per region

    def beta_of(theta):
        beta = b0.copy()
        beta[free] = np.clip(b0[free] + units * theta, lo, hi)
        return beta

    def evaluate(beta):
        t0 = time.perf_counter()
        sol = mm.solve_map(beta, x0=trials.x0)
        grad = np.zeros(nreg)
        s_d = sol.maps[d][:, pix]                                       # (3, n)
        for W, y, ln in zip(sol.mixing, mm.residual_maps(sol), lnnu):
            q = np.einsum("ip,jip->jp", s_d, y[:, :, pix])              # (nsub, n)
            dW = ln[None, :] * W[reg, :, d]                             # (n, nsub)
            grad += np.bincount(reg, (dW * q.T).sum(1), minlength=nreg)
        if mm.external is not None:                 # ∂χ²_ext/∂β_r, the same form
            x = sol.pcg.x
            for k, r in enumerate(mm.external.residuals(x)):
                da = np.log(mm.external.nu[k] / mm.nu0) * sol.external_mixing[k][:, d]
                grad += np.bincount(reg, da * (x[d] * r).sum(0), minlength=nreg)
        trials.record(sol, time.perf_counter() - t0, beta=beta)
        return sol, -2.0 * grad[free] / mm.nsamples

    def fun(theta):
        sol, g = evaluate(beta_of(theta))
        return sol.chi2_per_sample, g * units

    sol0, g0 = evaluate(b0)
    # regions differ by orders of magnitude in how well the TOD fix their β_d (a region at
    # the patch edge holds a few pixels seen by few peaks): the unit of each is scaled by
    # 1/√(its curvature) so that the profile's Hessian in the parameters is near a
    # multiple of the identity (capped at 10 steps for the regions the TOD barely see)
    curv = _beta_curvature(mm, sol0, reg, nreg, d, lnnu)[free]
    if np.any(curv > 0):
        units = step * np.sqrt(curv.max() / np.maximum(curv, curv.max() * 1e-2))
    converged = minimise_profile(fun, np.zeros(free.size), (lo - b0[free]) / units,
                                 (hi - b0[free]) / units, beta_tol / units, max_outer,
                                 first=(sol0.chi2_per_sample, g0 * units))
    best = trials.best
    beta = np.full(nreg, np.nan)
    beta[free] = best.beta_d[free]
    return BetaFit(beta, best, converged, trials.history, time.perf_counter() - t_fit)


def _beta_curvature(mm, sol, reg, nreg, d, lnnu, chunk: int = 8192) -> np.ndarray:
    """(nreg,) Gauss-Newton curvature of χ² in each region's β_d at fixed s, from the
    sub-frequency blocks: Σ_{p in r} vᵀ C_sub(p) v, v[(j, i)] = ln(ν_j/ν₀) W[j, dust] s_d,i(p)
    (the block-diagonal part of H_subᵀ N⁻¹ H_sub) [dimensionless]; the profile's curvature
    is smaller (the amplitude absorbs part of a β_d change) by a similar factor in every
    region, which is all the scaling of the parameters needs."""
    s_d = sol.maps[d][:, mm.pixels.pixels].T                        # (n, 3)
    out = np.zeros(nreg)
    for C, W, ln in zip(mm.sub_blocks, sol.mixing, lnnu):
        nsub = ln.size
        for p0 in range(0, reg.size, chunk):
            sl = slice(p0, p0 + chunk)
            v = (ln[None, :, None] * W[reg[sl], :, d][:, :, None] * s_d[sl][:, None, :])
            v = v.reshape(v.shape[0], 3 * nsub)
            full = coupled_to_full(C[sl], nsub)
            out += np.bincount(reg[sl], np.einsum("na,nab,nb->n", v, full, v), minlength=nreg)
    return out


def fit_blind(mm, beta0, tol: float = 1e-3, step: float = 0.1, max_outer: int = 100,
              anchors=None) -> BetaFit:
    """The dust column of W fitted per sub-frequency of every focal plane with no SED
    (module docstring), for the :class:`~qubic_cl.cmm.ComponentMapMaker` ``mm``.

    beta0 : β_d of the starting MBB column, in :data:`~qubic_cl.cmm.BETA_RANGE`; the
        external channels' dust elements are fitted too (focal planes ``len(acqs)``…, one
        sub-frequency each), so a channel at ν₀ can be an anchor;
    tol : stop when an iteration moves every element by less than ``tol`` times its
        start (a relative change), > 0; step : relative change of one parameter unit, > 0;
    max_outer : at most this many trials (each one PCG), >= 3;
    anchors : two (focal plane, sub-frequency) index pairs where the column stays at the
        starting MBB; default the lowest and the highest sub-frequency of all.

    Returns a :class:`~qubic_cl.cmm.BetaFit` with ``beta_d`` None; the fitted W of each
    focal plane is ``solution.mixing``, the external rows ``solution.external_mixing``
    (and ``history[k].mixing`` each trial's W of the focal planes then the channels).
    """
    _check_fit_args(tol, step, max_outer, "tol")
    beta0 = check_beta(beta0, "beta0")
    if "dust" not in mm.components or "cmb" not in mm.components:
        raise ValueError("components: the blind fit needs 'cmb' and 'dust'")
    d = mm.components.index("dust")
    # the external channels are the focal planes len(acqs)... with one "sub-frequency"
    nus_of = [a.nu for a in mm.acqs] + ([] if mm.external is None else
                                         [np.array([nu]) for nu in mm.external.nu])
    W0 = [mixing_matrix(nu, beta0, mm.T_d, mm.components, mm.nu0) for nu in nus_of]
    nqubic = len(mm.acqs)
    slots = [(k, j) for k, nu in enumerate(nus_of) for j in range(nu.size)]
    if len(slots) < 3:
        raise ValueError(f"the blind fit needs at least 3 sub-frequencies in all (got "
                         f"{len(slots)}): two are anchors")
    nus = np.array([nus_of[k][j] for k, j in slots])
    if anchors is None:
        anchors = [slots[int(np.argmin(nus))], slots[int(np.argmax(nus))]]
    anchors = [tuple(int(v) for v in a) for a in anchors]
    if len(set(anchors)) != 2 or any(a not in slots for a in anchors):
        raise ValueError(f"anchors: expected two distinct (focal plane, sub-frequency) pairs "
                         f"among {slots} (got {anchors})")
    free = [s for s in slots if s not in anchors]
    w0 = np.array([W0[k][j, d] for k, j in free])
    pix = mm.pixels.pixels
    trials = _Trials(mm, max_outer)
    t_fit = time.perf_counter()

    units = np.full(len(free), float(step))      # relative change of one parameter unit

    def mixing_of(theta):
        Ws = [W.copy() for W in W0]
        for (k, j), w in zip(free, w0 * (1 + units * theta)):
            Ws[k][j, d] = w
        return Ws

    def fun(theta):
        t0 = time.perf_counter()
        Ws = mixing_of(theta)
        ext = None if mm.external is None else np.concatenate(Ws[nqubic:])
        sol = mm.solve(mixing=Ws[:nqubic], x0=trials.x0, external_mixing=ext)
        # y of a focal plane's sub-frequency; w_f (m_f − a_f·s) of an external channel
        ys = mm.residual_maps(sol) + ([] if ext is None else
                                      [r[None] for r in mm.external.residuals(sol.pcg.x)])
        s_d = sol.maps[d][:, pix]
        grad = np.array([-2.0 * np.einsum("ip,ip->", s_d,
                                          ys[k][j][:, pix] if k < nqubic else ys[k][j])
                         for k, j in free])
        trials.record(sol, time.perf_counter() - t0, mixing=[W.copy() for W in Ws])
        return sol.chi2_per_sample, grad * w0 * units / mm.nsamples

    f0, g0 = fun(np.zeros(len(free)))
    # as for the β_d map, each element's unit is scaled by 1/√(its curvature): an external
    # channel's element is fixed by hundreds of pixels of deep data, a sub-frequency's by
    # the few peaks of QUBIC that see it (capped at 10 steps)
    curv = _blind_curvature(mm, trials.last, free, nqubic, d) * w0 ** 2
    if np.any(curv > 0):
        units[:] = step * np.sqrt(curv.max() / np.maximum(curv, curv.max() * 1e-2))
    g0 = g0 / step * units
    lo, hi = (BLIND_RANGE[0] - 1) / units, (BLIND_RANGE[1] - 1) / units
    converged = minimise_profile(fun, np.zeros(len(free)), lo, hi, tol / units, max_outer,
                                 first=(f0, g0))
    return BetaFit(None, trials.best, converged, trials.history, time.perf_counter() - t_fit)


def _blind_curvature(mm, sol, free, nqubic, d) -> np.ndarray:
    """Gauss-Newton curvature of χ² in each free blind element at fixed s [µK⁻² µK²]:
    Σ_p s_dᵀ C_sub(p)[j, j] s_d for sub-frequency j of a focal plane (its 3×3 block of
    the sub-frequency blocks), Σ_{p,i} w_f s_d,i² for an external channel."""
    s_d = sol.maps[d][:, mm.pixels.pixels]                              # (3, n)
    out = []
    for k, j in free:
        if k < nqubic:
            nsub = mm.acqs[k].nu.size
            full = coupled_to_full(mm.sub_blocks[k], nsub)[:, 3 * j:3 * j + 3, 3 * j:3 * j + 3]
            out.append(float(np.einsum("ip,pik,kp->", s_d, full, s_d)))
        else:
            out.append(float((mm.external.w[k - nqubic] * s_d ** 2).sum()))
    return np.array(out)
