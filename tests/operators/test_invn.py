"""N⁻¹ on the OpenCL device against a dense NumPy band-Toeplitz matrix (spec 5.2)."""
import numpy as np
import pytest
from scipy.linalg import toeplitz

from qubic_cl.device import get_device
from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.noise import noise_psd, noise_sigma, noise_tod, psd_shape
from qubic_cl.operators.invn import InvN, invntt_coefficients

TOL = {np.dtype(np.float32): 1e-5, np.dtype(np.float64): 1e-12}


def dense_invn(coef, nsamp):
    """(nsamp, nsamp) symmetric band-Toeplitz matrix of first row coef (0 beyond)."""
    row = np.zeros(nsamp)
    m = min(coef.size, nsamp)
    row[:m] = coef[:m]
    return toeplitz(row)


def reference_apply(coefs, x):
    return np.stack([dense_invn(c, x.shape[1]) @ xi for c, xi in zip(coefs, x)])


@pytest.fixture(scope="module")
def inst():
    return QubicInstrument(150)


def test_coefficients_match_reference_formula():
    """c = Re(FFT((1/f_s)/p))[:ncorr+1]/nfft with the two-sided PSD p of noise_psd on the
    power-of-2 grid >= nsamp and p[0] = p[1] (the reference's _psd2invntt)."""
    sigma = np.array([1e-17, 3e-17])
    nsamp, period, fknee, fslope, ncorr = 1000, 0.2, 0.3, 1.2, 10
    nfft = 1024
    f = np.fft.fftfreq(nfft, period)
    f[0] = f[1]
    p = noise_psd(f, sigma, period, fknee, fslope)
    ref = np.fft.fft(period / p, axis=1).real[:, :ncorr + 1] / nfft
    c = invntt_coefficients(sigma, nsamp, period, fknee, fslope, ncorr)
    assert np.allclose(c, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
    assert np.array_equal(invntt_coefficients(sigma, nsamp, period), 1 / sigma[:, None] ** 2)
    # a band wider than the TOD is cut at nsamp − 1
    assert invntt_coefficients(sigma, 5, period, fknee, fslope, ncorr).shape == (2, 5)


@pytest.mark.parametrize("nsamp, ncorr", [(300, 10), (37, 40), (5, 10), (16, 3)])
def test_device_vs_dense(dtype, rng, nsamp, ncorr):
    ndet = 7
    sigma = rng.uniform(0.5, 2.0, ndet)
    op = InvN(sigma, nsamp, 1.0, fknee=0.2, fslope=1.0, ncorr=ncorr, dtype=dtype)
    x = rng.standard_normal((ndet, nsamp))
    y = op(x)
    ref = reference_apply(op.coefficients, x.astype(dtype).astype(float))
    assert y.dtype == dtype and y.shape == (ndet, nsamp)
    assert np.abs(y - ref).max() <= TOL[dtype] * np.abs(ref).max()


def test_device_padding(dtype, rng):
    """Padding samples are ignored on input and zero on output; an acquisition-style
    nsamp_pad (multiple of 64 in float64) works too."""
    ndet, nsamp = 4, 100
    pad = 112 if dtype == np.float32 else 104
    op = InvN(np.ones(ndet), nsamp, 1.0, fknee=0.5, ncorr=6, nsamp_pad=pad, dtype=dtype)
    x = rng.standard_normal((ndet, pad))
    ref = reference_apply(op.coefficients, x[:, :nsamp].astype(dtype).astype(float))
    y = op.apply_device(get_device().to_device(x, dtype)).get()
    assert np.all(y[:, nsamp:] == 0)
    assert np.abs(y[:, :nsamp] - ref).max() <= TOL[dtype] * np.abs(ref).max()
    assert InvN(np.ones(2), 129, 1.0).nsamp_pad == 256


def test_symmetric(dtype, rng):
    ndet, nsamp = 5, 250
    op = InvN(rng.uniform(1, 2, ndet), nsamp, 1.0, fknee=0.1, ncorr=10, dtype=dtype)
    assert op.T is op
    x, y = rng.standard_normal((2, ndet, nsamp))
    nx = op(x)
    lhs, rhs = np.vdot(nx, y), np.vdot(x, op.T(y))
    assert abs(lhs - rhs) <= TOL[dtype] * np.vdot(np.abs(nx), np.abs(y))


def test_white_is_diagonal(dtype, rng, inst):
    nsamp, period = 200, 0.5
    op = InvN.from_instrument(inst, nsamp, period, effective_duration=2.0, dtype=dtype)
    s = noise_sigma(inst, nsamp, period, effective_duration=2.0)
    assert op.ncorr == 0 and np.array_equal(op.coefficients[:, 0], 1 / s ** 2)
    x = rng.standard_normal((inst.ndet, nsamp)) * s[:, None]    # a TOD in W
    assert np.allclose(op(x), x / s[:, None] ** 2, rtol=TOL[dtype], atol=0)


def test_physical_units(dtype, rng):
    """1/σ² = 1e40 W⁻² is beyond float32's range, N⁻¹ n ~ 1e20 W⁻¹ is not."""
    ndet, nsamp = 3, 200
    sigma = 1e-20 * rng.uniform(0.5, 2.0, ndet)
    op = InvN(sigma, nsamp, 1.0, fknee=0.1, ncorr=10, dtype=dtype)
    x = rng.standard_normal((ndet, nsamp)) * sigma[:, None]
    y = op(x)
    ref = reference_apply(op.coefficients, x.astype(dtype).astype(float))
    assert np.all(np.isfinite(y))
    assert np.abs(y - ref).max() <= TOL[dtype] * np.abs(ref).max()


def test_whitening(inst):
    """N⁻¹ applied to 992 simulated 1/f TODs n. For the exact inverse E[N⁻¹n nᵀ] = I: the
    quadratic form nᵀN⁻¹n/nsamp has mean 1 and the cross-spectrum of n and N⁻¹n is 1 at
    every frequency. Both are checked against their exact expectations for the band
    approximation (from the Toeplitz covariance Σ of the simulation), within statistical
    error, and these expectations against 1: within 10 % for the quadratic form and 2 %
    in the bins above fknee with ncorr = 10; a wider band gets closer."""
    nsamp, period, fknee, fslope = 512, 1.0, 0.05, 1.0
    n = noise_tod(inst, nsamp, period, seed=21, fknee=fknee, fslope=fslope)
    sigma = noise_sigma(inst, nsamp, period)
    nfft = 1024                             # generation grid: power of 2 >= 2 nsamp
    cov = toeplitz(np.fft.irfft(psd_shape(nfft, period, fknee, fslope), n=nfft)[:nsamp])
    edges = np.unique(np.geomspace(1, nsamp // 2 + 1, 10).astype(int))
    f = np.fft.rfftfreq(nsamp, period)
    dev = {}
    for ncorr in (10, 50):
        op = InvN(sigma, nsamp, period, fknee, fslope, ncorr, dtype=np.float64)
        y = op(n)
        m = dense_invn(op.coefficients[0] * sigma[0] ** 2, nsamp) @ cov     # E[N⁻¹n nᵀ]
        q = np.sum(n * y, axis=1) / nsamp
        mean, var = np.trace(m) / nsamp, 2 * np.trace(m @ m) / nsamp ** 2
        assert abs(q.mean() - mean) < 5 * np.sqrt(var / q.size)
        dev[ncorr] = abs(mean - 1)
        cross = np.real(np.conj(np.fft.rfft(n, axis=1)) * np.fft.rfft(y, axis=1)) / nsamp
        fm = np.fft.fft(m, axis=0)
        expected = np.real(np.diag(np.fft.ifft(fm, axis=1)))[:nsamp // 2 + 1]
        for k0, k1 in zip(edges[:-1], edges[1:]):
            ratio = cross[:, k0:k1].mean(axis=1)                 # one value per detector
            err = ratio.std() / np.sqrt(ratio.size)
            assert abs(ratio.mean() - expected[k0:k1].mean()) < 5 * err
            if ncorr == 10 and f[k0] >= fknee:
                assert abs(expected[k0:k1].mean() - 1) < 0.02
    assert dev[10] < 0.1 and dev[50] < dev[10] / 3


def test_bad_input(rng):
    with pytest.raises(ValueError, match="sigma"):
        InvN(np.array([1.0, 0.0]), 10, 1.0)
    with pytest.raises(ValueError, match="fknee"):
        InvN(np.ones(2), 10, 1.0, fknee=-1)
    with pytest.raises(ValueError, match="ncorr"):
        InvN(np.ones(2), 10, 1.0, fknee=1, ncorr=-1)
    with pytest.raises(ValueError, match="nsamp_pad"):
        InvN(np.ones(2), 100, 1.0, nsamp_pad=99)
    if get_device().vector_width(np.float32) > 1:     # rows a multiple of the width
        with pytest.raises(ValueError, match="nsamp_pad"):
            InvN(np.ones(2), 100, 1.0, nsamp_pad=101)
    with pytest.raises(ValueError, match="nsamp"):
        InvN(np.ones(2), 0, 1.0)
    op = InvN(np.ones(2), 10, 1.0)
    with pytest.raises(ValueError, match="x"):
        op(np.ones((2, 11)))
    x = get_device().to_device(np.zeros((2, op.nsamp_pad)), np.float32)
    with pytest.raises(ValueError, match="out"):
        op.apply_device(x, out=x)
    with pytest.raises(ValueError, match="tod_dev"):
        op.apply_device(get_device().to_device(np.zeros((2, 64)), np.float32))
