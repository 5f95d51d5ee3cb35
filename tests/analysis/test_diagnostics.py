"""Sanity checks of a fit (analysis.diagnostics) on synthetic chains."""
import math

import emcee
import numpy as np

from qubic_cl.analysis.diagnostics import (
    best_sample,
    chain_length_warnings,
    chi2_warnings,
    prior_edge_warnings,
    prior_edges,
    steps_over_tau,
)

NAMES = ("r", "A_d", "alpha_d")
LO, HI = np.array([-1.0, 0.0, -10.0]), np.array([1.0, 10.0, 10.0])


def gaussian_chain(mean, sigma, n=20000, seed=0):
    rng = np.random.default_rng(seed)
    return np.asarray(mean) + np.asarray(sigma) * rng.standard_normal((n, len(mean)))


def ar1_chain(rho, nsteps, nwalkers=16, seed=0):
    """(nsteps, nwalkers, 1) unit-variance AR(1) walkers: τ = (1 + ρ) / (1 − ρ) steps."""
    rng = np.random.default_rng(seed)
    e = rng.standard_normal((nsteps, nwalkers))
    x = np.empty_like(e)
    x[0] = e[0]
    for t in range(1, nsteps):
        x[t] = rho * x[t - 1] + np.sqrt(1 - rho**2) * e[t]
    return x[:, :, None]


# --- prior edge -------------------------------------------------------------------------
def test_gaussian_well_inside_the_prior_is_quiet():
    chain = gaussian_chain([0.01, 5.0, -0.4], [0.05, 1.0, 0.3])
    assert prior_edge_warnings(chain, NAMES, LO, HI) == []


def test_narrow_posterior_close_to_an_edge_is_quiet():
    """A_d = 0.10 ± 0.01 in [0, 10]: its 2.5 % quantile (0.08) is within 2 % of the width
    (0.2) of the edge, but 8 σ away from it: the data, not the prior, bound it."""
    chain = gaussian_chain([0.0, 0.10, -0.4], [0.05, 0.01, 0.3])
    assert prior_edge_warnings(chain, NAMES, LO, HI) == []


def test_posterior_truncated_at_the_lower_edge_warns():
    """A_d whose likelihood peaks at 0 = the prior's lower edge: a half-Gaussian."""
    chain = gaussian_chain([0.0, 0.0, -0.4], [0.05, 0.5, 0.3])
    chain[:, 1] = np.abs(chain[:, 1])
    (w,) = prior_edge_warnings(chain, NAMES, LO, HI)
    assert w.startswith("A_d:") and "lower prior edge 0" in w and "2.5 % quantile" in w


def test_posterior_pushed_into_the_upper_edge_warns():
    """alpha_d whose likelihood peaks beyond max = 10: the posterior rises up to the edge."""
    chain = gaussian_chain([0.0, 5.0, 11.0], [0.05, 1.0, 1.0])
    chain = chain[chain[:, 2] <= HI[2]]
    (w,) = prior_edge_warnings(chain, NAMES, LO, HI)
    assert w.startswith("alpha_d:") and "upper prior edge 10" in w and "97.5 % quantile" in w


def test_prior_edge_records_match_the_warnings():
    """Two edges reached (A_d truncated at 0, alpha_d pushed into 10): one record each,
    with the bound, the quantile and its level, in the order of the warnings."""
    chain = gaussian_chain([0.0, 0.0, 11.0], [0.05, 0.5, 1.0])
    chain[:, 1] = np.abs(chain[:, 1])
    chain = chain[chain[:, 2] <= HI[2]]
    recs = prior_edges(chain, NAMES, LO, HI)
    assert [(e["name"], e["edge"], e["bound"]) for e in recs] == [("A_d", "lower", 0.0),
                                                                  ("alpha_d", "upper", 10.0)]
    assert recs[0]["probability"] == 0.025 and recs[1]["probability"] == 0.975
    assert recs[0]["value"] == np.quantile(chain[:, 1], 0.025)
    assert recs[0]["value"] - recs[0]["bound"] < recs[0]["delta"]
    ws = prior_edge_warnings(chain, NAMES, LO, HI)
    assert [w.split(":")[0] for w in ws] == ["A_d", "alpha_d"]
    assert prior_edges(gaussian_chain([0.01, 5.0, -0.4], [0.05, 1.0, 0.3]),
                       NAMES, LO, HI) == []


def test_gaussian_prior_parameters_not_checked():
    chain = gaussian_chain([0.0, 0.0, -0.4], [0.05, 0.5, 0.3])
    chain[:, 1] = np.abs(chain[:, 1])
    assert prior_edge_warnings(chain, NAMES, LO, HI, uniform=[True, False, True]) == []


# --- χ² -----------------------------------------------------------------------------------
def test_chi2_far_from_ndof_warns():
    (w,) = chi2_warnings(300.0, ndata=33, nfree=3)
    assert "χ² = 300" in w and "ndof = 30" in w and "χ²/ndof = 10" in w
    # too good a fit: only testable for ndof > 50 (χ² ≥ 0); χ² = 50 for 200 is 7.5 σ low
    (w,) = chi2_warnings(50.0, ndata=203, nfree=3)
    assert "ndof = 200" in w and "overestimated" in w


def test_negative_chi2_is_blamed_on_an_indefinite_inverse():
    """χ² = rᵀ C⁻¹ r < 0 is impossible for a positive-definite C: the 'paper' recipe's
    pinv of an indefinite covariance (case 3 at full scale: χ² = −5.8e20)."""
    (w,) = chi2_warnings(-5.8e20, ndata=336, nfree=3)
    assert "negative χ²" in w and "indefinite" in w and "overestimated" not in w


def test_chi2_compatible_with_ndof_is_quiet():
    assert chi2_warnings(31.0, ndata=33, nfree=3) == []
    # a χ²(30) draw is within 5 √60 of 30 with probability ≈ 1
    draws = np.random.default_rng(1).chisquare(30, 1000)
    assert all(chi2_warnings(x, 33, 3) == [] for x in draws)


def test_chi2_without_degrees_of_freedom():
    (w,) = chi2_warnings(1.0, ndata=3, nfree=3)
    assert "not tested" in w


def test_best_sample_is_the_maximum_log_posterior():
    """(nsteps, nwalkers, nfree) chain: the sample closest to the peak of a Gaussian."""
    rng = np.random.default_rng(2)
    chain = rng.standard_normal((50, 8, 2))
    chain[17, 3] = [0.3, -0.2]                               # the peak itself
    log_prob = -0.5 * np.sum((chain - [0.3, -0.2]) ** 2, axis=-1)
    log_prob[0, 0] = np.nan
    np.testing.assert_array_equal(best_sample(chain, log_prob), [0.3, -0.2])


# --- chain length -------------------------------------------------------------------------
def test_short_correlated_chain_warns():
    """ρ = 0.99: τ ≈ 200 steps, so 2000 steps are ~10 τ < 50 τ."""
    chain = ar1_chain(0.99, 2000)
    tau = emcee.autocorr.integrated_time(chain, quiet=True)
    assert steps_over_tau(2000, tau) < 50
    (w,) = chain_length_warnings(tau, 2000, ("r",))
    assert "autocorrelation times long" in w and "τ(r)" in w and "analysis.nsteps" in w


def test_long_uncorrelated_chain_is_quiet():
    chain = ar1_chain(0.0, 2000)
    tau = emcee.autocorr.integrated_time(chain, quiet=True)
    assert steps_over_tau(2000, tau) > 1000
    assert chain_length_warnings(tau, 2000, ("r",)) == []


def test_non_finite_autocorrelation_time_warns():
    """A parameter whose walkers never move has τ = nan (0/0 autocorrelation)."""
    w = chain_length_warnings([1.2, np.nan], 2000, ("r", "A_d"))
    assert len(w) == 1 and w[0].startswith("A_d:") and "not finite" in w[0]
    assert math.isnan(steps_over_tau(2000, [np.nan]))
