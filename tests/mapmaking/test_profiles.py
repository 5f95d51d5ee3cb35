"""Radial profiles of maps around the patch centre (qubic_cl.mapmaking.profiles), checked
against distances computed independently with healpy."""
from itertools import pairwise

import healpy as hp
import numpy as np
import pytest

from qubic_cl.mapmaking.profiles import angular_distance, radial_profile

NSIDE = 32
NPIX = hp.nside2npix(NSIDE)
CENTER = (316.0, -58.0)  # QUBIC field, galactic


def distance_map(center=CENTER, nside=NSIDE):
    """Angular distance [deg] of each pixel centre to ``center``, computed independently
    of qubic_cl (healpy's angdist)."""
    lon, lat = hp.pix2ang(nside, np.arange(hp.nside2npix(nside)), lonlat=True)
    return np.degrees(hp.rotator.angdist([lon, lat], list(center), lonlat=True))


def disc_mask(radius, center=CENTER, nside=NSIDE):
    mask = np.zeros(hp.nside2npix(nside), bool)
    mask[hp.query_disc(nside, hp.ang2vec(*center, lonlat=True), np.radians(radius))] = True
    return mask


def test_angular_distance_matches_healpy():
    np.testing.assert_allclose(angular_distance(NSIDE, CENTER), distance_map(),
                               atol=1e-9)


def test_distance_map_rms_within_annulus_bounds():
    d = distance_map()
    r, rms = radial_profile(d, CENTER, nbins=18, rmax=90.0)
    edges = np.linspace(0, 90, 19)
    np.testing.assert_allclose(r, 0.5 * (edges[:-1] + edges[1:]))
    assert rms.shape == (18,) and np.all(np.isfinite(rms))
    assert np.all(rms >= edges[:-1]) and np.all(rms <= edges[1:])


def test_constant_map_gives_constant():
    _, rms = radial_profile(np.full(NPIX, -3.5), CENTER, nbins=10, rmax=40)
    np.testing.assert_allclose(rms, 3.5)  # RMS, not standard deviation


def test_default_rmax_full_sky_and_mask():
    r, rms = radial_profile(np.ones(NPIX), CENTER, nbins=9)
    assert np.all(np.isfinite(rms))  # every pixel, up to the farthest one, is binned
    d = distance_map()
    assert r[-1] == pytest.approx(d.max() * (1 - 0.5 / 9))
    mask = disc_mask(15)
    r, rms = radial_profile(np.ones(NPIX), CENTER, mask=mask, nbins=5)
    assert r[-1] + 0.5 * (r[1] - r[0]) == pytest.approx(d[mask].max())
    np.testing.assert_allclose(rms, 1.0)


def test_mask_ignores_outside_pixels_and_empty_bins_are_nan():
    d = distance_map()
    mask = disc_mask(10)
    m = np.where(mask, 2.0, 1e6)  # huge values outside the mask must not count
    r, rms = radial_profile(m, CENTER, mask=mask, nbins=20, rmax=20)
    inner, outer = r < 9.5, r > 10.5
    np.testing.assert_allclose(rms[inner], 2.0)
    assert np.all(np.isnan(rms[outer]))
    # a mask removing one side of the centre keeps the exact mean of m**2 per annulus
    half = np.cos(np.radians(hp.pix2ang(NSIDE, np.arange(NPIX), lonlat=True)[0]
                             - CENTER[0])) > 0
    m = np.where(half, d, -1e3)
    r, rms = radial_profile(m, CENTER, mask=half, nbins=6, rmax=30)
    edges = np.linspace(0, 30, 7)
    for k in range(6):
        sel = half & (d >= edges[k]) & (d < edges[k + 1])
        assert rms[k] == pytest.approx(np.sqrt(np.mean(d[sel] ** 2)))


def test_exact_annulus_membership_against_direct_computation(rng):
    d = distance_map()
    m = rng.normal(size=NPIX)
    _, rms = radial_profile(m, CENTER, nbins=7, rmax=35)
    edges = np.linspace(0, 35, 8)
    expected = [np.sqrt(np.mean(m[(d >= lo) & (d < hi)] ** 2))
                for lo, hi in pairwise(edges)]
    np.testing.assert_allclose(rms, expected, rtol=1e-12)


def test_unseen_and_nan_pixels_are_ignored():
    m = np.full(NPIX, 4.0)
    m[::7] = hp.UNSEEN
    m[3::11] = np.nan
    _, rms = radial_profile(m, CENTER, nbins=8, rmax=60)
    np.testing.assert_allclose(rms, 4.0)


def test_leading_dimensions(rng):
    maps = rng.normal(size=(2, 3, NPIX)) * np.arange(1, 7).reshape(2, 3, 1)
    mask = disc_mask(25)
    r, rms = radial_profile(maps, CENTER, mask=mask, nbins=5, rmax=25)
    assert rms.shape == (2, 3, 5)
    for i in range(2):
        for s in range(3):
            r1, one = radial_profile(maps[i, s], CENTER, mask=mask, nbins=5, rmax=25)
            np.testing.assert_array_equal(r1, r)
            np.testing.assert_allclose(rms[i, s], one)


def test_radial_profile_rejects_bad_input():
    with pytest.raises(ValueError):
        radial_profile(np.ones(NPIX), CENTER, mask=np.ones(10, bool))
    with pytest.raises(ValueError):
        radial_profile(np.ones(NPIX + 1), CENTER)
