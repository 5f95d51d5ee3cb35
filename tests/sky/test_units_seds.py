import numpy as np
import pytest
from scipy.constants import c, h, k

from qubic_cl.sky import (
    cmb_to_mjysr,
    cmb_to_rj,
    dust_sed,
    mjysr_to_cmb,
    mjysr_to_rj,
    rj_to_cmb,
    rj_to_mjysr,
    sync_sed,
)

T0 = 2.7255
NUS = np.array([30e9, 150e9, 220e9, 353e9, 857e9])


def planck(nu, T):
    """B_ν(T) [W m⁻² Hz⁻¹ sr⁻¹]."""
    return 2 * h * nu ** 3 / c ** 2 / np.expm1(h * nu / (k * T))


def dBdT(nu, dT=1e-4):
    """dB_ν/dT at T_CMB by central finite difference of Planck's law."""
    return (planck(nu, T0 + dT) - planck(nu, T0 - dT)) / (2 * dT)


def test_cmb_to_rj_is_dBdT_over_rayleigh_jeans():
    rj = 2 * k * NUS ** 2 / c ** 2
    np.testing.assert_allclose(cmb_to_rj(NUS), dBdT(NUS) / rj, rtol=1e-7)
    assert cmb_to_rj(150e9) == pytest.approx(0.57644, abs=1e-5)
    assert cmb_to_rj(1e8) == pytest.approx(1.0, abs=1e-4)        # Rayleigh-Jeans limit


def test_mjysr_conversions():
    np.testing.assert_allclose(cmb_to_mjysr(NUS), dBdT(NUS) / 1e-20, rtol=1e-7)
    assert rj_to_mjysr(100e9) == pytest.approx(307.24, rel=1e-4)
    assert cmb_to_mjysr(353e9) == pytest.approx(296.65, rel=1e-4)   # monochromatic


def test_inverses_and_shapes():
    nu = NUS.reshape(5, 1) * np.ones((1, 3))
    for f, g in ((cmb_to_rj, rj_to_cmb), (rj_to_mjysr, mjysr_to_rj), (cmb_to_mjysr, mjysr_to_cmb)):
        assert f(nu).shape == (5, 3)
        np.testing.assert_allclose(f(nu) * g(nu), 1.0, rtol=1e-14)


SED_NUS = np.array([23e9, 131.25e9, 150e9, 220e9, 247.5e9, 353e9, 545e9])


def mbb_kcmb(nu, beta, Td, nu0=353e9):
    """MBB from first principles: intensity ratio (ν/ν₀)^β B_ν(T_d)/B_ν₀(T_d) converted to
    K_CMB by dB/dT|_{T_CMB} at each frequency."""
    intensity = (nu / nu0) ** beta * planck(nu, Td) / planck(nu0, Td)
    return intensity * dBdT(nu0) / dBdT(nu)


def test_dust_sed_is_the_modified_black_body():
    np.testing.assert_allclose(dust_sed(SED_NUS), mbb_kcmb(SED_NUS, 1.54, 20.0), rtol=1e-7)
    np.testing.assert_allclose(dust_sed(SED_NUS, 1.6, 19.6), mbb_kcmb(SED_NUS, 1.6, 19.6),
                               rtol=1e-7)
    assert dust_sed(353e9) == 1.0
    # the ratio between two frequencies (the paper's printed formula, with the exponential
    # ratio inverted, would give 7.53)
    ratio = dust_sed(220e9) / dust_sed(150e9)
    assert ratio == pytest.approx(mbb_kcmb(220e9, 1.54, 20.0) / mbb_kcmb(150e9, 1.54, 20.0),
                                  rel=1e-7)
    assert ratio == pytest.approx(2.9216, abs=1e-4)


def test_dust_sed_with_maps_of_beta_and_temperature(rng):
    beta = 1.54 + 0.1 * rng.standard_normal(50)
    f = dust_sed(SED_NUS, beta)
    assert f.shape == (len(SED_NUS), 50)
    for j, nu in enumerate(SED_NUS):
        for p in (0, 17, 49):
            assert np.isclose(f[j, p], dust_sed(nu, beta[p]), rtol=1e-13)
    Td = 20 + rng.standard_normal(50)
    np.testing.assert_allclose(dust_sed(SED_NUS, beta, Td), mbb_kcmb(SED_NUS[:, None], beta, Td),
                               rtol=1e-7)


def test_sync_sed_is_a_power_law_in_rj_temperature(rng):
    # T_RJ ∝ ν^β_s, i.e. intensity ∝ ν^(β_s+2), expressed in K_CMB
    expected = (SED_NUS / 23e9) ** (-3.0 + 2) * dBdT(23e9) / dBdT(SED_NUS)
    np.testing.assert_allclose(sync_sed(SED_NUS), expected, rtol=1e-7)
    beta = -3 + 0.2 * rng.standard_normal(10)
    assert sync_sed(SED_NUS, beta).shape == (len(SED_NUS), 10)
    np.testing.assert_allclose(sync_sed(150e9, beta),
                               (150 / 23) ** (beta + 2) * dBdT(23e9) / dBdT(150e9), rtol=1e-7)
