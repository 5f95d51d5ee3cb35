"""Noise levels, PSD model and seeded realizations (spec 5.1, 5.2, 5.4)."""
import numpy as np
import pytest

from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.instrument.nep import DETECTOR_NEP, photon_nep
from qubic_cl.noise import (
    duration_factor,
    noise_psd,
    noise_rng,
    noise_sigma,
    noise_tod,
    psd_shape,
    white_sigma,
)


@pytest.fixture(scope="module")
def inst():
    return QubicInstrument(150)


def test_white_sigma_and_duration():
    assert np.isclose(white_sigma(DETECTOR_NEP, 1.0), 3.3234e-17, rtol=1e-4)
    f = duration_factor(4998, 1.0, 3)
    assert np.isclose(f, np.sqrt(4998 / (3 * 31557600)), rtol=1e-15)
    # spec 5.1 quotes 7.2667e-3 (the formula gives 7.26583e-3) and σ_det,eff = 2.415e-19 W
    assert np.isclose(f, 7.2667e-3, rtol=2e-4)
    assert np.isclose(white_sigma(DETECTOR_NEP, 1.0) * f, 2.415e-19, rtol=2e-4)
    assert duration_factor(4998, 1.0, None) == 1.0


def test_noise_sigma_quadrature(inst):
    s = noise_sigma(inst, 4998, 1.0, effective_duration=3)
    f = duration_factor(4998, 1.0, 3)
    ref = np.hypot(white_sigma(DETECTOR_NEP, 1.0), white_sigma(photon_nep(inst), 1.0)) * f
    assert np.allclose(s, ref, rtol=1e-14)
    assert np.allclose(noise_sigma(inst, 10, 0.5, photon=False), DETECTOR_NEP / 1.0)


def test_white_variance(inst):
    nsamp, period = 400, 0.1
    n = noise_tod(inst, nsamp, period, seed=3, effective_duration=1.0)
    s = noise_sigma(inst, nsamp, period, effective_duration=1.0)
    z2 = (n / s[:, None]) ** 2
    # mean of N = ndet·nsamp χ²₁/N values: 1 ± √(2/N)
    assert abs(z2.mean() - 1) < 5 * np.sqrt(2 / z2.size)
    # the variance follows σ_d (photon NEP varies by a factor 2.3 over the focal plane)
    order = np.argsort(s)
    for group in (order[:200], order[-200:]):
        assert abs(z2[group].mean() - 1) < 5 * np.sqrt(2 / z2[group].size)


def test_detector_photon_independent(inst):
    nsamp, period, seed = 300, 1.0, 11
    det = noise_tod(inst, nsamp, period, seed, photon=False)
    pho = noise_tod(inst, nsamp, period, seed, detector_nep=0.0)
    both = noise_tod(inst, nsamp, period, seed)
    assert np.allclose(both, det + pho, rtol=1e-13, atol=0)
    zd = det / white_sigma(DETECTOR_NEP, period)
    zp = pho / white_sigma(photon_nep(inst), period)[:, None]
    # independent draws: correlation ~ N(0, 1/N); reseeding both with the same seed, as the
    # paper-era reference code did, would give 1
    assert abs(np.mean(zd * zp)) < 5 / np.sqrt(zd.size)
    # total variance is the quadrature sum, not (σ_det + σ_pho)²
    s = noise_sigma(inst, nsamp, period)
    assert abs(np.mean((both / s[:, None]) ** 2) - 1) < 5 * np.sqrt(2 / both.size)


@pytest.mark.parametrize("fknee", [0.0, 0.05])
def test_decomposition_invariance(inst, fknee):
    kw = dict(nsamp=200, period=1.0, seed=5, fknee=fknee)
    full = noise_tod(inst, **kw)
    parts = [noise_tod(inst.subset(slice(0, 500)), **kw),
             noise_tod(inst.subset(slice(500, 992)), **kw)]
    assert np.array_equal(np.concatenate(parts), full)
    rev = noise_tod(inst.subset(np.arange(992)[::-1]), **kw)
    assert np.array_equal(rev, full[::-1])


def test_seeds(inst):
    sub = inst.subset(slice(0, 8))
    a = noise_tod(sub, 100, 1.0, seed=1)
    assert np.array_equal(a, noise_tod(sub, 100, 1.0, seed=1))
    assert not np.any(a == noise_tod(sub, 100, 1.0, seed=2))
    # bands have different streams
    assert not np.any(a == noise_tod(QubicInstrument(220, detectors=slice(0, 8)), 100, 1.0, 1))
    # the stream is the documented one
    z = noise_rng(1, 150, 3, 0).standard_normal(100) * white_sigma(DETECTOR_NEP, 1.0)
    assert np.allclose(noise_tod(sub, 100, 1.0, 1, photon=False)[3], z, rtol=1e-15)
    assert noise_tod(sub, 100, 1.0, 1, dtype=np.float32).dtype == np.float32


def _expected_hann_periodogram(r, period, w):
    """E|Σ_t w_t x_t e^{-iωt}|² τ/Σw² at the rfft frequencies, for a stationary process of
    autocovariance r(j) (exact: Σ_j r(j) a(j) e^{-iωj}, a the window's autocorrelation)."""
    n = w.size
    a = np.correlate(w, w, mode="full")[n - 1:]
    g = r[:n] * a
    m = np.arange(n // 2 + 1)
    c = np.cos(2 * np.pi * np.outer(m, np.arange(n)) / n)
    return period * (g[0] + 2 * c[:, 1:] @ g[1:]) / np.sum(w ** 2)


def test_one_over_f_psd(inst):
    """Averaged Hann-windowed periodograms of 992 detectors against their exact expectation
    from the model, in 12 log-spaced frequency bins; and that expectation against the
    model PSD where leakage is small."""
    nsamp, period, fknee, fslope = 1024, 0.5, 0.05, 1.5
    n = noise_tod(inst, nsamp, period, seed=9, fknee=fknee, fslope=fslope)
    s = noise_sigma(inst, nsamp, period)
    w = np.hanning(nsamp)
    I = np.abs(np.fft.rfft(n * w / s[:, None], axis=1)) ** 2 * period / np.sum(w ** 2)
    nfft = 2048                      # generation grid: smallest power of 2 >= 2 nsamp
    r = np.fft.irfft(psd_shape(nfft, period, fknee, fslope), n=nfft)   # unit-σ covariance
    expected = _expected_hann_periodogram(r, period, w)
    f = np.fft.rfftfreq(nsamp, period)
    edges = np.unique(np.geomspace(2, nsamp // 2, 13).astype(int))
    for k0, k1 in zip(edges[:-1], edges[1:]):
        ratio = I[:, k0:k1].mean(axis=1) / expected[k0:k1].mean()   # one value per detector
        err = ratio.std() / np.sqrt(ratio.size)
        assert abs(ratio.mean() - 1) < 5 * err, (f[k0], ratio.mean(), err)
    model = noise_psd(f[8:-8], 1.0, period, fknee, fslope)
    assert np.allclose(expected[8:-8], model, rtol=0.02)
    # high frequencies are white: σ² τ
    assert np.isclose(noise_psd(f[-1], 1.0, period, fknee, fslope), period, rtol=0.2)


def test_variance_with_one_over_f(inst):
    """The variance per sample is σ² mean_k S(f_k) on the generation grid."""
    nsamp, period, fknee = 512, 1.0, 0.02
    n = noise_tod(inst, nsamp, period, seed=4, fknee=fknee, photon=False)
    shape = psd_shape(1024, period, fknee, 1.0)
    full = np.r_[shape, shape[-2:0:-1]]
    v = np.mean((n / white_sigma(DETECTOR_NEP, period)) ** 2)
    assert np.isclose(v, full.mean(), rtol=0.05)


@pytest.mark.parametrize("kw, name", [
    (dict(detector_nep=-1e-17), "detector_nep"), (dict(fknee=-0.1), "fknee"),
    (dict(nsamp=0), "nsamp"), (dict(period=0.0), "period"), (dict(fslope=0), "fslope"),
    (dict(seed=-1), "seed"), (dict(effective_duration=-3), "effective_duration"),
    (dict(nsamp=2.5), "nsamp"), (dict(dtype=np.int32), "dtype")])
def test_bad_input(inst, kw, name):
    args = dict(nsamp=10, period=1.0, seed=0) | kw
    with pytest.raises(ValueError, match=name):
        noise_tod(inst, **args)
    if name in ("detector_nep", "nsamp", "period", "effective_duration"):
        s_args = {k: v for k, v in args.items() if k not in ("seed", "dtype")}
        with pytest.raises(ValueError, match=name):
            noise_sigma(inst, **s_args)
    with pytest.raises(ValueError, match="nep"):
        white_sigma(-1.0, 1.0)
