"""Noise correlations: angular C(θ) by pair counting, its first zero, the Stokes × sub-band
correlation matrix (qubic_cl.analysis.correlations)."""
import healpy as hp
import numpy as np
import pytest
from scipy.optimize import brentq
from scipy.special import eval_legendre

from qubic_cl.analysis.correlations import (
    angular_correlation,
    band_correlation_matrix,
    band_labels,
    first_zero_crossing,
)

NSIDE = 64
NPIX = hp.nside2npix(NSIDE)


@pytest.fixture(scope="module")
def disc():
    """20° radius disc around the QUBIC patch centre (l, b) = (0, -57)."""
    mask = np.zeros(NPIX, bool)
    mask[hp.query_disc(NSIDE, hp.ang2vec(0.0, -57.0, lonlat=True), np.radians(20))] = True
    return mask


def test_matches_brute_force_pair_counting():
    nside = 8
    npix = hp.nside2npix(nside)
    mask = np.zeros(npix, bool)
    mask[hp.query_disc(nside, hp.ang2vec(10, -50, lonlat=True), np.radians(40))] = True
    m = np.random.default_rng(3).standard_normal(npix)
    m[np.flatnonzero(mask)[7]] = hp.UNSEEN  # left out
    theta, C, _ = angular_correlation(m, mask, nbins=8, theta_max_deg=32, normalize=False)
    ip = np.flatnonzero(mask)
    ip = ip[m[ip] != hp.UNSEEN]
    v = np.array(hp.pix2vec(nside, ip)).T
    ang = np.degrees(np.arccos(np.clip(v @ v.T, -1, 1)))
    prod = np.outer(m[ip], m[ip])
    ref = [np.mean(m[ip] ** 2)]
    for k in range(8):
        sel = (ang > 4 * k) & (ang <= 4 * (k + 1)) & ~np.eye(ip.size, dtype=bool)
        ref.append(prod[sel].mean() if sel.any() else np.nan)
    np.testing.assert_allclose(C, ref, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(theta, np.r_[0, 2:32:4])


def test_white_noise_is_a_delta(disc):
    rng = np.random.default_rng(10)
    maps = rng.standard_normal((3, NPIX)) * np.array([[1.0], [3.0], [0.2]])
    theta, C, err = angular_correlation(maps, disc)
    assert theta.shape == (31,) and C.shape == err.shape == (3, 31)
    np.testing.assert_array_equal(C[:, 0], 1.0)
    ok = np.isfinite(C[:, 1:])
    assert ok[:, 5:].all()  # only bins below the pixel size (0.92°) may be empty
    pull = C[:, 1:][ok] / err[:, 1:][ok]
    assert np.all(np.abs(pull) < 4), np.abs(pull).max()
    assert 0.3 < np.std(pull) < 2.0  # jackknife errors of the right size


def test_white_noise_realisations_and_subsampling(disc):
    rng = np.random.default_rng(11)
    maps = rng.standard_normal((6, 2, NPIX))
    _, C, err = angular_correlation(maps, disc, nbins=10, theta_max_deg=10,
                                    realization_axis=0, max_pixels=400, seed=2)
    assert C.shape == (2, 11)
    ok = np.isfinite(C[:, 1:])
    assert np.all(np.abs(C[:, 1:][ok]) < 4 * err[:, 1:][ok])
    _, C2, _ = angular_correlation(maps, disc, nbins=10, theta_max_deg=10,
                                   realization_axis=0, max_pixels=400, seed=2)
    np.testing.assert_array_equal(C, C2)  # seeded subsampling


def test_smoothed_noise_has_gaussian_correlation(disc):
    """White noise smoothed by a Gaussian beam of FWHM F has C(θ) ∝ exp(-θ²/(4σ²)),
    σ = F/sqrt(8 ln 2): half value at θ = F/√2."""
    fwhm = 5.0
    rng = np.random.default_rng(12)
    maps = np.array([hp.smoothing(rng.standard_normal(NPIX), fwhm=np.radians(fwhm),
                                  iter=0) for _ in range(4)])
    theta, C, _ = angular_correlation(maps, disc, nbins=10, theta_max_deg=10,
                                      realization_axis=0)
    assert np.isfinite(C).all()
    t, c = theta, C
    assert np.all(np.diff(c[t < 7]) < 0)  # decreasing
    k = np.flatnonzero(c < 0.5)[0]
    half = t[k - 1] + (t[k] - t[k - 1]) * (c[k - 1] - 0.5) / (c[k - 1] - c[k])
    assert half == pytest.approx(fwhm / np.sqrt(2), rel=0.2)
    sigma = np.radians(fwhm) / np.sqrt(8 * np.log(2))
    expected = np.exp(-np.radians(t) ** 2 / (4 * sigma ** 2))
    assert np.max(np.abs(c - expected)[t < 6]) < 0.1


def test_first_zero_of_a_single_multipole_field(disc):
    """A field with only multipole L has C(θ) ∝ P_L(cos θ): its first zero is the first
    root of P_L(cos θ)."""
    L = 20
    lmax = 3 * NSIDE - 1
    np.random.seed(13)  # hp.synfast draws from NumPy's global generator
    cl = np.zeros(lmax + 1)
    cl[L] = 1.0
    maps = np.array([hp.synfast(cl, NSIDE, lmax=lmax, pixwin=False) for _ in range(6)])
    theta, C, _ = angular_correlation(maps, disc, nbins=45, theta_max_deg=15,
                                      realization_axis=0)
    z = first_zero_crossing(theta, C)
    z_true = np.degrees(brentq(lambda t: eval_legendre(L, np.cos(t)), 1e-3,
                               2.4 / (L + 0.5) * 1.2))
    assert z == pytest.approx(z_true, rel=0.05)
    assert z_true == pytest.approx(np.degrees(2.405 / (L + 0.5)), rel=0.02)


def test_first_zero_crossing_interpolates():
    theta = np.array([0.0, 1.0, 2.0, 3.0, 4.0])
    assert first_zero_crossing(theta, [1.0, 0.5, -0.5, -1.0, 0.2]) == pytest.approx(1.5)
    assert first_zero_crossing(theta, [1.0, np.nan, 0.25, -0.75, 1]) == pytest.approx(2.25)
    assert first_zero_crossing(theta, [1.0, 0.0, -1.0, 1.0, 1.0]) == 1.0
    assert np.isnan(first_zero_crossing(theta, [1.0, 0.9, 0.5, 0.2, 0.1]))
    out = first_zero_crossing(theta, np.array([[1, -1, 1, 1, 1], [1, 1, 1, 1, 1.0]]))
    assert out.shape == (2,) and out[0] == 0.5 and np.isnan(out[1])
    with pytest.raises(ValueError, match="theta"):
        first_zero_crossing(theta, [1.0, 2.0])


def test_band_correlation_of_independent_noise_is_identity(disc):
    rng = np.random.default_rng(14)
    nreal, nrec = 20, 2
    sigma = 1.0 + np.arange(NPIX) / NPIX  # non-stationary noise level
    maps = rng.standard_normal((nreal, nrec, 3, NPIX)) * sigma
    R, labels, err = band_correlation_matrix(maps, disc, nus=[137e9, 148.0])
    assert R.shape == err.shape == (6, 6)
    assert labels == ["I 137.0 GHz", "I 148.0 GHz", "Q 137.0 GHz", "Q 148.0 GHz",
                      "U 137.0 GHz", "U 148.0 GHz"]
    np.testing.assert_allclose(np.diag(R), 1.0)
    off = ~np.eye(6, dtype=bool)
    assert np.all(np.abs(R[off]) < 4 * err[off])
    assert np.all(err[off] < 0.02)


@pytest.mark.parametrize("rho", [0.6, -0.3])
def test_band_correlation_reproduces_known_rho(disc, rho):
    """map(I, band 1) = ρ a + √(1−ρ²) b with map(I, band 0) = a."""
    rng = np.random.default_rng(15)
    nreal, nrec = 60, 2
    maps = rng.standard_normal((nreal, nrec, 3, NPIX))
    a, b = maps[:, 0, 0].copy(), maps[:, 1, 0].copy()
    maps[:, 1, 0] = rho * a + np.sqrt(1 - rho ** 2) * b
    maps *= 1.0 + 0.5 * np.sin(np.arange(NPIX) / 100.0)  # local noise level varies
    R, labels, err = band_correlation_matrix(maps, disc)
    assert labels[0] == "I band 0" and labels[1] == "I band 1"
    assert abs(R[0, 1] - rho) < 4 * err[0, 1] + 0.01
    np.testing.assert_allclose(R, R.T)
    # one realisation, normalised by the given local noise level
    sig = np.broadcast_to(1.0 + 0.5 * np.sin(np.arange(NPIX) / 100.0), (nrec, 3, NPIX))
    R1, _, err1 = band_correlation_matrix(maps[0], disc, noise_rms=sig)
    assert abs(R1[0, 1] - rho) < 4 * err1[0, 1]
    assert err1[0, 1] < 0.05


def test_bad_input_raises_naming_the_parameter(disc):
    maps = np.zeros((2, 3, NPIX))
    with pytest.raises(ValueError, match="mask"):
        angular_correlation(maps, np.zeros(NPIX, bool))
    with pytest.raises(ValueError, match="mask"):
        angular_correlation(maps, disc[:-1])
    with pytest.raises(ValueError, match="maps"):
        angular_correlation(np.zeros(1000), np.ones(1000, bool))
    with pytest.raises(ValueError, match="nbins"):
        angular_correlation(maps, disc, nbins=0)
    with pytest.raises(ValueError, match="theta_max_deg"):
        angular_correlation(maps, disc, theta_max_deg=-1)
    with pytest.raises(ValueError, match="realization_axis"):
        angular_correlation(maps, disc, realization_axis=2)
    with pytest.raises(ValueError, match="mask"):
        band_correlation_matrix(maps, np.zeros(NPIX, bool))
    with pytest.raises(ValueError, match="mask"):
        band_correlation_matrix(maps, disc[::2])
    with pytest.raises(ValueError, match="maps"):
        band_correlation_matrix(np.zeros((2, 4, NPIX)), disc)
    with pytest.raises(ValueError, match="nus"):
        band_correlation_matrix(maps, disc, nus=[150.0])
    with pytest.raises(ValueError, match="noise_rms"):
        band_correlation_matrix(maps, disc, noise_rms=np.ones(7))


def test_band_labels():
    assert band_labels(2) == ["I band 0", "I band 1", "Q band 0", "Q band 1", "U band 0",
                              "U band 1"]
    assert band_labels(1, [220e9]) == ["I 220.0 GHz", "Q 220.0 GHz", "U 220.0 GHz"]
    with pytest.raises(ValueError, match="nus"):
        band_labels(2, [150.0])
