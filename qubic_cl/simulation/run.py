"""The end-to-end simulation of what QUBIC records.

From one :class:`~qubic_cl.config.SimulationConfig`: the pointing (random, repeat,
sweeping or a file), the sky (CMB with r and A_lens, thermal dust, optional synchrotron)
at every integration sub-frequency ν_j of each band, the TOD of each focal plane
d = Σ_j Δν_j 𝓗_{ν_j} m_j + n (one map per sub-frequency, H applied on the OpenCL device),
the noise (detector + photon, white or 1/f), coverage maps, and the "true"
reconstructed-band maps (plain mean of the sub-maps of each group).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import parallel
from ..config import SimulationConfig
from ..device import get_device, samples_per_item
from ..instrument.bands import SubBands
from ..instrument.instrument import QubicInstrument
from ..noise import noise_sigma, noise_tod
from ..operators.acquisition import polychromatic_acquisition
from ..pointing import Pointing
from ..scanning import nsamp_from_config, patch_summary, pointing_from_config, pointing_summary
from ..sky.model import band_sky, cmb_from_config, foreground_templates

__all__ = ["BandSimulation", "Simulation", "estimate", "run_simulation", "DETECTOR_CHUNK"]

#: detectors per kernel launch (progress granularity; bounds the device TOD buffer)
DETECTOR_CHUNK = 128


@dataclass
class BandSimulation:
    """Everything simulated for one physical band.

    tod : (ndet, nsamp) [W], signal + noise. sigma : (ndet,) white noise per sample [W]
    (the σ of N⁻¹). submaps : (nsub, 3, npix) input sky at each ν_j [µK_CMB].
    true_maps : (nrec, 3, npix) reconstructed-band "true" maps [µK_CMB].
    coverage : (npix,) Hᵀ1 of the lowest sub-frequency (I), normalised to max 1.
    """

    band: int
    instrument: QubicInstrument
    subbands: SubBands
    tod: np.ndarray
    sigma: np.ndarray
    submaps: np.ndarray
    true_maps: np.ndarray
    coverage: np.ndarray
    nevaluations: int


@dataclass
class Simulation:
    """A simulation in memory: its configuration, pointing and {band: BandSimulation}."""

    config: SimulationConfig
    pointing: Pointing
    bands: dict
    timings: dict = field(default_factory=dict)

    def tods(self) -> dict:
        """{band: (tod (ndet, nsamp) [W], sigma (ndet,) [W])}, the map-maker's input."""
        return {b: (r.tod, r.sigma) for b, r in self.bands.items()}

    def true_maps(self) -> dict:
        """{band: (nrec, 3, npix)} true band maps [µK_CMB]."""
        return {b: r.true_maps for b, r in self.bands.items()}

    def summary(self) -> dict:
        first = next(iter(self.bands.values()))
        return {"pointing": pointing_summary(self.pointing),
                "patch": patch_summary(first.coverage, self.config.mapmaking.coverage_cut)}


def estimate(cfg: SimulationConfig) -> dict:
    """Memory [bytes] and time [s] expected for the run, before allocating anything.

    Time is the number of peak evaluations over a nominal rate of 1.4e8/s per CPU
    compute unit in float32 (7e7/s in float64), measured with the benchmarks on PoCL;
    plus ~1 s per sky component and per band of host work at nside 256.
    """
    cfg.validate()
    nsamp = nsamp_from_config(cfg)
    npix = 12 * cfg.nside ** 2
    dtype = np.dtype(cfg.precision)
    item = dtype.itemsize
    nbands = len(cfg.bands.bands)
    nsub = cfg.bands.nsub
    evals = 0
    for band in cfg.bands.bands:
        inst = QubicInstrument.from_config(cfg, band)
        sb = SubBands.from_config(cfg, band)
        evals += nsamp * sum(int(inst.peaks(nu, cfg.nside).counts.sum()) for nu in sb.nu)
    dev = get_device()
    rate = (1.4e8 if item == 4 else 7e7) * dev.compute_units
    chunk = samples_per_item(dtype)
    nsamp_pad = -(-nsamp // chunk) * chunk
    mem = {
        "TOD (host, all bands)": nbands * cfg.instrument.ndet * nsamp * item,
        "sub-frequency maps (host, float64)": 2 * nbands * nsub * 3 * npix * 8,
        "maps on the device": nsub * npix * 4 * item,
        "TOD chunk on the device": min(DETECTOR_CHUNK, cfg.instrument.ndet) * nsamp_pad * item,
    }
    host_sky = (1 + cfg.sky.dust + cfg.sky.synchrotron) * (npix / 786432)
    return {"nsamp": nsamp, "evaluations": evals, "memory": mem,
            "memory_total": sum(mem.values()),
            "seconds": evals / rate + host_sky + nbands * nsub * npix / 786432 * 0.2,
            "rate": rate, "device": dev.name}


def run_simulation(cfg: SimulationConfig, progress: bool = True, log=print,
                   comm=None) -> Simulation:
    """Run the whole simulation (validated config) and return the in-memory result.

    comm : communicator (:mod:`qubic_cl.parallel`; default the current one). Under MPI
    each rank simulates its range of detectors (:func:`parallel.detector_range`): the
    TOD, σ and instrument of every band are this rank's; the coverage and the number of
    peak evaluations are summed over the ranks; the sky and the true maps are the same on
    every rank. The noise of a detector does not depend on the split (its streams are
    keyed by its packed index)."""
    from tqdm import tqdm

    cfg.validate()
    comm = parallel.current() if comm is None else comm
    progress = progress and comm.is_root
    log = parallel.root_log(log, comm)
    dtype = np.dtype(cfg.precision)
    timings = {}
    t = time.perf_counter()
    pointing = pointing_from_config(cfg)
    timings["pointing"] = time.perf_counter() - t

    t = time.perf_counter()
    cmb = cmb_from_config(cfg)
    templates = foreground_templates(cfg)
    timings["sky"] = time.perf_counter() - t

    bands = {}
    for band in cfg.bands.bands:
        t = time.perf_counter()
        inst = QubicInstrument.from_config(cfg, band)
        if comm.size > 1:
            inst = inst.subset(parallel.detector_range(cfg, band, comm))
        sb = SubBands.from_config(cfg, band)
        submaps, true_maps = band_sky(cfg, sb, cmb, templates)
        timings["sky"] += time.perf_counter() - t

        t = time.perf_counter()
        tod = np.empty((inst.ndet, pointing.nsamp), dtype)
        maps_dev = cov = None
        nev = 0
        chunks = range(0, inst.ndet, DETECTOR_CHUNK)
        bar = tqdm(total=inst.ndet, desc=f"H {band} GHz", unit="det", disable=not progress,
                   leave=False)
        for d0 in chunks:
            sub = inst.subset(slice(d0, min(d0 + DETECTOR_CHUNK, inst.ndet)))
            H = polychromatic_acquisition(sub, pointing, cfg.nside, sb,
                                          per_subfrequency_maps=True, dtype=dtype)
            if maps_dev is None:
                maps_dev = H.maps_to_device(submaps)
            tod[d0:d0 + sub.ndet] = H.forward_device(maps_dev).get()[:, :pointing.nsamp]
            c = H.coverage()
            cov = c if cov is None else cov + c
            nev += H.nevaluations
            bar.update(sub.ndet)
        bar.close()
        if comm.size > 1:
            cov = comm.sum(cov)
            nev = comm.sum_int(nev)
        timings[f"H {band}"] = time.perf_counter() - t

        t = time.perf_counter()
        n = cfg.noise
        nep = n.detector_nep if n.detector else 0.0
        T_eff = n.effective_duration or None
        sigma = noise_sigma(inst, pointing.nsamp, pointing.period, T_eff, n.photon, nep)
        if n.enabled:
            tod += noise_tod(inst, pointing.nsamp, pointing.period, n.seed, T_eff, n.photon,
                             nep, n.fknee, n.fslope, dtype=dtype)
        timings[f"noise {band}"] = time.perf_counter() - t
        bands[band] = BandSimulation(band, inst, sb, tod, sigma, submaps, true_maps,
                                     cov / cov.max(), nev)
        log(f"  {band} GHz: {cfg.instrument.ndet} detectors x {pointing.nsamp} samples, "
            f"nsub {sb.nsub}, {nev:.3g} peak evaluations in {timings[f'H {band}']:.1f} s")
    return Simulation(cfg, pointing, bands, timings)
