"""The constant-β_d fit with noise: unbiased, with the scatter its Fisher information
predicts. The test case of tests/cmm_case.py (one 150 GHz focal plane of 31
detectors, 200 samples, 4 sub-frequencies, nside 16, float64), white noise.

The Fisher information of β_d with the component maps profiled out is the curvature of
the noiseless profile χ² (χ²_prof(β* + δ) = δ² F, χ²_prof(β*) = 0): σ_F = δ/√χ²_prof.
The noise level is set so that σ_F = 0.02 (σ_F ∝ σ). validation/cmm_noise.py runs the
same with 30 realisations (validation/results/cmm_noise.json)."""
import cmm_case
import numpy as np
import pytest
from cmm_case import BETA, SUB

from qubic_cl.cmm import ComponentMapMaker, mixing_matrix

NREAL = 8


def fisher_sigma(acq, tod, sigma, delta=1e-3):
    mm = ComponentMapMaker(acq, tod, np.full(acq.ndet, sigma), tol=1e-12)
    x0 = mm.solve(BETA).pcg.x
    return delta / np.sqrt(np.mean([mm.solve(BETA + s * delta, x0=x0).chi2 for s in (1, -1)]))


@pytest.mark.slow
def test_beta_scatter_is_the_fisher_sigma():
    """8 realisations: the mean within 3 σ_F/√8 of the truth, and the standard deviation
    inside the 99 % range of a sample of 8 from a Gaussian of σ_F ([0.38, 1.70] σ_F,
    χ² with 7 degrees of freedom). Seeds fixed: the numbers are those of every run."""
    c = cmm_case.case()
    acq, tod = c.acq, c.tod(mixing_matrix(SUB.nu, BETA))
    sigma = 1e-17 * 0.02 / fisher_sigma(acq, tod, 1e-17)
    sigma_f = fisher_sigma(acq, tod, sigma)
    rng = np.random.default_rng(0)
    betas = []
    for _ in range(NREAL):
        mm = ComponentMapMaker(acq, tod + rng.normal(0, sigma, tod.shape),
                               np.full(acq.ndet, sigma))
        fit = mm.fit_beta(BETA, beta_tol=sigma_f / 100, step=sigma_f)
        assert fit.converged
        betas.append(fit.beta_d)
    betas = np.array(betas)
    assert abs(betas.mean() - BETA) < 3 * sigma_f / np.sqrt(NREAL), betas
    assert 0.38 < betas.std(ddof=1) / sigma_f < 1.70, betas
