"""Scanning strategies (spec 3.4): repeat and sweeping pointings against the reference's
recipe and against astropy; coverage and pointing summaries."""
import warnings

import healpy as hp
import numpy as np
import pytest

from qubic_cl.pointing import (
    DEFAULT_DATE,
    SITE_LATITUDE,
    SITE_LONGITUDE,
    Pointing,
    galactic_to_equatorial,
    julian_date,
)
from qubic_cl.scanning import (
    patch_summary,
    pointing_summary,
    radec_to_azel,
    repeat_pointing,
    sweeping_pointing,
)

PATCH_GAL = (316.44762, -58.75808)   # (RA, DEC) = (0, -57) in galactic (spec 3.4)


def unit(lon, lat):
    lon, lat = np.radians(lon), np.radians(lat)
    return np.stack(np.broadcast_arrays(np.cos(lat) * np.cos(lon), np.cos(lat) * np.sin(lon),
                                        np.sin(lat)), -1)


def sep_deg(u, v):
    return np.degrees(np.arccos(np.clip(np.sum(u * v, -1), -1, 1)))


def expected_daz(t, angspeed=0.4, delta_az=20.0):
    """Azimuth offset: a triangle wave between ±delta_az/2 of period 2·delta_az/angspeed."""
    u = (t * angspeed) % (2 * delta_az)
    return delta_az / 2 - np.abs(u - delta_az)


# ----------------------------------------------------------------------------- repeat

@pytest.mark.parametrize("n, nhwp, nr, hwp", [
    (5000, 3, 1666, [0, 30, 60]), (10, 4, 2, [0, 22.5, 45, 67.5]), (7, 1, 7, [0])])
def test_repeat_sizes_and_hwp(n, nhwp, nr, hwp):
    p = repeat_pointing(n, nhwp_angles=nhwp)
    assert p.nsamp == nr * nhwp
    assert np.array_equal(p.angle_hwp, np.repeat(hwp, nr))
    assert np.array_equal(p.time, np.tile(np.arange(nr, dtype=float), nhwp))


def test_repeat_matches_reference_random_vectors():
    """18 pointings / 3 angles → the 6 directions of the reference's random pointing for
    seed 1 (spec 3.3): the HWP draw comes after θ, φ, pitch."""
    p = repeat_pointing(18, nhwp_angles=3, seed=1)
    az = [190.39056, 206.25724, 215.32742, 226.55665, 218.22638, 224.46678]
    el = [53.36837, 57.10453, 63.61083, 53.11273, 61.71069, 41.27319]
    pitch = [73.60281, 316.12228, 9.85953, 241.36830, 150.22973, 201.12834]
    assert np.allclose(p.azimuth, np.tile(az, 3), atol=2e-5)
    assert np.allclose(p.elevation, np.tile(el, 3), atol=2e-5)
    assert np.allclose(p.pitch, np.tile(pitch, 3), atol=2e-5)


def test_repeat_directions_redrawn():
    """Boresight (ICRS) = Rz(RA) Ry(90° − DEC) s(θ, φ) with θ, φ, pitch re-drawn here from
    RandomState(seed); all blocks see the same sky with identical rotations."""
    n, nhwp, seed, dtheta, ra, dec = 600, 3, 7, 12.0, 30.0, -45.0
    r = np.random.RandomState(seed)
    nr = n // nhwp
    cd = np.cos(np.radians(dtheta))
    theta = np.arccos(cd + (1 - cd) * r.rand(nr))
    phi = np.radians(r.rand(nr) * 360)
    pitch = r.rand(nr) * 360
    s = np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], -1)
    a, b = np.radians(ra), np.radians(90 - dec)
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    expected = s @ (rz @ ry).T

    p = repeat_pointing(n, nhwp_angles=nhwp, seed=seed, center=(ra, dec), dtheta=dtheta)
    eq = p.boresight() @ galactic_to_equatorial().T
    assert np.abs(eq - np.tile(expected, (nhwp, 1))).max() < 1e-12
    assert np.array_equal(p.pitch, np.tile(pitch, nhwp))
    R = p.galactic_to_instrument().reshape(nhwp, nr, 3, 3)
    assert all(np.array_equal(R[k], R[0]) for k in range(nhwp))


def test_repeat_seeds():
    a, b, c = (repeat_pointing(300, seed=3), repeat_pointing(300, seed=3),
               repeat_pointing(300, seed=4))
    assert np.array_equal(a.azimuth, b.azimuth) and np.array_equal(a.pitch, b.pitch)
    assert not np.allclose(a.azimuth, c.azimuth)


@pytest.mark.parametrize("kw, match", [
    (dict(npointings=0), "npointings"), (dict(npointings=2, nhwp_angles=3), "npointings"),
    (dict(nhwp_angles=0), "nhwp_angles"), (dict(nhwp_angles=1.5), "nhwp_angles"),
    (dict(dtheta=0), "dtheta"), (dict(center=(0, -95)), "center"),
    (dict(period=0), "period")])
def test_repeat_bad_inputs(kw, match):
    args = dict(npointings=30)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        repeat_pointing(**args)


# ----------------------------------------------------------------------------- coordinates

def test_radec_to_azel_reference_docstring_vectors():
    """The reference's equ2hor / gal2hor examples (computed with its former default site,
    Dome C: lat −(75 + 6/60)°, lon 123 + 20/60°) are reproduced."""
    lat, lon = -(75 + 6 / 60), 123 + 20 / 60
    az, el = radec_to_azel(0, 0, 0, date_obs="2000-01-01 00:00:00", latitude=lat, longitude=lon)
    assert abs(az - 135.71997181016644) < 1e-12 and abs(el + 10.785386358099927) < 1e-12
    v = galactic_to_equatorial() @ unit(0.0, 0.0)
    ra, dec = np.degrees(np.arctan2(v[1], v[0])), np.degrees(np.arcsin(v[2]))
    az, el = radec_to_azel(ra, dec, 0, latitude=lat, longitude=lon)
    assert abs(az - 50.35837815921487) < 1e-10 and abs(el - 39.212362279976155) < 1e-10


def astropy_altaz(ra, dec, t, precessed):
    """Astropy az/el [deg] of (ra, dec) at times t [s] after DEFAULT_DATE at the site; with
    ``precessed`` the coordinates are on the mean equator of date (no precession term)."""
    from astropy import units as u
    from astropy.coordinates import AltAz, EarthLocation, PrecessedGeocentric, SkyCoord
    from astropy.time import Time
    tt = Time(julian_date(DEFAULT_DATE, t), format="jd", scale="utc")
    loc = EarthLocation(lat=SITE_LATITUDE * u.deg, lon=SITE_LONGITUDE * u.deg, height=0 * u.m)
    ones = np.ones(len(t))
    frame = (PrecessedGeocentric(equinox=tt, obstime=tt) if precessed else "icrs")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        c = SkyCoord(ra=ra * ones * u.deg, dec=dec * ones * u.deg, frame=frame)
        aa = c.transform_to(AltAz(obstime=tt, location=loc, pressure=0 * u.hPa))
    return aa.az.deg, aa.alt.deg


@pytest.fixture(scope="module")
def sweep():
    return sweeping_pointing()          # defaults: 20 h at 1 Hz, 72000 samples


def test_sweep_tracked_centre_vs_astropy(sweep):
    """Tracked centre az_c = azimuth − Δaz(t) vs astropy for the field (RA 0, DEC −57).

    Measured on 2016-01-01 over the 20 h: 8.2' from astropy's ICRS → AltAz (the reference
    ignores the 16 years of precession since J2000), 9.2" from astropy's mean equator of
    date → AltAz (the remainder: nutation and annual aberration)."""
    pytest.importorskip("astropy")
    i = np.arange(0, sweep.nsamp, 600)
    t = sweep.time[i]
    ours = unit(sweep.azimuth[i] - expected_daz(t), radec_to_azel(0, -57, t)[1])
    assert sep_deg(ours, unit(*astropy_altaz(0, -57, t, precessed=False))).max() * 60 < 9.0
    assert sep_deg(ours, unit(*astropy_altaz(0, -57, t, precessed=True))).max() * 3600 < 15.0


def test_sweep_elevation_groups_vs_astropy(sweep):
    """Elevation constant over each 100 s sweep = mean centre elevation over the sweep."""
    T = 2 * 20 / 0.4
    isweep = np.floor(sweep.time / T).astype(int)
    assert isweep.max() == 719
    for g in (0, 311, 719):
        m = isweep == g
        assert np.all(sweep.elevation[m] == sweep.elevation[m][0])
        el_ast = astropy_altaz(0, -57, sweep.time[m], precessed=True)[1]
        assert abs(sweep.elevation[m][0] - el_ast.mean()) * 3600 < 15.0
    assert np.all(np.diff(sweep.elevation)[np.diff(isweep) == 0] == 0)
    assert np.all(np.diff(sweep.elevation)[np.diff(isweep) == 1] != 0)


def test_sweep_azimuth_offsets(sweep):
    t = sweep.time
    azc, _ = radec_to_azel(0, -57, t)
    daz = sweep.azimuth - azc
    assert sweep.nsamp == 72000 and np.array_equal(t, np.arange(72000.0))
    assert np.abs(daz - expected_daz(t)).max() < 1e-9
    assert daz.min() == pytest.approx(-10, abs=1e-9) and daz.max() == pytest.approx(10, abs=1e-9)
    assert np.abs(daz[100:] - daz[:-100]).max() < 1e-9           # period 2Δaz/ω = 100 s
    # constant scan speed 0.4°/s except at the turnarounds
    assert np.mean(np.isclose(np.abs(np.diff(daz)), 0.4, atol=1e-9)) > 0.95


def test_sweep_pitch_triangle(sweep):
    p = sweep.pitch
    assert p.min() == pytest.approx(-10, abs=1e-9) and p.max() == pytest.approx(10, abs=1e-9)
    assert np.abs(p[400:] - p[:-400]).max() < 1e-9                # period 4ψmax/ω_ψ = 400 s
    assert np.mean(np.isclose(np.abs(np.diff(p)), 0.1, atol=1e-9)) > 0.99
    assert np.isclose(p[0], -10) and np.isclose(p[200], 10)
    q = sweeping_pointing(duration=0.1, maxpsi=0)
    assert np.array_equal(q.pitch, np.zeros(q.nsamp))


def test_sweep_random_hwp_seed(sweep):
    grid = np.arange(0, 91, 15.0)
    assert set(np.unique(sweep.angle_hwp)) == set(grid)
    assert np.array_equal(sweep.angle_hwp, np.random.RandomState(1).randint(0, 7, 72000) * 15.0)
    # the reference draws from NumPy's global state: equal after np.random.seed(seed)
    state = np.random.get_state()
    np.random.seed(5)
    ref = np.random.randint(0, int(90 / 30 + 1), 3600) * 30
    np.random.set_state(state)
    a = sweeping_pointing(duration=1, hwp_stepsize=30, seed=5)
    assert np.array_equal(a.angle_hwp, ref)
    assert np.array_equal(a.angle_hwp,
                          sweeping_pointing(duration=1, hwp_stepsize=30, seed=5).angle_hwp)
    assert not np.array_equal(a.angle_hwp,
                              sweeping_pointing(duration=1, hwp_stepsize=30, seed=6).angle_hwp)


def test_sweep_stepped_hwp():
    """Reference stepping: δ = int(nsamp / S), S = last sweep index; block i gets
    step·(i mod 7), samples past S·δ stay at 0."""
    p = sweeping_pointing(duration=2.0, random_hwp=False)          # 7200 s, 72 sweeps
    S = 71
    delta = 7200 // S
    expected = np.zeros(7200)
    for i in range(S):
        expected[i * delta:(i + 1) * delta] = 15 * (i % 7)
    assert np.array_equal(p.angle_hwp, expected)
    assert np.all(p.angle_hwp[S * delta:] == 0)
    assert set(np.unique(p.angle_hwp)) <= set(np.arange(0, 91, 15.0))
    one = sweeping_pointing(duration=50 / 3600, random_hwp=False)    # a single sweep
    assert one.nsamp == 50 and np.all(one.angle_hwp == 0)


def test_sweep_groups_of_sweeps_and_sampling():
    p = sweeping_pointing(duration=1.0, period=0.7, nsweeps_per_elevation=3, delta_az=10,
                          angspeed=0.5)
    assert p.nsamp == int(np.ceil(3600 / 0.7)) and np.allclose(np.diff(p.time), 0.7)
    group = np.floor(p.time / 40.0).astype(int) // 3
    _, el_c = radec_to_azel(0, -57, p.time)
    for g in np.unique(group):
        m = group == g
        assert np.all(p.elevation[m] == p.elevation[m][0])
        assert p.elevation[m][0] == pytest.approx(el_c[m].mean(), abs=1e-12)
    assert np.abs(p.azimuth - radec_to_azel(0, -57, p.time)[0]).max() <= 5 + 1e-9


def test_sweep_fixed_azimuth():
    fix = dict(apply=True, az=50, el=50, el_step=1, fix_hwp=True, fix_pitch=True)
    p = sweeping_pointing(duration=0.5, fix_azimuth=fix)               # 1800 s, 18 sweeps
    assert p.fix_az
    nelev = 18
    i = np.floor(p.time / 100).astype(int)
    assert np.allclose(p.elevation, 50 - nelev / 2 + i)
    assert np.abs(p.azimuth - 50 - expected_daz(p.time)).max() < 1e-9
    assert np.all(p.angle_hwp == 15) and np.all(p.pitch == 0)
    # fix_az: horizontal rotations only, boresight at (az, el)
    assert np.allclose(p.boresight(), unit(p.azimuth, p.elevation), atol=1e-12)
    q = sweeping_pointing(duration=0.5, fix_azimuth=dict(fix, fix_hwp=False, fix_pitch=False))
    assert np.abs(q.pitch).max() > 0 and len(np.unique(q.angle_hwp)) == 7
    off = sweeping_pointing(duration=0.5, fix_azimuth=dict(fix, apply=False))
    assert not off.fix_az and np.array_equal(off.azimuth, sweeping_pointing(duration=0.5).azimuth)


@pytest.mark.parametrize("kw, match", [
    (dict(duration=0), "duration"), (dict(duration=np.inf), "duration"),
    (dict(period=-1), "period"), (dict(angspeed=0), "angspeed"), (dict(delta_az=0), "delta_az"),
    (dict(maxpsi=-1), "maxpsi"), (dict(angspeed_psi=-0.1), "angspeed_psi"),
    (dict(nsweeps_per_elevation=0), "nsweeps_per_elevation"),
    (dict(hwp_stepsize=0), "hwp_stepsize"), (dict(hwp_stepsize=100), "hwp_stepsize"),
    (dict(center=(0,)), "center"), (dict(fix_azimuth=True), "fix_azimuth"),
    (dict(fix_azimuth=dict(apply=True, az=10)), "el_step"),
    (dict(date_obs="noon"), "date_obs")])
def test_sweep_bad_inputs(kw, match):
    args = dict(duration=0.1)
    args.update(kw)
    with pytest.raises(ValueError, match=match):
        sweeping_pointing(**args)


# ----------------------------------------------------------------------------- summaries

def test_patch_summary_disc():
    nside = 64
    c = unit(*PATCH_GAL)
    cov = np.zeros(hp.nside2npix(nside))
    disc = hp.query_disc(nside, c, np.radians(10))
    cov[disc] = 3.0
    s = patch_summary(cov)
    off = sep_deg(unit(*s["center_galactic"]), c)
    assert off < 0.05
    assert sep_deg(unit(*s["center_equatorial"]), unit(0, -57)) < 0.05
    # pixel centres lie within 10° of the true centre, hence within 10° + off of ours
    pix = np.degrees(hp.nside2resol(nside))
    assert 10 - pix < s["radius"] <= 10 + off + 1e-9
    assert s["npix"] == disc.size and s["fsky"] == disc.size / cov.size


def test_patch_summary_threshold():
    """Coverage falling linearly to 0 at 20°: c/max > 0.2 ⇔ distance < 20°(1 − 0.2 max c)
    (≈ 16°; max c < 1 as no pixel centre sits exactly on the peak)."""
    nside = 64
    c = unit(*PATCH_GAL)
    d = sep_deg(np.stack(hp.pix2vec(nside, np.arange(hp.nside2npix(nside))), -1), c)
    cov = np.clip(1 - d / 20, 0, None)
    r = 20 * (1 - 0.2 * cov.max())
    s = patch_summary(cov, threshold=0.2)
    off = sep_deg(unit(*s["center_galactic"]), c)
    assert off < 0.05
    assert r - np.degrees(hp.nside2resol(nside)) < s["radius"] <= r + off + 1e-9
    assert s["npix"] == np.sum(d < r)
    r5 = 20 * (1 - 0.5 * cov.max())
    assert abs(patch_summary(cov, threshold=0.5)["radius"] - r5) < np.degrees(hp.nside2resol(nside))


def test_patch_summary_of_repeat_pointing_hits():
    """Boresight hit map of the paper's repeat pointing: centred on the field, radius ≤ 15°."""
    p = repeat_pointing(5000)
    nside = 32
    cov = np.bincount(hp.vec2pix(nside, *p.boresight().T), minlength=hp.nside2npix(nside))
    s = patch_summary(cov.astype(float), threshold=0.01)
    assert sep_deg(unit(*s["center_equatorial"]), unit(0, -57)) < 1.0
    assert s["radius"] < 15 + 1.0 + np.degrees(hp.nside2resol(nside))


@pytest.mark.parametrize("cov, thr, match", [
    (np.ones(100), 0.2, "coverage"), (np.zeros(12), 0.2, "zero"),
    (-np.ones(12), 0.2, "coverage"), (np.ones(12), 0.0, "threshold"),
    (np.ones(12), 1.0, "threshold"), (np.ones(12), 0.2, "preferred direction")])
def test_patch_summary_bad(cov, thr, match):
    with pytest.raises(ValueError, match=match):
        patch_summary(cov, threshold=thr)


def test_pointing_summary():
    p = Pointing.random(3000, seed=2, dtheta=15)
    s = pointing_summary(p)
    off = sep_deg(unit(*s["center_equatorial"]), unit(0, -57))
    assert off < 0.5
    assert 15 - 0.5 < s["max_distance"] <= 15 + off + 1e-9
    assert sep_deg(unit(*s["center_galactic"]), unit(*PATCH_GAL)) == pytest.approx(off, abs=1e-6)
    # uniform on a cap of radius 15°: mean distance ≈ (2/3)·15° for a small cap
    assert s["mean_distance"] == pytest.approx(10.0, abs=0.3)
    h = pointing_summary(Pointing([30.0, 30.0], [50.0, 50.0], [0.0, 9.0], [0.0, 0.0], fix_az=True))
    assert h["center_galactic"] is None and h["max_distance"] < 1e-6
    assert np.allclose(h["center_horizontal"], (30, 50))
    with pytest.raises(ValueError, match="pointing"):
        pointing_summary("not a pointing")
