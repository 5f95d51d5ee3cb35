"""Monte-Carlo noise realisations through simulate + reconstruct (paper section 3.3).

Realisation k is a noise-only simulation (no CMB, no foregrounds) with its own noise and
Planck-noise seeds derived from (config seed, k) by ``numpy.random.SeedSequence``, so
realisations are independent and reproducible whatever order or subset is computed.
Each finished realisation is written atomically to ``<out>/noise_<k>.npz``; a killed
run continues where it stopped and never recomputes a finished realisation.

File content: ``maps`` (nrec, 3, npix) float32 [µK_CMB] (the noise maps = residuals,
0 outside the unknowns), ``seenpix`` (npix,) bool, ``nus`` (nrec,) [Hz], ``fwhm``
(nrec,) [rad], ``seed_noise``, ``seed_planck``, ``niter``, ``converged``.
"""
from __future__ import annotations

import copy
from pathlib import Path

import numpy as np

__all__ = ["realization_seeds", "noise_config", "run_noise_realizations",
           "load_realizations"]


def realization_seeds(seed: int, k: int) -> tuple:
    """(noise seed, Planck seed) of realisation k: independent streams of SeedSequence."""
    s = np.random.SeedSequence([int(seed), int(k)]).generate_state(2)
    return int(s[0]), int(s[1])


def noise_config(cfg, k: int):
    """The configuration of noise realisation k: no sky signal, keyed seeds."""
    c = copy.deepcopy(cfg)
    c.sky.cmb = c.sky.dust = c.sky.synchrotron = False
    c.noise.enabled = True
    c.mapmaking.bandpass_correction = False
    c.noise.seed, c.mapmaking.seed_planck = realization_seeds(cfg.noise.seed, k)
    return c.validate()


def run_noise_realizations(cfg, nreal: int, out, progress: bool = True, log=print) -> list:
    """Compute the missing realisations 0..nreal-1 into ``out``; returns all their paths."""
    from tqdm import tqdm

    from ..io import save_npz
    from ..mapmaking.pipeline import reconstruct
    from ..simulation import run_simulation
    if not isinstance(nreal, int) or nreal < 1:
        raise ValueError(f"nreal: must be an integer >= 1 (got {nreal!r})")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"noise_{k:04d}.npz" for k in range(nreal)]
    todo = [k for k, p in enumerate(paths) if not p.is_file()]
    if len(todo) < nreal:
        log(f"  {nreal - len(todo)} of {nreal} noise realisations already done in {out}")
    npix = 12 * cfg.nside ** 2
    for k in tqdm(todo, desc="noise realisations", unit="real", disable=not progress):
        c = noise_config(cfg, k)
        sim = run_simulation(c, progress=False, log=lambda *a: None)
        tods = {b: (r.tod, r.sigma) for b, r in sim.bands.items()}
        zero = {b: np.zeros((c.bands.nrec, 3, npix)) for b in sim.bands}
        rec = reconstruct(c, sim.pointing, tods, zero, progress=False, log=lambda *a: None)
        save_npz(paths[k], maps=rec.maps.astype(np.float32), seenpix=rec.seenpix,
                 nus=rec.nus, fwhm=rec.fwhm, seed_noise=c.noise.seed,
                 seed_planck=c.mapmaking.seed_planck, niter=rec.niter,
                 converged=rec.converged)
    return paths


def load_realizations(paths) -> dict:
    """Stack realisation files: maps (nreal, nrec, 3, npix), seenpix, nus, fwhm, and
    seed_planck (nreal,) (the external data's noise seed of each realisation)."""
    paths = list(paths)
    if not paths:
        raise ValueError("paths: no realisation files")
    maps, seeds = [], []
    for p in paths:
        with np.load(p) as f:
            maps.append(f["maps"])
            seeds.append(int(f["seed_planck"]))
            seen, nus, fwhm = f["seenpix"], f["nus"], f["fwhm"]
    return dict(maps=np.array(maps), seenpix=seen, nus=nus, fwhm=fwhm,
                seed_planck=np.array(seeds))
