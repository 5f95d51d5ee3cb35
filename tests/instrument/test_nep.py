"""Photon-noise NEP against the spec 5.3 tables (mean [min, max] over the 992 detectors)."""
import numpy as np
import pytest

from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.instrument.nep import DETECTOR_NEP, atmosphere_emissivity, photon_nep, photon_noise


@pytest.fixture(scope="module")
def instruments():
    return {b: QubicInstrument(b) for b in (150, 220)}


@pytest.mark.parametrize("band, model, eps, mean, lo, hi", [
    # current reference code, physically intended emissivity per band: the acceptance row
    (150, "head", None, 3.0064e-17, 1.930e-17, 4.465e-17),
    (220, "head", None, 1.1737e-16, 7.493e-17, 1.7215e-16),
    # current reference code as its FMM runs it (scene at 220 GHz: ε = 0.138 in both bands)
    (150, "head", 0.138, 4.2961e-17, 2.676e-17, 6.463e-17),
    # formula of the paper-era reference code
    (150, "paper", 0.081, 3.1255e-17, 2.095e-17, 4.550e-17),
    (220, "paper", 0.081, 8.2267e-17, 5.228e-17, 1.2088e-16),
    (220, "paper", None, 1.1675e-16, 7.400e-17, 1.7175e-16),
    # noise TOD of the paper-era reference code: scene at filter_nu = 150 / 220 Hz,
    # extrapolated ε
    (150, "paper", atmosphere_emissivity(150), 1.6737e-17, 1.363e-17, 2.150e-17),
    (220, "paper", atmosphere_emissivity(220), 2.9719e-17, 1.955e-17, 4.302e-17),
])
def test_nep_table(instruments, band, model, eps, mean, lo, hi):
    nep = photon_nep(instruments[band], eps, model)
    assert nep.shape == (992,)
    assert np.isclose(nep.mean(), mean, rtol=1e-3)
    assert np.isclose(nep.min(), lo, rtol=1e-3)
    assert np.isclose(nep.max(), hi, rtol=1e-3)


def test_atmosphere_emissivity():
    assert np.allclose(atmosphere_emissivity([150e9, 220e9]), [0.081, 0.138])
    assert np.isclose(atmosphere_emissivity(150), -0.04114, atol=1e-5)


def test_power_and_total_nep(instruments):
    for band, power, total in ((150, 2.19e-12, 5.61e-17), (220, 2.08e-11, 1.27e-16)):
        pn = photon_noise(instruments[band])
        assert np.isclose(pn.total_power.mean(), power, rtol=3e-3)
        assert np.isclose(np.hypot(pn.nep, DETECTOR_NEP).mean(), total, rtol=5e-3)
        assert np.allclose(pn.nep, np.sqrt(pn.nep2.sum(axis=0)))


def test_breakdown_central_detector(instruments):
    r = np.hypot(*instruments[150].detectors.center[:, :2].T)
    d = int(np.argmin(r))
    pn = photon_noise(instruments[150])
    nep = {name: np.sqrt(pn.nep2[pn.component(name), d]) for name in pn.names}
    assert np.isclose(nep["atm"], 3.92e-17, rtol=5e-3)
    for name in ("winb1", "block1", "block2"):
        assert np.isclose(nep[name], 1.0e-17, rtol=3e-2)
    assert np.isclose(nep["env"], 8.4e-18, rtol=1e-2)
    assert np.isclose(nep["cmb"], 4.0e-18, rtol=2e-2)
    assert np.isclose(nep["ba2ba"], 4.2e-18, rtol=2e-2)
    assert nep["ndf"] == 0          # emissivity 0
    pn = photon_noise(instruments[220])
    nep = {name: np.sqrt(pn.nep2[pn.component(name), d]) for name in pn.names}
    assert np.isclose(nep["atm"], 1.62e-16, rtol=5e-3)
    for name in ("winb1", "block1", "block2"):
        assert np.isclose(nep[name], 3.0e-17, rtol=3e-2)


@pytest.mark.parametrize("band, model", [(150, "head"), (220, "head"), (220, "paper")])
def test_subset_invariance(instruments, band, model):
    full = photon_noise(instruments[band], model=model)
    sel = np.array([991, 3, 500, 12, 0, 231])
    sub = photon_noise(instruments[band].subset(sel), model=model)
    assert np.array_equal(sub.nep2, full.nep2[:, sel])
    assert np.array_equal(sub.power, full.power[:, sel])


def test_bad_input(instruments):
    with pytest.raises(ValueError, match="model"):
        photon_nep(instruments[150], model="paper-era")
    with pytest.raises(ValueError, match="emissivity_atm"):
        photon_nep(instruments[150], np.nan)
