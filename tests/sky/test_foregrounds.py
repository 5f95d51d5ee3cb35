import healpy as hp
import numpy as np
import pytest

from qubic_cl.sky import (
    beta_map,
    dust_maps,
    dust_sed,
    dust_template,
    power_law_cls,
    read_template,
    sync_maps,
    sync_sed,
    sync_template,
)

NSIDE = 64
NPIX = 12 * NSIDE ** 2


def test_power_law_cls():
    cls = power_law_cls(4.4, -0.6, 300, ee_bb=2.0, tt_ee=60.0, r_te=0.36)
    ell = np.arange(301)
    d = cls * ell * (ell + 1) / (2 * np.pi)
    assert cls.shape == (4, 301) and np.all(cls[:, :2] == 0)
    assert d[2, 80] == pytest.approx(4.4, rel=1e-14)
    np.testing.assert_allclose(d[2, 2:], 4.4 * (ell[2:] / 80) ** -0.6, rtol=1e-13)
    np.testing.assert_allclose(d[1] / 2, d[2], rtol=1e-13)
    np.testing.assert_allclose(d[0] / 60, d[1], rtol=1e-13)
    np.testing.assert_allclose(d[3], 0.36 * np.sqrt(d[0] * d[1]), rtol=1e-13)
    with pytest.raises(ValueError):
        power_law_cls(1.0, -0.6, 100, r_te=1.5)


def test_dust_template_spectra_and_seed(check_spectra):
    d = dust_template(NSIDE, seed=3)
    cls = power_law_cls(4.4, -0.6, 3 * NSIDE - 1, 2.0, 60.0, 0.36)
    check_spectra(d, cls)
    np.testing.assert_array_equal(dust_template(NSIDE, seed=3), d)
    assert not np.allclose(dust_template(NSIDE, seed=4), d)


def test_sync_template_spectra(check_spectra):
    s = sync_template(NSIDE, seed=5, A_s=2.0, alpha_s=-0.4)
    check_spectra(s, power_law_cls(2.0, -0.4, 3 * NSIDE - 1, 2.0, 10.0, 0.0))


def test_beta_map(check_spectra):
    b = beta_map(NSIDE, seed=9, mean=1.6, std=0.1)
    assert b.shape == (NPIX,)
    assert b.mean() == pytest.approx(1.6, abs=1e-4)         # no monopole in the field
    assert 0.05 < b.std() < 0.2
    ell = np.arange(3 * NSIDE)
    cl = np.where(ell >= 2, np.maximum(ell, 1) ** -2.5, 0.0)
    cl *= 0.1 ** 2 / np.sum((2 * ell + 1) * cl / (4 * np.pi))
    check_spectra(b - 1.6, cl)
    np.testing.assert_array_equal(beta_map(NSIDE, seed=9, mean=1.6, std=0.1), b)


def test_dust_and_sync_scaling(rng):
    template = rng.standard_normal((3, NPIX))
    nus = np.array([150e9, 220e9, 353e9])
    d = dust_maps(nus, template)
    assert d.shape == (3, 3, NPIX)
    np.testing.assert_array_equal(d[2], template)
    np.testing.assert_allclose(d[1] / d[0], dust_sed(220e9) / dust_sed(150e9), rtol=1e-12)
    np.testing.assert_allclose(dust_maps(nus, template, reference_dust_factor=True), d / 1.5,
                               rtol=1e-15)
    s = sync_maps([23e9, 150e9], template, beta_s=-3.1)
    np.testing.assert_array_equal(s[0], template)
    np.testing.assert_allclose(s[1], sync_sed(150e9, -3.1) * template, rtol=1e-15)


def test_dust_maps_with_a_beta_map(rng):
    template = rng.standard_normal((3, NPIX))
    beta = beta_map(NSIDE, seed=1, std=0.2)
    d = dust_maps([150e9, 220e9], template, beta_d=beta)
    for p in (0, 1000, NPIX - 1):
        np.testing.assert_allclose(d[:, :, p],
                                   dust_sed([150e9, 220e9], beta[p])[:, None] * template[:, p],
                                   rtol=1e-13)
    with pytest.raises(ValueError):
        dust_maps([150e9], template, beta_d=beta[:100])
    with pytest.raises(ValueError):
        dust_maps([150e9], template[:2])


def test_read_template(tmp_path, rng):
    m = rng.standard_normal((3, 12 * 16 ** 2))
    good = tmp_path / "dust.fits"
    hp.write_map(good, m, coord="G", column_units="uK_CMB")
    np.testing.assert_allclose(read_template(good, nside=16), m, rtol=1e-7)
    nest = tmp_path / "nest.fits"
    hp.write_map(nest, [hp.reorder(x, r2n=True) for x in m], nest=True, coord="G")
    np.testing.assert_allclose(read_template(nest), m, rtol=1e-7)          # back in RING

    with pytest.raises(FileNotFoundError, match="not found"):
        read_template(tmp_path / "missing.fits")
    with pytest.raises(ValueError, match="nside 16, expected 32"):
        read_template(good, nside=32)
    one = tmp_path / "one.fits"
    hp.write_map(one, m[0])
    with pytest.raises(ValueError, match="three fields"):
        read_template(one)
    equ = tmp_path / "equ.fits"
    hp.write_map(equ, m, coord="C")
    with pytest.raises(ValueError, match="galactic"):
        read_template(equ)
    holes = m.copy()
    holes[1, 5] = hp.UNSEEN
    bad = tmp_path / "holes.fits"
    hp.write_map(bad, holes, coord="G")
    with pytest.raises(ValueError, match="UNSEEN"):
        read_template(bad)
