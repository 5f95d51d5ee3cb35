"""The end-to-end simulation of what QUBIC records (spec 3.4, 4.2, 4.5, 5).

From one :class:`~qubic_cl.config.SimulationConfig`: the pointing (random, repeat,
sweeping or a file), the sky (CMB with r and A_lens, thermal dust, optional synchrotron)
at every integration sub-frequency ν_j of each band, the TOD of each focal plane
d = Σ_j Δν_j 𝓗_{ν_j} m_j + n (one map per sub-frequency, H applied on the OpenCL device),
the noise (detector + photon, white or 1/f), coverage maps, and the "true"
reconstructed-band maps (plain mean of the sub-maps of each group, decision 6).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .config import SimulationConfig
from .device import get_device
from .instrument import beams
from .instrument.bands import SubBands, sub_bands
from .instrument.instrument import QubicInstrument
from .noise import noise_sigma, noise_tod
from .operators.acquisition import NB, polychromatic_acquisition
from .pointing import Pointing
from .scanning import patch_summary, pointing_summary, repeat_pointing, sweeping_pointing
from .sky import (band_maps, beta_map, cmb_map, dust_maps, dust_template, read_template,
                  subfrequency_maps, sync_maps, sync_template)

__all__ = ["BandSimulation", "Simulation", "foreground_templates", "make_pointing",
           "make_instrument", "make_subbands", "estimate", "run_simulation", "DETECTOR_CHUNK"]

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
    config: SimulationConfig
    pointing: Pointing
    bands: dict
    timings: dict = field(default_factory=dict)

    def summary(self) -> dict:
        first = next(iter(self.bands.values()))
        return {"pointing": pointing_summary(self.pointing),
                "patch": patch_summary(first.coverage, 0.2)}


def make_pointing(cfg: SimulationConfig) -> Pointing:
    """The pointing of the configuration's strategy (spec 3.4)."""
    p = cfg.pointing
    common = dict(date_obs=p.date_obs, period=p.period)
    if p.strategy == "random":
        return Pointing.random(p.npointings, seed=p.seed, center=tuple(p.center),
                               dtheta=p.dtheta, hwp_stepsize=p.hwp_stepsize, **common)
    if p.strategy == "repeat":
        return repeat_pointing(p.npointings, p.nhwp_angles, seed=p.seed, center=tuple(p.center),
                               dtheta=p.dtheta, **common)
    if p.strategy == "sweeping":
        return sweeping_pointing(tuple(p.center), p.duration, angspeed=p.angspeed,
                                 delta_az=p.delta_az,
                                 nsweeps_per_elevation=p.nsweeps_per_elevation,
                                 angspeed_psi=p.angspeed_psi, maxpsi=p.maxpsi,
                                 hwp_stepsize=p.hwp_stepsize, random_hwp=p.random_hwp,
                                 seed=p.seed, **common)
    from .pointing_io import load_pointing
    return load_pointing(p.file)


def nsamp_of(cfg: SimulationConfig) -> int:
    """Number of samples the pointing will have, without building it."""
    p = cfg.pointing
    if p.strategy == "random":
        return p.npointings
    if p.strategy == "repeat":
        return (p.npointings // p.nhwp_angles) * p.nhwp_angles
    if p.strategy == "sweeping":
        return int(np.ceil(p.duration * 3600 / p.period))
    import h5py
    with h5py.File(p.file, "r") as f:
        return int(f["azimuth"].shape[0])


def make_instrument(cfg: SimulationConfig, band: int) -> QubicInstrument:
    i = cfg.instrument
    return QubicInstrument(band, i.kmax, i.fraction, detectors=slice(0, i.ndet))


def make_subbands(cfg: SimulationConfig, band: int) -> SubBands:
    b = cfg.bands
    return sub_bands(band, b.nsub, b.nrec, b.rule)


def foreground_templates(cfg: SimulationConfig):
    """(dust template (3, npix) or None, β_d (scalar or (npix,)), synchrotron template or
    None) of the configuration's sky model [µK_CMB at 353 / 23 GHz]."""
    s, nside = cfg.sky, cfg.nside
    dust = beta = sync = None
    if s.dust:
        dust = (read_template(s.dust_template, nside) if s.dust_template else
                dust_template(nside, seed=s.seed_dust, A_d=s.A_d, alpha_d=s.alpha_d))
        beta = (beta_map(nside, seed=s.seed_beta, mean=s.beta_d, std=s.beta_d_std)
                if s.beta_d_std > 0 else s.beta_d)
    if s.synchrotron:
        sync = sync_template(nside, seed=s.seed_sync, A_s=s.A_s, alpha_s=s.alpha_s)
    return dust, beta, sync


def band_sky(cfg: SimulationConfig, sb: SubBands, cmb, templates):
    """(nsub, 3, npix) sub-frequency maps and (nrec, 3, npix) true band maps [µK_CMB]."""
    dust_t, beta, sync_t = templates
    s = cfg.sky
    dust = dust_maps(sb.nu, dust_t, beta, s.T_d) if dust_t is not None else None
    sync = sync_maps(sb.nu, sync_t, s.beta_s) if sync_t is not None else None
    fwhm = beams.peak_fwhm(sb.nu) if s.smoothing else None
    submaps = subfrequency_maps(sb, cmb, dust=dust, sync=sync, fwhm=fwhm)
    return submaps, band_maps(submaps, sb)


def estimate(cfg: SimulationConfig) -> dict:
    """Memory [bytes] and time [s] expected for the run, before allocating anything.

    Time is the number of peak evaluations over a nominal rate of 1.4e8/s per CPU
    compute unit in float32 (7e7/s in float64), measured with the benchmarks on PoCL;
    plus ~1 s per sky component and per band of host work at nside 256.
    """
    cfg.validate()
    nsamp = nsamp_of(cfg)
    npix = 12 * cfg.nside ** 2
    item = 4 if cfg.precision == "float32" else 8
    nbands = len(cfg.bands.bands)
    nsub = cfg.bands.nsub
    evals = 0
    for band in cfg.bands.bands:
        inst = make_instrument(cfg, band)
        sb = make_subbands(cfg, band)
        evals += nsamp * sum(int(inst.peaks(nu, cfg.nside).counts.sum()) for nu in sb.nu)
    dev = get_device()
    rate = (1.4e8 if item == 4 else 7e7) * dev.compute_units
    vw = 16 if item == 4 else 8
    nsamp_pad = -(-nsamp // (vw * NB)) * (vw * NB)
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
            "device": dev.name}


def run_simulation(cfg: SimulationConfig, progress: bool = True, log=print) -> Simulation:
    """Run the whole simulation (validated config) and return the in-memory result."""
    from tqdm import tqdm

    cfg.validate()
    dtype = np.dtype(cfg.precision)
    timings = {}
    t = time.perf_counter()
    pointing = make_pointing(cfg)
    timings["pointing"] = time.perf_counter() - t

    t = time.perf_counter()
    s = cfg.sky
    npix = 12 * cfg.nside ** 2
    cmb = cmb_map(cfg.nside, s.r, s.A_lens, seed=s.seed_cmb) if s.cmb else np.zeros((3, npix))
    templates = foreground_templates(cfg)
    timings["sky"] = time.perf_counter() - t

    bands = {}
    for band in cfg.bands.bands:
        t = time.perf_counter()
        inst = make_instrument(cfg, band)
        sb = make_subbands(cfg, band)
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
        log(f"  {band} GHz: {inst.ndet} detectors x {pointing.nsamp} samples, "
            f"nsub {sb.nsub}, {nev:.3g} peak evaluations in {timings[f'H {band}']:.1f} s")
    return Simulation(cfg, pointing, bands, timings)


def output_files(cfg: SimulationConfig, out) -> list:
    """The files :func:`write_simulation` writes into the folder ``out``."""
    from pathlib import Path
    out = Path(out)
    files = [out / "config.toml", out / "pointing.h5", out / "tod.h5", out / "summary.json"]
    for b in cfg.bands.bands:
        files += [out / f"submaps_{b}.fits", out / f"true_maps_{b}.fits",
                  out / f"coverage_{b}.fits"]
    return files


def _columns(nus):
    return [f"{s}_{nu / 1e9:.4f}GHz" for nu in nus for s in "IQU"]


def write_simulation(sim: Simulation, out) -> list:
    """Write every product of ``sim`` into ``out`` (atomically, file by file)."""
    import json
    from pathlib import Path

    from . import __version__
    from . import io
    from .pointing_io import save_pointing
    out = Path(out)
    cfg = sim.config
    written = [io.save_text(out / "config.toml", cfg.to_toml()),
               save_pointing(out / "pointing.h5", sim.pointing)]
    tod = {}
    for b, r in sim.bands.items():
        sb, inst = r.subbands, r.instrument
        tod[b] = dict(tod=r.tod, sigma=r.sigma, detector_index=inst.detectors.index,
                      nu=sb.nu, dnu=sb.dnu, nu_rec=sb.nu_rec,
                      attrs=dict(band=b, nsub=sb.nsub, nrec=sb.nrec, rule=sb.rule,
                                 kmax=inst.kmax, fraction=inst.fraction, nside=cfg.nside,
                                 period=sim.pointing.period))
    written.append(io.save_tod(out / "tod.h5", tod))
    for b, r in sim.bands.items():
        sb = r.subbands
        written.append(io.save_map(out / f"submaps_{b}.fits", r.submaps.reshape(-1, r.submaps.shape[-1]),
                                   column_names=_columns(sb.nu), column_units="uK_CMB"))
        written.append(io.save_map(out / f"true_maps_{b}.fits",
                                   r.true_maps.reshape(-1, r.true_maps.shape[-1]),
                                   column_names=_columns(sb.nu_rec), column_units="uK_CMB"))
        written.append(io.save_map(out / f"coverage_{b}.fits", r.coverage))
    summary = dict(version=__version__, device=get_device().name, timings=sim.timings,
                   nsamp=sim.pointing.nsamp,
                   evaluations={str(b): r.nevaluations for b, r in sim.bands.items()},
                   **{k: _jsonable(v) for k, v in sim.summary().items()})
    written.append(io.save_text(out / "summary.json", json.dumps(summary, indent=2)))
    return written


def _jsonable(v):
    if isinstance(v, dict):
        return {k: _jsonable(x) for k, x in v.items()}
    if isinstance(v, (tuple, list, np.ndarray)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return v.item()
    return v
