"""Beams, peaks, fraction cut and scalar factors against the spec's measured numbers."""
import numpy as np
import pytest

from qubic_cl.instrument import beams
from qubic_cl.instrument.instrument import QubicInstrument, unit_conversion


def test_primary_beam():
    assert np.isclose(beams.primary_solid_angle(150e9), 0.0583319, rtol=1e-6)
    assert np.isclose(beams.primary_solid_angle(220e9), 0.0639679, rtol=1e-6)
    # 220 GHz is not the 13° beam scaled: FWHM 13.6136° at 220 GHz
    fwhm220 = np.degrees(beams.primary_sigma(220e9) / beams.FWHM_TO_SIGMA)
    assert np.isclose(fwhm220, 13.6136, atol=1e-4)
    assert np.isclose(np.degrees(beams.primary_sigma(150e9) / beams.FWHM_TO_SIGMA), 13.0)
    assert beams.secondary_beam(np.pi, 150e9) == 1.0


def test_peak_width_and_solid_angle():
    fw = np.degrees(beams.peak_fwhm(np.array([150e9, 220e9, 131.25e9, 247.5e9])))
    assert np.allclose(fw, [0.39268, 0.26774, 0.4488, 0.2380], atol=1e-4)
    assert np.isclose(beams.peak_solid_angle(150e9), 5.322315e-5, rtol=1e-6)


def test_peaks_detector0_spec_vectors():
    p = QubicInstrument(150).peaks(150e9, 256)
    d = p.of(0)
    assert np.allclose(np.degrees(p.theta[d][:5]), [2.1243, 6.5087, 7.2748, 9.5408, 9.5472],
                       atol=1e-4)
    assert np.allclose(np.degrees(p.phi[d][:5]), [12.289, -124.822, 120.741, -34.154, 177.274],
                       atol=1e-3)
    assert np.allclose(p.val[d][:5], [1237.258, 664.930, 559.167, 299.258, 298.656], atol=1e-3)
    p = QubicInstrument(220).peaks(220e9, 256)
    d = p.of(0)
    assert np.allclose(np.degrees(p.theta[d][:5]), [1.6681, 4.2057, 4.9849, 6.3105, 6.5703],
                       atol=1e-4)
    assert np.allclose(p.val[d][:5], [594.115, 475.362, 427.070, 341.363, 324.690], atol=1e-3)


@pytest.mark.parametrize("band, fraction, lo, hi", [
    (150, 0.99, 13, 14), (220, 0.99, 30, 32), (150, 1.0, 80, 87), (220, 1.0, 178, 190)])
def test_peak_counts(band, fraction, lo, hi):
    c = QubicInstrument(band, kmax=8, fraction=fraction).peaks(band * 1e9, 256).counts
    assert c.min() == lo and c.max() == hi


def test_kmax1_counts():
    assert QubicInstrument(150, kmax=1, fraction=1.0).peaks(150e9, 256).counts.max() == 9


def test_normalisation_factor():
    inst = QubicInstrument(150)
    p = inst.peaks(150e9, 256)
    raw = beams.primary_beam(p.theta, 150e9)
    assert np.allclose(p.val / raw, 1332.33, rtol=1e-5)
    p = QubicInstrument(220).peaks(220e9, 256)
    assert np.allclose(p.val / beams.primary_beam(p.theta, 220e9), 619.368, rtol=1e-5)


def test_fraction_cut_semantics():
    """Each detector keeps the fewest largest peaks whose sum reaches fraction × total;
    order is by decreasing value, ties by increasing (k1, k2) code."""
    inst = QubicInstrument(150, fraction=0.9)
    full = QubicInstrument(150, fraction=1.0).peaks(150e9, 256)
    p = inst.peaks(150e9, 256)
    for d in range(0, inst.ndet, 37):
        v, code = p.val[p.of(d)], p.code[p.of(d)]
        total = full.val[full.of(d)].sum()
        assert v.sum() >= 0.9 * total * (1 - 1e-12)
        assert v[:-1].sum() < 0.9 * total
        dv = np.diff(v)
        assert np.all(dv <= 0)
        assert np.all(np.diff(code)[dv == 0] > 0)
    again = inst.peaks(150e9, 256)
    assert np.array_equal(again.code, p.code)


def test_detector_integration():
    D = QubicInstrument(150).detector_integration(150e9)
    assert np.isclose(D.min(), 2.1678e-4, rtol=1e-4) and np.isclose(D.max(), 1.37880e-3, rtol=1e-5)
    assert np.isclose(D[0], 2.98516e-4, rtol=1e-5)
    D = QubicInstrument(220).detector_integration(220e9)
    assert np.isclose(D.min(), 2.3179e-4, rtol=1e-4) and np.isclose(D.max(), 1.25808e-3, rtol=1e-5)


def test_scalars():
    i150, i220 = QubicInstrument(150), QubicInstrument(220)
    assert np.isclose(i150.transmission, 0.5007815, rtol=1e-7)
    assert np.isclose(i220.transmission, 0.5007815, rtol=1e-7)
    assert np.isclose(i150.effective_horn_radius(150e9), 4.66876e-3, rtol=1e-5)
    assert np.isclose(i150.effective_horn_radius(131.25e9), 4.66876e-3, rtol=1e-5)
    assert i220.effective_horn_radius(220e9) == 0.0066
    assert np.isclose(i150.aperture(150e9), 0.0273913, rtol=1e-6)
    assert np.isclose(i220.aperture(220e9), 0.0547391, rtol=1e-6)
    assert np.isclose(unit_conversion(150e9, 64), 1.01877e-27, rtol=1e-5)
    assert np.isclose(unit_conversion(150e9, 256), 6.3673e-29, rtol=1e-4)
    assert np.isclose(i150.tod_factor(150e9, 37.5e9, 64)[0], 1.5643563e-22, rtol=1e-7)


@pytest.mark.parametrize("kw, match", [
    (dict(band=90), "band"), (dict(band="150"), "band"), (dict(fraction=0.0), "fraction"),
    (dict(fraction=1.5), "fraction"), (dict(kmax=-1), "kmax")])
def test_bad_instrument(kw, match):
    with pytest.raises(ValueError, match=match):
        QubicInstrument(**kw)


def test_bad_nside():
    for nside in (0, 3, 100, 16384, 2.0):
        with pytest.raises(ValueError, match="nside"):
            QubicInstrument(150).peaks(150e9, nside)
