"""Component map-making on noiseless data of one 150 GHz focal plane (QUBIC alone): the
fixed-β PCG reproduces the CMB and dust maps at the true β; the profile-χ² fit of a
constant β_d finds it from 0.2 away; bad input is refused naming the argument. Real
kernels on the default OpenCL device (PoCL on CI), nside 16, 31 detectors, 200 samples,
4 sub-frequencies, float64.

The data are made by the per-sub-frequency FMM acquisition applied to the mixed sub-
frequency skies Σ_c W[j, c] s_c, not by the mixing acquisition the solver uses. 6200
samples for 2 × 3 × 292 unknowns (the pixels some peak reaches): fewer samples than
unknowns would let every β fit the data exactly (χ² = 0 at any β)."""
import cmm_case
import numpy as np
import pytest
from cmm_case import BETA, NSIDE, SIGMA, SUB, relative_residual

from qubic_cl.cmm import ComponentMapMaker, mixing_matrix
from qubic_cl.operators.acquisition import Acquisition


@pytest.fixture(scope="module")
def case():
    c = cmm_case.case()
    tod = c.tod(mixing_matrix(SUB.nu, BETA))
    mm = ComponentMapMaker(c.acq, tod, np.full(c.inst.ndet, SIGMA))
    return mm, c.s_true, tod, c.good          # good: the well-covered pixels (39 of 292)


def test_fixed_beta_reproduces_the_components(case):
    """At the true β the noiseless solution is the input: measured 1.8e-6 (CMB U) of the
    RMS at most on the good pixels (287 PCG iterations), and χ² per sample 1.3e-20 where
    dᵀN⁻¹d per sample is 7e-3."""
    mm, s_true, tod, good = case
    sol = mm.solve(BETA)
    assert sol.pcg.converged and sol.beta_d == BETA
    assert sol.maps.shape == (2, 3, 12 * NSIDE ** 2)
    assert not sol.maps[..., ~mm.pixels.mask()].any()
    rel = relative_residual(sol.maps, s_true, good)
    assert np.all(rel < 1e-4), rel
    dnd = (tod ** 2).sum() / SIGMA ** 2 / tod.size
    assert sol.chi2_per_sample < 1e-12 * dnd
    assert np.allclose(sol.mixing[0], mixing_matrix(SUB.nu, BETA), rtol=0, atol=0)


@pytest.mark.slow
def test_beta_fit_recovers_beta_and_the_cmb(case):
    """From β₀ = β − 0.2: measured β error −3.7e-5 in 7 outer steps (PCG 288, 236, 240,
    246, 184, 114, 105 iterations), CMB residual ≤ 4.5e-5 of its RMS on the good pixels,
    11 s (validation/cmm_beta_fit.py prints them).

    The bound on the CMB: solving at β + 0.01 (measured) leaves 0.08 % (I), 0.9 % (Q) and
    1.2 % (U) of the CMB RMS (β − 0.01 the same), the dust leaking into the CMB linearly
    in the β error, so the |δβ| < 0.01 asserted here implies < 1.2 %: 2 % is that bound
    with a margin, and still far below the CMB RMS."""
    mm, s_true, _, good = case
    fit = mm.fit_beta(BETA - 0.2, beta_tol=1e-3)
    assert fit.converged
    assert abs(fit.beta_d - BETA) < 0.01, fit.beta_d
    rel = relative_residual(fit.solution.maps, s_true, good)
    assert np.all(rel[0] < 0.02), rel
    h = fit.history
    assert h[0].beta_d == pytest.approx(BETA - 0.2) and 3 <= len(h) <= 15
    assert all(s.converged and s.niter > 0 for s in h) and fit.pcg_iterations[-1] > 0
    assert fit.solution.chi2_per_sample == min(s.chi2_per_sample for s in h)
    assert fit.solution.beta_d == fit.beta_d


def test_bad_input_refused(case):
    mm, _, tod, _ = case
    acq = mm.acqs[0]
    sig = np.full(acq.ndet, SIGMA)
    for beta0 in (0.3, 3.5, np.nan):
        with pytest.raises(ValueError, match="beta0"):
            mm.fit_beta(beta0)
    for kw, name in ((dict(beta_tol=0.0), "beta_tol"), (dict(step=-0.1), "step"),
                     (dict(max_outer=2), "max_outer"), (dict(bounds=(0.1, 2.0)), "bounds")):
        with pytest.raises(ValueError, match=name):
            mm.fit_beta(1.5, **kw)
    with pytest.raises(ValueError, match="beta_d"):
        mm.solve(4.0)
    with pytest.raises(ValueError, match="beta_d, mixing"):
        mm.solve()
    with pytest.raises(ValueError, match="mixing"):
        mm.solve(mixing=np.ones((SUB.nsub + 1, 2)))           # W of the wrong shape
    with pytest.raises(ValueError, match="mixing"):
        mm.solve(mixing=np.ones((SUB.nsub, 3)))
    with pytest.raises(ValueError, match="components"):
        ComponentMapMaker(acq, tod, sig, components=("cmb", "sync"))
    with pytest.raises(ValueError, match="acqs"):
        ComponentMapMaker(acq, tod, sig, components=("cmb",))  # W has 2 columns
    fmm = Acquisition(acq.instrument, acq.pointing, NSIDE, SUB.nu, SUB.dnu)
    with pytest.raises(ValueError, match="acqs"):
        ComponentMapMaker(fmm, tod, sig)
    with pytest.raises(ValueError, match="tods"):
        ComponentMapMaker(acq, tod[:, :-1], sig)
    with pytest.raises(ValueError, match="sigmas"):
        ComponentMapMaker(acq, tod, -sig)
    with pytest.raises(ValueError, match="T_d"):
        ComponentMapMaker(acq, tod, sig, T_d=-20.0)
