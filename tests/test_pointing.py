"""Pointing model (spec 3.4) against the reference draw order and astropy."""
import warnings

import numpy as np
import pytest

from qubic_cl.pointing import Pointing, galactic_to_equatorial, julian_date, local_sidereal_time


def test_random_pointing_draw_order_seed1():
    """Spec 3.3: the reference's 6 random pointings for seed 1."""
    p = Pointing.random(6, seed=1)
    assert np.allclose(p.azimuth,
                       [190.39056, 206.25724, 215.32742, 226.55665, 218.22638, 224.46678],
                       atol=2e-5)
    assert np.allclose(p.elevation,
                       [53.36837, 57.10453, 63.61083, 53.11273, 61.71069, 41.27319],
                       atol=2e-5)
    assert np.allclose(p.pitch,
                       [73.60281, 316.12228, 9.85953, 241.36830, 150.22973, 201.12834],
                       atol=2e-5)
    assert np.array_equal(p.angle_hwp, [90, 0, 90, 75, 15, 15])
    assert np.array_equal(p.time, np.arange(6.0))


def test_random_pointing_on_cap():
    p = Pointing.random(2000, seed=5, dtheta=15)
    eq = p.boresight() @ galactic_to_equatorial().T
    ra, dec = np.radians(0.0), np.radians(-57.0)
    c = np.array([np.cos(dec) * np.cos(ra), np.cos(dec) * np.sin(ra), np.sin(dec)])
    sep = np.degrees(np.arccos(np.clip(eq @ c, -1, 1)))
    assert sep.max() <= 15 + 1e-9
    # uniform on the cap: the fraction within 15/√2 deg is (1 - cos(r)) / (1 - cos 15°)
    f = np.mean(sep < 15 / np.sqrt(2))
    expected = (1 - np.cos(np.radians(15 / np.sqrt(2)))) / (1 - np.cos(np.radians(15)))
    assert abs(f - expected) < 4 * np.sqrt(expected * (1 - expected) / 2000)


def test_rotations_orthogonal_and_from_rotations():
    p = Pointing.random(20, seed=3)
    R = p.galactic_to_instrument()
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-12)
    # the 'NE' horizontal frame is left-handed: R_t is an improper rotation (det = -1)
    assert np.allclose(np.linalg.det(R), -1.0)
    q = Pointing.from_rotations(R, p.angle_hwp)
    assert np.array_equal(q.galactic_to_instrument(), R)


def test_g2e_vs_astropy():
    pytest.importorskip("astropy")
    from astropy import units as u
    from astropy.coordinates import SkyCoord
    rng = np.random.default_rng(0)
    l = rng.uniform(0, 360, 200)
    b = np.degrees(np.arcsin(rng.uniform(-1, 1, 200)))
    ref = SkyCoord(l=l * u.deg, b=b * u.deg, frame="galactic").icrs.cartesian.xyz.value.T
    lr, br = np.radians(l), np.radians(b)
    v = np.stack([np.cos(br) * np.cos(lr), np.cos(br) * np.sin(lr), np.sin(br)], -1)
    sep = np.degrees(np.arccos(np.clip(np.sum((v @ galactic_to_equatorial().T) * ref, -1), -1, 1)))
    assert sep.max() * 3600 < 1.0


def test_boresight_vs_astropy():
    """Full chain galactic → instrument vs astropy's AltAz → mean equator of date.

    The reference model is a pure rotation: Duffett-Smith mean sidereal time (within
    0.2 s of astropy's mean sidereal time), no nutation, no aberration, and ICRS taken
    as the equator of date. Against astropy's PrecessedGeocentric (mean equator of date)
    the remaining difference is annual aberration (≤ 20.5"); any convention error (the
    left-handed NE frame, azimuth direction, pitch order) would give degrees.
    """
    pytest.importorskip("astropy")
    from astropy import units as u
    from astropy.coordinates import AltAz, EarthLocation, PrecessedGeocentric, SkyCoord
    from astropy.time import Time
    p = Pointing.random(100, seed=2, period=900.0)
    jd = julian_date(p.date_obs, p.time)
    t = Time(jd, format="jd", scale="utc")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lst_ast = t.sidereal_time("mean", longitude=p.longitude * u.deg).hour
        dlst = ((local_sidereal_time(jd, p.longitude) - lst_ast + 12) % 24 - 12) * 3600
        assert np.abs(dlst).max() < 0.2
        loc = EarthLocation(lat=p.latitude * u.deg, lon=p.longitude * u.deg, height=0 * u.m)
        aa = SkyCoord(az=p.azimuth * u.deg, alt=p.elevation * u.deg,
                      frame=AltAz(obstime=t, location=loc, pressure=0 * u.hPa))
        ref = aa.transform_to(PrecessedGeocentric(equinox=t, obstime=t)).cartesian.xyz.value.T
    ref /= np.linalg.norm(ref, axis=1, keepdims=True)
    ours = p.boresight() @ galactic_to_equatorial().T
    sep = np.degrees(np.arccos(np.clip(np.sum(ours * ref, -1), -1, 1))) * 3600
    assert sep.max() < 25.0


def test_fix_az_is_horizontal_only():
    p = Pointing([30.0], [50.0], [10.0], [0.0], fix_az=True)
    R = p.galactic_to_instrument()[0]
    # boresight in horizontal coordinates = (cos el cos az, cos el sin az, sin el)
    az, el = np.radians(30), np.radians(50)
    assert np.allclose(R[2], [np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])


@pytest.mark.parametrize("kw, match", [
    (dict(azimuth=[]), "no samples"), (dict(elevation=[1.0, 2.0]), "elevation"),
    (dict(pitch=[np.nan]), "pitch"), (dict(period=0), "period"),
    (dict(date_obs="yesterday"), "date_obs")])
def test_bad_pointing(kw, match):
    args = dict(azimuth=[0.0], elevation=[50.0], pitch=[0.0], angle_hwp=[0.0])
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        Pointing(**args)


def test_bad_random_pointing():
    with pytest.raises(ValueError, match="npointings"):
        Pointing.random(0)
    with pytest.raises(ValueError, match="dtheta"):
        Pointing.random(10, dtheta=0)
