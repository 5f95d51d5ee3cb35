"""The ``patch`` estimator (QUBIC alone, unknowns on the patch only, the outside ignored):
exact when the sky outside the patch is empty, biased by the edge effect otherwise,
which the external data of the ``generic`` estimator remove."""
import numpy as np
import pytest

from qubic_cl.config import SimulationConfig
from qubic_cl.instrument.bands import SubBands
from qubic_cl.instrument.instrument import QubicInstrument
from qubic_cl.mapmaking.pipeline import reconstruct
from qubic_cl.operators.acquisition import polychromatic_acquisition
from qubic_cl.scanning import pointing_from_config

pytestmark = pytest.mark.slow


def _setup():
    """A float64 single-band configuration with nrec = nsub (the reconstruction model is
    then the simulation's), its H, pointing and patch."""
    cfg = SimulationConfig(nside=16, precision="float64")
    cfg.bands.bands, cfg.bands.nsub, cfg.bands.nrec = [150], 2, 2
    cfg.instrument.ndet, cfg.pointing.npointings = 60, 300
    cfg.noise.enabled = cfg.mapmaking.planck_noise = False
    cfg.mapmaking.bandpass_correction = False
    cfg.mapmaking.tol, cfg.mapmaking.maxiter = 1e-11, 1000
    cfg.validate()
    pointing = pointing_from_config(cfg)
    inst = QubicInstrument.from_config(cfg, 150)
    H = polychromatic_acquisition(inst, pointing, cfg.nside, SubBands.from_config(cfg, 150),
                                  dtype=np.float64)
    cov = H.coverage()
    seenpix = cov / cov.max() > cfg.mapmaking.coverage_cut
    return cfg, pointing, H, seenpix


def _solve(cfg, pointing, H, sky, estimator):
    cfg.mapmaking.estimator = estimator
    sigma = np.full(H.ndet, 1e-17)
    return reconstruct(cfg, pointing, {150: (H(sky), sigma)}, {150: sky}, progress=False,
                       log=lambda *a: None)


def _error(rec, sky):
    sp = rec.seenpix
    return np.sqrt(((rec.maps - sky)[..., sp] ** 2).mean()) / np.sqrt((sky[..., sp] ** 2).mean())


def test_patch_estimator_exact_for_a_sky_inside_the_patch():
    """Unknowns = the patch; with no sky outside it the data are in the model's range and
    the noiseless maps are recovered to the solver tolerance."""
    cfg, pointing, H, seenpix = _setup()
    sky = np.random.default_rng(1).normal(size=H.shapein) * seenpix
    rec = _solve(cfg, pointing, H, sky, "patch")
    assert rec.converged
    assert np.array_equal(rec.unknown, seenpix)
    assert np.array_equal(rec.seenpix, seenpix)
    assert np.all(rec.maps[..., ~seenpix] == 0)
    assert _error(rec, sky) < 1e-6


def test_patch_estimator_shows_the_edge_effect():
    """A sky that fills the sphere: peaks falling outside the patch alias the outside sky
    into it with the patch estimator; the generic estimator, with noiseless external data
    outside the patch, recovers the patch at least 100x better."""
    cfg, pointing, H, seenpix = _setup()
    sky = np.random.default_rng(2).normal(size=H.shapein)
    patch = _solve(cfg, pointing, H, sky, "patch")
    generic = _solve(cfg, pointing, H, sky, "generic")
    assert patch.converged and generic.converged
    assert _error(patch, sky) > 0.05
    assert _error(generic, sky) * 100 < _error(patch, sky)
