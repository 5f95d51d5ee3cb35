"""NaMaster cross-spectra (spec 8.1, 8.2): binning, masks, input checks, purification,
workspace cache, relative-beam equalisation, unbiasedness on Gaussian skies.

Geometry: nside 64, a QUBIC-like disc of radius 20° at dec −45°, C1-apodised over 10°
(the reference's aposize; the apodised patch keeps f_sky ≈ 0.018, enough at nside 64).
"""
import healpy as hp
import numpy as np
import pymaster as nmt
import pytest

from qubic_cl.analysis import (
    Binning,
    CrossSpectra,
    effective_fsky,
    make_mask,
    spectrum_pairs,
    upper_triangle,
)
from qubic_cl.sky import cmb_cls

NSIDE = 64


def disc_seenpix(nside, radius_deg=20.0):
    vec = hp.ang2vec(np.radians(135.0), 0.0)
    seen = np.zeros(hp.nside2npix(nside), bool)
    seen[hp.query_disc(nside, vec, np.radians(radius_deg))] = True
    return seen


@pytest.fixture(scope="module")
def mask():
    return make_mask(disc_seenpix(NSIDE), aposize_deg=10.0, apotype="C1")


@pytest.fixture(scope="module")
def binning():
    return Binning(NSIDE)


@pytest.fixture(scope="module")
def cls():
    return cmb_cls(r=0.1, lmax=3 * NSIDE - 1)


def sky(cl, seed, nside=NSIDE):
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        return hp.synfast(cl, nside, new=True)
    finally:
        np.random.set_state(state)


# ---- binning, mask ----------------------------------------------------------------------
def test_binning_matches_reference_at_nside_256():
    b = Binning(256)
    ref = nmt.NmtBin.from_lmax_linear(512, 30, is_Dell=True)
    assert b.nbins == 16
    np.testing.assert_allclose(b.ell_eff, 46.5 + 30 * np.arange(16))
    np.testing.assert_allclose(b.ell_eff_all, ref.get_effective_ells())
    assert b.ell_min[0] == 32 and b.ell_max[-1] == 511
    # NaMaster 3 needs bins up to the fields' lmax: padding bins exist but are dropped
    assert b.nmt_bin.lmax == 3 * 256 - 1


def test_binning_options():
    b = Binning(64, lmin_bins=10, nlb=20, lmax=120, lmin=0)
    np.testing.assert_array_equal(b.ell_min, np.arange(10, 101, 20))
    with pytest.raises(ValueError, match="lmin"):
        Binning(64, lmin=1000)


def test_make_mask_and_fsky(mask):
    seen = disc_seenpix(NSIDE)
    assert mask.shape == seen.shape and mask.max() == pytest.approx(1.0)
    assert np.all(mask[~seen] == 0) and np.all((mask >= 0) & (mask <= 1))
    assert 0 < effective_fsky(mask) < seen.mean()
    assert effective_fsky(seen.astype(float)) == pytest.approx(seen.mean())
    cov = seen * np.linspace(0.1, 1.0, seen.size)
    thr = make_mask(cov, aposize_deg=0, threshold=0.5)
    np.testing.assert_array_equal(thr > 0, cov / cov.max() > 0.5)
    with pytest.raises(ValueError, match="no pixels"):
        make_mask(np.zeros(hp.nside2npix(16)))
    with pytest.raises(ValueError, match="no pixels"):
        make_mask(cov, threshold=1.5)


# ---- input validation -------------------------------------------------------------------
def test_input_validation(mask, binning):
    with pytest.raises(ValueError, match="mask"):
        CrossSpectra(np.zeros_like(mask), binning, [0.0])
    with pytest.raises(ValueError, match="nside"):
        CrossSpectra(mask, Binning(32), [0.0])
    with pytest.raises(ValueError, match="fwhm_maps"):
        CrossSpectra(mask, binning, [])
    cs = CrossSpectra(mask, binning, [0.0, 0.5])
    with pytest.raises(ValueError, match="fwhm_maps"):
        cs.compute(np.zeros((3, 3, mask.size)))
    with pytest.raises(ValueError, match="nside"):
        cs.compute(np.zeros((2, 3, hp.nside2npix(32))))
    with pytest.raises(ValueError, match="maps"):
        cs.compute(np.zeros((2, 2, mask.size)))


def test_pairs_and_kernels(mask, binning):
    assert spectrum_pairs(3) == [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]
    cs = CrossSpectra(mask, binning, [0.5, 1.3])
    si, sj, beam = cs.pair_kernels(0, 1)   # map 0 is sharper: it gets smoothed
    assert sj == 0 and si == pytest.approx(np.sqrt(1.3 ** 2 - 0.5 ** 2)) and beam == si
    assert cs.pair_kernels(1, 1) == (0.0, 0.0, 0.0)
    assert CrossSpectra(mask, binning, [0.5, 1.3],
                        beam_correction="total").pair_kernels(0, 1)[2] == 1.3


# ---- purification, symmetry ---------------------------------------------------------------
def test_purification_suppresses_E_to_B_leakage(mask, binning, cls):
    cl_e = cls.copy()
    cl_e[2] = 0.0                                   # E-only sky
    m = sky(cl_e, seed=3)[None]
    leak_p = CrossSpectra(mask, binning, [0.0]).compute(m)[0, 0]
    leak_u = CrossSpectra(mask, binning, [0.0], purify_b=False).compute(m)[0, 0]
    rms_p, rms_u = np.sqrt(np.mean(leak_p ** 2)), np.sqrt(np.mean(leak_u ** 2))
    assert rms_u / rms_p > 20, (leak_p, leak_u)
    # the purified leakage is far below the r = 0.1 + lensing B-mode signal
    assert rms_p < 0.02 * np.mean(binning.bin_dell(cls[2]))


def test_compute_all_symmetry_and_unseen(mask, binning, cls):
    m = sky(cls, seed=4)
    maps = np.stack([m, 0.5 * m + sky(cls, seed=5)])
    maps_unseen = maps.copy()
    maps_unseen[:, :, mask == 0] = hp.UNSEEN       # outside the mask: must not matter
    cs = CrossSpectra(mask, binning, [0.0, 0.0])
    out = cs.compute_all(maps_unseen)
    np.testing.assert_allclose(out["BB"], out["BB"].transpose(1, 0, 2))
    np.testing.assert_allclose(out["EB"][1, 0], out["BE"][0, 1])
    np.testing.assert_allclose(out["BB"], cs.compute(maps), rtol=1e-10, atol=1e-12)
    assert out["BB"].shape == (2, 2, binning.nbins)
    flat = upper_triangle(out["BB"])
    np.testing.assert_array_equal(flat[1], out["BB"][0, 1])
    assert flat.shape == (3, binning.nbins)
    # E and B powers in the right slots: EE of a CMB sky ≫ BB
    assert np.all(out["EE"][0, 0] > 5 * out["BB"][0, 0])


# ---- workspace cache --------------------------------------------------------------------
def test_workspace_disk_cache(mask, binning, cls, tmp_path):
    maps = np.stack([sky(cls, seed=6)] * 2)
    cs1 = CrossSpectra(mask, binning, [0.0, 0.8], cache_dir=tmp_path)
    d1 = cs1.compute(maps)
    assert cs1.stats.computed == 2 and cs1.stats.loaded == 0   # beams 0 and 0.8 deg
    assert len(list(tmp_path.glob("nmtws_*.fits"))) == 2
    cs2 = CrossSpectra(mask, binning, [0.0, 0.8], cache_dir=tmp_path)
    d2 = cs2.compute(maps)
    assert cs2.stats.computed == 0 and cs2.stats.loaded == 2
    np.testing.assert_allclose(d2, d1, rtol=1e-12, atol=1e-15)
    # another mask → another file
    cs3 = CrossSpectra(mask * 0.999, binning, [0.0], cache_dir=tmp_path)
    cs3.prepare()
    assert cs3.stats.computed == 1


# ---- relative-beam equalisation ---------------------------------------------------------
def test_relative_beam_equalisation(mask, binning, cls):
    m = sky(cls, seed=7)
    f_sharp, f_wide = 0.5, 1.5
    maps = np.stack([hp.smoothing(m, fwhm=np.radians(f), pol=True) for f in (f_sharp, f_wide)])
    d = CrossSpectra(mask, binning, [f_sharp, f_wide]).compute(maps)
    # reference convention: the cross keeps the sharper map's beam, like its auto
    np.testing.assert_allclose(d[0, 1], d[0, 0], rtol=0.1)
    np.testing.assert_allclose(d[1, 1] / d[0, 0], (hp.gauss_beam(np.radians(f_wide), 200)[
        binning.ell_eff.astype(int)] / hp.gauss_beam(np.radians(f_sharp), 200)[
        binning.ell_eff.astype(int)]) ** 2, rtol=0.1)
    # "total": the full common beam is removed → the cross is the beam-free sky
    dt = CrossSpectra(mask, binning, [f_sharp, f_wide], beam_correction="total").compute(maps)
    d_sky = CrossSpectra(mask, binning, [0.0]).compute(m[None])[0, 0]
    np.testing.assert_allclose(dt[0, 1], d_sky, rtol=0.1)
    np.testing.assert_allclose(dt[0, 1], dt[1, 1], rtol=1e-3)


# ---- statistics -------------------------------------------------------------------------
@pytest.mark.slow
def test_bb_unbiased_over_realizations(mask, binning, cls):
    nreal = 24
    cs = CrossSpectra(mask, binning, [0.0])
    expected = cs.expected(cls[1], cls[2])["BB"]       # bandpower windows · input C_ℓ
    d = np.array([cs.compute(sky(cls, seed=100 + s)[None])[0, 0] for s in range(nreal)])
    sigma_mean = d.std(axis=0, ddof=1) / np.sqrt(nreal)
    z = (d.mean(axis=0) - expected) / sigma_mean
    assert np.all(np.abs(z) < 3.5), z
    # and the windows agree with a top-hat binning of the (smooth) input to ~5 %
    np.testing.assert_allclose(expected, binning.bin_dell(cls[2])[0], rtol=0.05)


# ---- bad input: a mask with no pixels (analysis acceptance) ------------------------------
NPIX16 = hp.nside2npix(16)


@pytest.mark.parametrize("seenpix, kwargs", [
    (np.zeros(NPIX16, bool), {}),
    (np.zeros(NPIX16), {}),
    (np.full(NPIX16, hp.UNSEEN), {}),
    (np.full(NPIX16, np.nan), {}),
    (-np.ones(NPIX16), {}),
    (np.zeros(NPIX16), {"aposize_deg": 0}),
    (np.linspace(0, 1, NPIX16), {"threshold": 1.0}),
], ids=["bool", "float", "unseen", "nan", "negative", "binary", "threshold"])
def test_make_mask_without_pixels(seenpix, kwargs, monkeypatch):
    # the error comes before the (slow) apodisation
    monkeypatch.setattr(nmt, "mask_apodization",
                        lambda *a, **k: pytest.fail("apodisation of an empty mask"))
    with pytest.raises(ValueError, match="seenpix: the mask has no pixels"):
        make_mask(seenpix, **kwargs)


@pytest.mark.parametrize("bad, match", [
    (np.zeros(hp.nside2npix(NSIDE)), "mask: the mask has no pixels"),
    (-np.ones(hp.nside2npix(NSIDE)), "mask: values must be finite and >= 0"),
    (np.full(hp.nside2npix(NSIDE), np.nan), "mask: values must be finite"),
], ids=["zero", "negative", "nan"])
def test_cross_spectra_mask_without_pixels(bad, match, binning):
    with pytest.raises(ValueError, match=match):
        CrossSpectra(bad, binning, [0.0, 1.0])
    with pytest.raises(ValueError, match="mask: "):
        effective_fsky(bad)


def test_cross_spectra_mask_with_nan(mask, binning):
    m = mask.copy()
    m[0] = np.nan
    with pytest.raises(ValueError, match="mask: values must be finite"):
        CrossSpectra(m, binning, [0.0])
    with pytest.raises(ValueError, match="mask: non-finite"):
        effective_fsky(m)
