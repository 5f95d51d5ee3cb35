"""BB sky model, covariance, likelihood, emcee sampling and Fisher (spec 8.3, 8.4)."""
import numpy as np
import pytest

from qubic_cl.analysis import covmat as _cov
from qubic_cl.analysis import likelihood as _lik
from qubic_cl.analysis.covmat import (
    PAPER_FSKY,
    cholesky,
    covariance,
    data_vector,
    noise_covariance,
    sample_variance_covariance,
)
from qubic_cl.analysis.fisher_matrix import fisher
from qubic_cl.analysis.likelihood import GaussianLikelihood, sample
from qubic_cl.analysis.model import PARAM_NAMES, SkyModel, reference_ell_eff, tophat_windows
from qubic_cl.analysis.priors import Parameter, ParameterSet
from qubic_cl.analysis.spectra import upper_triangle
from qubic_cl.sky.cmb import cmb_spectra
from qubic_cl.sky.seds import dust_sed, sync_sed

NUS = np.array([150e9, 220e9, 353e9])
ELL = reference_ell_eff()[:10]                 # 46.5 + 30k, k = 0..9
THETA0 = {"r": 0.05, "A_d": 10.0, "alpha_d": -0.42}
CFG = {"r": {"free": True, "prior": "uniform", "min": -1, "max": 1, "init": 0.05,
             "init_width": 0.01},
       "A_lens": {"free": False, "value": 1.0},
       "A_d": {"free": True, "prior": "uniform", "min": 0, "max": 100, "init": 10,
               "init_width": 0.5},
       "alpha_d": {"free": True, "prior": "uniform", "min": -5, "max": 5, "init": -0.42,
                   "init_width": 0.05}}


@pytest.fixture(scope="module")
def model():
    return SkyModel(NUS, ELL)


@pytest.fixture(scope="module")
def cov(model):
    """Monte-Carlo noise covariance (correlated noise between spectra) + sample variance."""
    rng = np.random.default_rng(7)
    n = model.size
    A = rng.standard_normal((n, n)) * 2e-4
    sigma = 3e-3 * (1 + np.arange(model.nspec))[:, None] * np.ones(model.nbins)
    noise = rng.standard_normal((4000, n)) @ (np.diag(sigma.ravel()) + A)
    return covariance(noise.reshape(-1, model.nspec, model.nbins), model(THETA0),
                      ell_eff=ELL, delta_ell=30, fsky=0.03)


# --- model ------------------------------------------------------------------------------
def test_model_shapes_and_vectorisation(model):
    rng = np.random.default_rng(0)
    p = model.as_array({"r": rng.uniform(0, .1, 5), "A_d": rng.uniform(1, 20, 5),
                        "alpha_d": -0.4, "A_s": 1.0, "eps": 0.3, "Delta_d": 0.9})
    out = model(p)
    assert out.shape == (5, model.nspec, model.nbins) == (5, 6, 10)
    for k in range(5):
        np.testing.assert_allclose(model(p[k]), out[k], rtol=1e-14)
    assert model(THETA0).shape == (6, 10)
    assert model.flat(p).shape == (5, 60)
    assert model.pairs == [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


def test_r_scaling_linear_and_cmb_only(model):
    base = {"A_lens": 0.0}
    d1 = model({**base, "r": 1.0})
    np.testing.assert_allclose(model({**base, "r": 0.03}), 0.03 * d1, rtol=1e-13)
    np.testing.assert_allclose(model({**base, "r": -0.2}), -0.2 * d1, rtol=1e-13)
    # A_d = 0: pure CMB, the same in every spectrum, templates at the true ℓ (decision 8)
    s = cmb_spectra()
    ell = np.arange(s.lmax + 1)
    cl = 0.8 * s.lensed_scalar[2] + 0.05 * s.tensor_r1[2]
    expect = np.interp(ELL, ell, cl) * ELL * (ELL + 1) / (2 * np.pi)
    out = model({"r": 0.05, "A_lens": 0.8, "A_d": 0.0, "A_s": 0.0})
    np.testing.assert_allclose(out, np.broadcast_to(expect, out.shape), rtol=1e-13)
    # spec 8.3 reference numbers at ℓ = 80 (their table: lensed 2.06e-3, tensor 0.0800 µK²)
    m80 = SkyModel([150e9], [80.0])
    assert m80.D_lensing[0] == pytest.approx(2.06e-3, rel=0.02)
    assert m80.D_tensor[0] == pytest.approx(0.0800, rel=0.02)


def test_dust_cross_is_geometric_mean_and_decorrelation(model):
    p = {"r": 0.0, "A_lens": 0.0, "A_d": 7.0, "alpha_d": -0.5, "beta_d": 1.6}
    d = model(p)
    auto = {i: d[model.pairs.index((i, i))] for i in range(3)}
    for s, (i, j) in enumerate(model.pairs):
        np.testing.assert_allclose(d[s], np.sqrt(auto[i] * auto[j]), rtol=1e-12)
    # amplitude at ν₀ = 353 GHz and ℓ = 80 is A_d
    m = SkyModel([353e9], [80.0])
    assert m(p)[0, 0] == pytest.approx(7.0, rel=1e-12)
    # SED: f_d(ν1) f_d(ν2)
    f = dust_sed(NUS, 1.6)
    np.testing.assert_allclose(d[1], 7.0 * f[0] * f[1] * (ELL / 80) ** -0.5, rtol=1e-12)
    # Δ_d < 1 lowers cross-spectra only; Δ_d at the pivots (217, 353 GHz) is the ratio
    dd = model({**p, "Delta_d": 0.8})
    for s, (i, j) in enumerate(model.pairs):
        if i == j:
            np.testing.assert_allclose(dd[s], d[s], rtol=1e-13)
        else:
            assert np.all(dd[s] < d[s])
    mp = SkyModel([217e9, 353e9], [80.0])
    ratio = mp({**p, "Delta_d": 0.8})[1] / mp(p)[1]
    assert ratio[0] == pytest.approx(0.8, rel=1e-12)


def test_synchrotron_and_correlation_term():
    m = SkyModel([30e9, 150e9], [80.0, 120.0])
    p = {"r": 0.0, "A_lens": 0.0, "A_d": 4.0, "A_s": 1.0, "alpha_d": -0.4, "alpha_s": -0.6}
    d0 = m(p)
    d1 = m({**p, "eps": 1.0})
    # ε = 1, equal α: the total is (√A_d f_d + √A_s f_s)² — a perfectly correlated sum
    pe = {**p, "alpha_s": -0.4, "eps": 1.0}
    amp = 2.0 * dust_sed(m.nus) + 1.0 * sync_sed(m.nus)
    expect = (np.array([amp[i] * amp[j] for i, j in m.pairs])[:, None]
              * (m.ell_eff / 80) ** -0.4)
    np.testing.assert_allclose(m(pe), expect, rtol=1e-12)
    assert np.all(d1 > d0)


def test_windows_and_reference_grid():
    # δ-function windows at integer ℓ reproduce the ℓ_eff evaluation (windows act on C_ℓ)
    ells = np.array([50, 80, 110])
    w = np.zeros((3, 201))
    w[np.arange(3), ells] = ells * (ells + 1) / (2 * np.pi)
    p = {"r": 0.05, "A_d": 3.0, "alpha_d": -0.3, "A_s": 0.5, "eps": 0.2}
    np.testing.assert_allclose(SkyModel(NUS, windows=w)(p), SkyModel(NUS, ells)(p),
                               rtol=1e-12)
    # top-hat D_ℓ windows average D_ℓ over the bin
    edges = np.arange(32, 333, 30)
    mw = SkyModel(NUS, windows=tophat_windows(edges))
    np.testing.assert_allclose(mw.ell_eff, ELL)
    s = cmb_spectra()
    ell = np.arange(32, 332)
    dl = ell * (ell + 1) / (2 * np.pi) * s.lensed_scalar[2, ell]
    np.testing.assert_allclose(mw.D_lensing, dl.reshape(10, 30).mean(axis=1), rtol=1e-12)
    # constant dust (α = 0) is exactly A_d f f in every bin
    d = mw({"r": 0.0, "A_lens": 0.0, "A_d": 2.0, "alpha_d": 0.0})
    np.testing.assert_allclose(d, SkyModel(NUS, ELL)({"r": 0.0, "A_lens": 0.0, "A_d": 2.0,
                                                      "alpha_d": 0.0}), rtol=1e-12)
    # the reference's linspace(1, 4001, 4000) grid shifts the templates by ≈ 1 in ℓ
    mt, mr = SkyModel(NUS, ELL), SkyModel(NUS, ELL, template_grid="reference")
    s_l = cmb_spectra().lensed_scalar[2]
    shifted = np.interp(ELL - 1, np.arange(len(s_l)), s_l) * ELL * (ELL + 1) / (2 * np.pi)
    np.testing.assert_allclose(mr.D_lensing, shifted, rtol=2e-3)
    assert not np.allclose(mr.D_lensing, mt.D_lensing, rtol=1e-3)


# --- parameters -------------------------------------------------------------------------
def test_parameter_config_fix_and_free():
    ps = ParameterSet(CFG)
    assert ps.free_names == ("r", "A_d", "alpha_d")
    full = ps.full(np.array([[0.1, 2.0, -1.0]]))
    assert full.shape == (1, len(PARAM_NAMES))
    assert full[0, PARAM_NAMES.index("r")] == 0.1
    assert full[0, PARAM_NAMES.index("A_lens")] == 1.0
    assert full[0, PARAM_NAMES.index("beta_d")] == pytest.approx(1.54)
    # fixing A_d (bare number) and freeing A_lens with a Gaussian prior
    ps2 = ParameterSet({**CFG, "A_d": 0.0, "alpha_d": {"free": False, "value": -1},
                        "A_lens": {"prior": "gaussian", "mean": 1, "sigma": 0.1}})
    assert ps2.free_names == ("r", "A_lens")
    lp = ps2.log_prior(np.array([[0.0, 1.0], [0.0, 1.2], [1.5, 1.0]]))
    assert lp[0] == 0 and lp[1] == pytest.approx(-2.0) and lp[2] == -np.inf
    assert ParameterSet(ps2.to_dict()).to_dict() == ps2.to_dict()
    x0 = ps.initial(64, np.random.default_rng(0))
    assert x0.shape == (64, 3) and np.all(x0[:, 1] >= 0)


@pytest.mark.parametrize("cfg, match", [
    ({"r": {"free": True, "value": 0.0, "prior": "uniform", "min": -1, "max": 1}},
     "both fixed"),
    ({"r": {"free": False, "prior": "uniform", "min": -1, "max": 1}}, "fixed"),
    ({"tau": 0.05, **CFG}, "unknown parameter"),
    ({"r": {"free": True, "prior": "uniform", "min": -1}}, "min.*max"),
    ({"r": {"free": True, "prior": "gaussian", "mean": 0}}, "mean.*sigma"),
    ({"r": {"free": True, "prior": "uniform", "min": 1, "max": -1}}, "below max"),
    ({"r": {"free": True}}, "prior"),
    ({"r": {"free": True, "prior": "uniform", "min": -1, "max": 1, "init": 3}}, "outside"),
    ({"r": {"free": True, "prior": "uniform", "min": -1, "max": 1, "bogus": 1}},
     "unknown key"),
    ({"r": {"free": False}}, "value"),
    ({"r": 0.0}, "no free parameter"),
])
def test_parameter_config_errors(cfg, match):
    with pytest.raises(ValueError, match=match):
        ParameterSet(cfg)


# --- covariance -------------------------------------------------------------------------
def test_covariance_parts(model):
    rng = np.random.default_rng(3)
    noise = rng.standard_normal((500, model.nspec, model.nbins))
    full = noise_covariance(noise)
    np.testing.assert_allclose(full, np.cov(noise.reshape(500, -1), rowvar=False))
    ell_only = noise_covariance(noise, mode="ell")
    b = np.arange(model.size) % model.nbins
    assert np.all(ell_only[b[:, None] != b[None, :]] == 0)
    np.testing.assert_allclose(ell_only[b[:, None] == b[None, :]],
                               full[b[:, None] == b[None, :]])
    assert np.count_nonzero(noise_covariance(noise, mode="diag")) == model.size
    # sample variance: autos 2 D²/((2ℓ+1) fsky Δℓ); (00)x(11) block 2 D01²/…; ℓ-diagonal
    D = model(THETA0)
    sv = sample_variance_covariance(D, ELL, 30, PAPER_FSKY).reshape(6, 10, 6, 10)
    norm = (2 * ELL + 1) * PAPER_FSKY * 30
    np.testing.assert_allclose(np.diagonal(sv[0, :, 0, :]), 2 * D[0] ** 2 / norm)
    np.testing.assert_allclose(np.diagonal(sv[0, :, 3, :]), 2 * D[1] ** 2 / norm)
    # (01)x(02): D00 D12 + D02 D10
    np.testing.assert_allclose(np.diagonal(sv[1, :, 2, :]), (D[0] * D[4] + D[2] * D[1]) / norm)
    assert np.count_nonzero(sv[0, 0, 0, 1:]) == 0
    # symmetric (nmaps, nmaps, nbins) storage and noise-debiased data vector
    sym = np.zeros((4, 3, 3, 10))
    i, j = np.triu_indices(3)
    sym[:, i, j] = sym[:, j, i] = D + 1.0
    np.testing.assert_allclose(upper_triangle(sym)[0], D + 1.0)
    dv = data_vector(upper_triangle(sym), np.ones((7, 6, 10)))
    np.testing.assert_allclose(dv, D.ravel())


def test_bad_inputs(model, cov):
    d = model.flat(THETA0)
    with pytest.raises(ValueError, match="data vector has 50"):
        GaussianLikelihood(d[:50], cov, model, CFG)
    with pytest.raises(ValueError, match="model gives"):
        GaussianLikelihood(d[:50], cov[:50, :50], model, CFG)
    with pytest.raises(ValueError, match="mismatched binning"):
        GaussianLikelihood(d.reshape(6, 10)[:, :8], cov, model, CFG)
    with pytest.raises(ValueError, match="covariance is 60"):
        fisher(SkyModel(NUS, ELL[:8]), CFG, cov)
    with pytest.raises(ValueError, match="noise spectra length"):
        data_vector(np.zeros((3, 6, 10)), np.zeros((3, 6, 8)))
    with pytest.raises(ValueError, match="not positive definite"):
        GaussianLikelihood(d, cov - 2 * np.eye(60) * np.diag(cov).max(), model, CFG)
    few = np.random.default_rng(0).standard_normal((30, 6, 10))
    with pytest.raises(ValueError, match="only 30 realisations for a 60-element"):
        covariance(few)
    covariance(few, mode="ell")        # ℓ-diagonal: 6×6 blocks from 30 realisations, fine
    with pytest.raises(ValueError, match="not symmetric"):
        cholesky(cov + np.triu(np.ones_like(cov), 1) * cov.max())
    with pytest.raises(ValueError, match="fsky"):
        covariance(few, model(THETA0), ell_eff=ELL)


# --- likelihood, Fisher, MCMC -----------------------------------------------------------
def test_log_prob_vectorised(model, cov):
    like = GaussianLikelihood(model(THETA0), cov, model, CFG)
    theta = np.array([[0.05, 10.0, -0.42], [0.06, 10.0, -0.42], [2.0, 10.0, -0.42]])
    lp = like(theta)
    assert lp.shape == (3,) and lp[0] == 0.0 and lp[1] < 0 and lp[2] == -np.inf
    r = like.data - model.flat(like.params.full(theta[1]))
    assert lp[1] == pytest.approx(-0.5 * r @ np.linalg.solve(cov, r), rel=1e-10)
    assert like(theta[1]) == pytest.approx(lp[1])


def test_fisher_linear_model_exact(model, cov):
    # r and A_d enter linearly: F = Jᵀ C⁻¹ J exactly
    cfg = {k: v for k, v in CFG.items() if k != "alpha_d"}
    F = fisher(model, cfg, cov)
    J = np.stack([model.flat({"r": 1.0, "A_lens": 0.0, "alpha_d": -0.42}),
                  model.flat({"r": 0.0, "A_lens": 0.0, "A_d": 1.0, "alpha_d": -0.42})])
    np.testing.assert_allclose(F.matrix, J @ np.linalg.solve(cov, J.T), rtol=1e-6)
    # a Gaussian prior adds 1/σ² to the diagonal
    Fg = fisher(model, {**cfg, "A_d": {"prior": "gaussian", "mean": 10, "sigma": 1.0}}, cov)
    assert Fg.matrix[1, 1] == pytest.approx(F.matrix[1, 1] + 1.0)


def test_sample_smoke(model, cov):
    res = sample(model(THETA0), cov, model, CFG, nwalkers=16, nsteps=300, seed=3)
    assert res.chain.shape == (225, 16, 3) and res.flat_chain.shape == (3600, 3)
    assert 0.2 < res.acceptance_fraction.mean() < 0.9
    assert res.autocorr_time.shape == (3,)
    assert set(res.summary["r"]) >= {"mean", "std", "upper95"}
    again = sample(model(THETA0), cov, model, CFG, nwalkers=16, nsteps=300, seed=3)
    np.testing.assert_array_equal(again.chain, res.chain)


@pytest.mark.slow
def test_mcmc_unbiased_and_matches_fisher(model, cov):
    """N = 20 data sets drawn from N(model(θ0), C): the mean over data sets of the
    posterior mean of r is within 2σ/√N of r0, σ(r) of the chains within 20 % of Fisher."""
    nreal = 20
    F = fisher(model, CFG, cov)
    sigma_f = F.sigma[0]
    L = np.linalg.cholesky(cov)
    rng = np.random.default_rng(2024)
    m0 = model.flat(THETA0)
    means, stds = [], []
    for k in range(nreal):
        data = m0 + L @ rng.standard_normal(model.size)
        res = sample(data, cov, model, CFG, nwalkers=32, nsteps=1200, discard=300,
                     seed=100 + k)
        means.append(res.summary["r"]["mean"])
        stds.append(res.summary["r"]["std"])
    means, stds = np.array(means), np.array(stds)
    bias = means.mean() - THETA0["r"]
    print(f"\nsigma_Fisher(r) = {sigma_f:.5f}; bias = {bias:+.5f} = "
          f"{bias / (sigma_f / np.sqrt(nreal)):+.2f} sigma/sqrt(N); "
          f"<sigma_MCMC>/sigma_F = {stds.mean() / sigma_f:.3f} "
          f"(min {stds.min() / sigma_f:.3f}, max {stds.max() / sigma_f:.3f}); "
          f"scatter of means / sigma_F = {means.std(ddof=1) / sigma_f:.3f}")
    assert abs(bias) < 2 * sigma_f / np.sqrt(nreal)
    assert abs(stds.mean() / sigma_f - 1) < 0.2
    assert np.all(np.abs(stds / sigma_f - 1) < 0.2)


# --- bad input (analysis acceptance): each a clear ValueError before any long computation
_U = {"prior": "uniform", "min": -1, "max": 1}


@pytest.mark.parametrize("entry, match", [
    ({"free": True, "value": 0.0, **_U}, r"r: both fixed \('value'\) and free"),
    ({"free": True, "value": 0.0}, r"r: both fixed \('value'\) and free"),
    ({"value": 0.0, **_U}, r"r: both fixed \('value'\) and free \(prior keys"),
    ({"value": 0.0, "init": 0.1}, r"r: both fixed \('value'\) and free"),
    ({"free": False, "value": 0.0, **_U}, r"r: fixed \('free': false\) but given prior keys"),
    (Parameter("r", True, value=0.0, prior="uniform", min=-1, max=1), "r: both fixed"),
    (Parameter("r", False), "r: fixed parameter without a 'value'"),
    (Parameter("A_d", False, value=1.0), "r: given the Parameter of 'A_d'"),
    (Parameter("r", True), "r: free parameter needs 'prior'"),
], ids=["free+value+prior", "free+value", "value+prior", "value+init", "fixed+prior",
        "Parameter-both", "Parameter-novalue", "Parameter-name", "Parameter-noprior"])
def test_parameter_both_fixed_and_free(entry, match):
    with pytest.raises(ValueError, match=match):
        ParameterSet({**CFG, "r": entry})


def test_parameter_objects_are_revalidated_and_kept():
    p = Parameter("r", True, prior="uniform", min=-1.0, max=1.0)   # init, width defaulted
    ps = ParameterSet({**CFG, "r": p})
    assert ps.params["r"].init == 0.0 and ps.params["r"].init_width == pytest.approx(0.02)
    assert ParameterSet(ps).to_dict() == ps.to_dict()


def _noise(nreal, shape, seed=0):
    return np.random.default_rng(seed).standard_normal((nreal,) + shape)


# each case: (callable of (model, cov), message)
MISMATCHED_BINNING = {
    "data_vector nbins": (lambda m, c: data_vector(np.zeros((3, 6, 10)), np.zeros((3, 6, 8))),
                          "noise spectra length 48 != signal spectra length 60"),
    "data_vector same size": (lambda m, c: data_vector(np.zeros((3, 6, 10)),
                                                       np.zeros((3, 3, 20))),
                              r"noise spectra \(nspec, nbins\) = \(3, 20\) != signal "
                              r"spectra \(6, 10\)"),
    "likelihood data 2-d": (lambda m, c: GaussianLikelihood(np.zeros((6, 8)), c, m, CFG),
                            r"data: shape \(6, 8\) but the model gives \(6, 10\)"),
    "likelihood data 1-d": (lambda m, c: GaussianLikelihood(np.zeros(48), c, m, CFG),
                            "data vector has 48 elements but the covariance is 60×60"),
    "likelihood model": (lambda m, c: GaussianLikelihood(np.zeros(60), c,
                                                         SkyModel(NUS, ELL[:8]), CFG),
                         "model gives 6 spectra × 8 bins = 48 elements but the "
                         "covariance is 60×60"),
    "likelihood maps": (lambda m, c: GaussianLikelihood(np.zeros(60), c,
                                                        SkyModel(NUS[:2], ELL), CFG),
                        "model gives 3 spectra × 10 bins"),
    "fisher model": (lambda m, c: fisher(SkyModel(NUS, ELL[:8]), CFG, c),
                     "mismatched binning"),
    "sample model": (lambda m, c: sample(np.zeros(60), c, SkyModel(NUS, ELL[:8]), CFG),
                     "mismatched binning"),
    "covariance ell_eff": (lambda m, c: covariance(_noise(100, (6, 10)), np.ones((6, 8)),
                                                   ell_eff=ELL[:8], fsky=0.03),
                           "ell_eff has 8 bins but the noise spectra 10"),
    "covariance signal spectra": (lambda m, c: covariance(_noise(100, (6, 10)),
                                                          np.ones((3, 10)), ell_eff=ELL,
                                                          fsky=0.03),
                                  r"signal spectra \(nspec, nbins\) = \(3, 10\) != noise "
                                  r"spectra \(6, 10\)"),
    "covariance flat noise": (lambda m, c: covariance(_noise(100, (60,)), np.ones((6, 8)),
                                                      ell_eff=ELL[:8], fsky=0.03),
                              "signal spectra give a 48-vector, noise spectra a 60-vector"),
    "sample variance flat signal": (lambda m, c: sample_variance_covariance(
        np.ones(55), ELL, 30, 0.03), "signal: 55 values is not a multiple of nbins = 10"),
    "sample variance signal": (lambda m, c: sample_variance_covariance(
        np.ones((6, 8)), ELL, 30, 0.03), r"signal: need \(nspec, nbins = 10\)"),
    "sample variance delta_ell": (lambda m, c: sample_variance_covariance(
        np.ones((6, 10)), ELL, np.full(8, 30.0), 0.03), r"delta_ell: need a scalar or \(10,\)"),
}


@pytest.mark.parametrize("case", MISMATCHED_BINNING, ids=list(MISMATCHED_BINNING))
def test_mismatched_binning(case, model, cov, monkeypatch):
    call, match = MISMATCHED_BINNING[case]
    # nothing long starts: no MC covariance, no sampler
    monkeypatch.setattr(_cov, "noise_covariance",
                        lambda *a, **k: pytest.fail("noise covariance computed"))
    monkeypatch.setattr(_lik.emcee, "EnsembleSampler",
                        lambda *a, **k: pytest.fail("sampler started"))
    with pytest.raises(ValueError, match=match):
        call(model, cov)


def _singular_by_duplication(cov, k):
    """cov with element k replaced by element 0 + ½ element k−1: exactly singular."""
    T = np.eye(len(cov))
    T[k] = 0.0
    T[k, 0], T[k, k - 1] = 1.0, T[k, k - 1] + 0.5
    return T @ cov @ T.T


NOT_POSITIVE_DEFINITE = {
    "likelihood indefinite": (lambda m, c: GaussianLikelihood(
        m.flat(THETA0), c - 2 * np.eye(60) * np.diag(c).max(), m, CFG),
        r"covariance \(60×60\) is not positive definite: Cholesky failed"),
    "likelihood negative variance": (lambda m, c: GaussianLikelihood(
        m.flat(THETA0), np.diag(np.r_[-1.0, np.ones(59)]), m, CFG), "not positive definite"),
    "fisher indefinite": (lambda m, c: fisher(m, CFG, -c), "not positive definite"),
    "sample indefinite": (lambda m, c: sample(m.flat(THETA0), -c, m, CFG),
                          "not positive definite"),
    "covariance too few realisations": (lambda m, c: covariance(_noise(30, (6, 10))),
                                        "only 30 realisations for a 60-element vector"),
    "covariance zero-variance bin": (lambda m, c: covariance(
        _noise(500, (6, 10)) * np.r_[0.0, np.ones(9)]), "not positive definite"),
    "covariance duplicated spectrum": (lambda m, c: covariance(
        np.repeat(_noise(500, (3, 10)), 2, axis=1)),
        "not positive definite"),
    "cholesky not square": (lambda m, c: cholesky(c[:, :50]), "need a square matrix"),
    "cholesky non-finite": (lambda m, c: cholesky(np.where(np.eye(60) > 0, np.nan, c)),
                            "non-finite"),
    "cholesky not symmetric": (lambda m, c: cholesky(c + np.triu(np.ones_like(c), 1) * c.max()),
                               "not symmetric"),
    "likelihood not square": (lambda m, c: GaussianLikelihood(m.flat(THETA0), c[:, :50], m, CFG),
                              "need a square matrix"),
}


@pytest.mark.parametrize("case", NOT_POSITIVE_DEFINITE, ids=list(NOT_POSITIVE_DEFINITE))
def test_not_positive_definite_covariance(case, model, cov, monkeypatch):
    call, match = NOT_POSITIVE_DEFINITE[case]
    monkeypatch.setattr(_lik.emcee, "EnsembleSampler",
                        lambda *a, **k: pytest.fail("sampler started"))
    with pytest.raises(ValueError, match=match):
        call(model, cov)


def test_singular_covariance_passing_cholesky_is_rejected(model, cov):
    """An exactly singular covariance (one element a combination of others, e.g. a
    duplicated map) passes LAPACK's Cholesky about half the time, with a pivot ~1e-16:
    the relative-pivot check catches it; a valid covariance is untouched."""
    cholesky(cov)
    messages = []
    for k in range(1, 30):
        with pytest.raises(ValueError, match="not positive definite") as err:
            GaussianLikelihood(model.flat(THETA0), _singular_by_duplication(cov, k), model,
                               CFG)
        messages.append(str(err.value))
    assert any("numerically singular" in msg for msg in messages)
    assert any("Cholesky failed" in msg for msg in messages)
    with pytest.raises(ValueError, match="numerically singular|Cholesky failed"):
        fisher(model, CFG, _singular_by_duplication(cov, 4))
