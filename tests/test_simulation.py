"""The simulation pipeline: the TOD is H of the sub-frequency sky plus the noise model."""
import numpy as np

from qubic_cl.config import SimulationConfig
from qubic_cl.noise import noise_tod
from qubic_cl.operators.acquisition import polychromatic_acquisition
from qubic_cl.scanning import pointing_from_config
from qubic_cl.simulation import estimate, run_simulation


def small_config(**noise):
    cfg = SimulationConfig(nside=32, precision="float64")
    cfg.pointing.npointings = 50
    cfg.bands.nsub = 4
    cfg.bands.nrec = 2
    cfg.instrument.ndet = 300        # > one detector chunk
    for k, v in noise.items():
        setattr(cfg.noise, k, v)
    return cfg


def test_noiseless_tod_is_h_of_submaps():
    cfg = small_config(enabled=False)
    sim = run_simulation(cfg, progress=False, log=lambda *a: None)
    p = pointing_from_config(cfg)
    for r in sim.bands.values():
        H = polychromatic_acquisition(r.instrument, p, cfg.nside, r.subbands,
                                      per_subfrequency_maps=True, dtype=np.float64)
        ref = H(r.submaps)
        assert np.allclose(r.tod, ref, rtol=1e-12, atol=1e-12 * np.abs(ref).max())
        assert np.allclose(r.true_maps, r.submaps.reshape(2, 2, 3, -1).mean(axis=1))
        assert r.coverage.max() == 1.0


def test_noise_is_the_noise_model():
    cfg = small_config(enabled=True, fknee=0.1)
    quiet = small_config(enabled=False)
    a = run_simulation(cfg, progress=False, log=lambda *a: None)
    b = run_simulation(quiet, progress=False, log=lambda *a: None)
    for band in a.bands:
        r = a.bands[band]
        n = noise_tod(r.instrument, 50, 1.0, cfg.noise.seed, 3.0, True, 4.7e-17, 0.1, 1.0)
        assert np.allclose(a.bands[band].tod - b.bands[band].tod, n, rtol=1e-10,
                           atol=1e-10 * np.abs(n).max())


def test_estimate_counts_evaluations():
    cfg = small_config()
    est = estimate(cfg)
    sim = run_simulation(cfg, progress=False, log=lambda *a: None)
    assert est["evaluations"] == sum(r.nevaluations for r in sim.bands.values())
    assert est["nsamp"] == 50 and est["memory_total"] > 0


def test_measured_rate_times_the_configurations_operator():
    """measure_rate times the first band's H at its central sub-frequency over the first
    samples of the configuration's pointing: its evaluation count is that operator's,
    and the rates are finite and positive (no timing is asserted)."""
    from qubic_cl.instrument.bands import SubBands
    from qubic_cl.instrument.instrument import QubicInstrument
    from qubic_cl.simulation.throughput import measure_rate
    cfg = small_config()
    r = measure_rate(cfg, evaluations=1e9, repeat=1)
    assert r["nsamp"] == 50                                  # all the pointing has
    inst = QubicInstrument.from_config(cfg, cfg.bands.bands[0])
    sb = SubBands.from_config(cfg, cfg.bands.bands[0])
    per_sample = int(inst.peaks(sb.nu[len(sb.nu) // 2], cfg.nside).counts.sum())
    assert r["evaluations"] == 50 * per_sample
    assert np.isfinite(r["H"]) and r["H"] > 0 and np.isfinite(r["HT"]) and r["HT"] > 0
    assert measure_rate(cfg, evaluations=1.0, repeat=1)["nsamp"] == 50   # at least 99
