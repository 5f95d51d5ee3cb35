"""Analysis-stage throughput: one full set of BB cross-spectra with and without cached
NaMaster workspaces, and the emcee sampling rate of the likelihood.

Default: nside 256, 6 maps (nrec 4 QUBIC maps at 140, 160, 205, 235 GHz with FWHM
0.39268° × 150 GHz / ν, plus Planck 143 and 217 GHz, FWHM 7.22′ and 4.90′) → 21 spectra
(i ≤ j). Each map: one CMB realisation (r = 0, lensing) smoothed by the map's beam +
white noise (QUBIC: ``--depth`` µK·arcmin in Q, U; Planck: ``PLANCK`` depths). Mask: a
disc of radius ``--radius`` (17°) around the QUBIC patch centre (l, b) = (316.45°,
−58.76°), C1 apodisation ``--aposize`` (10°); bins of Δℓ = 30 up to 2 nside, ℓ_eff ≥ 40.

    .venv/bin/python benchmarks/analysis.py [--nside 256] [--nsteps 2000] [--nwalkers 32]
                                            [--cache-dir DIR] [--skip-spectra]
                                            [--skip-mcmc]

Cross-spectra cases (each one ``CrossSpectra.compute`` of all 21 pairs):

* cold   — fresh object, empty cache dir: every coupling workspace is computed (and
  written to the cache dir);
* warm   — the same object, another noise realisation: workspaces from memory;
* cached — a new object on the same cache dir: workspaces read from disk.

Columns: workspaces computed / loaded from disk / memory hits (``cs.stats``), NaMaster
fields built, wall seconds (total and per pair) and process CPU seconds (all threads),
the wall time split into obtaining workspaces, smoothing maps (relative-beam
equalisation), building the map fields (purified spin-2 SHTs, outside the workspaces),
``compute_coupled_cell`` ("Cl") and the rest (decoupling, bookkeeping); peak RSS after
the case. With 2 cores, CPU ≈ 2 × wall when the process had both; CPU ≈ wall means
another process held a core, and the CPU columns are then the ones to compare.

MCMC: ``likelihood.sample`` (emcee stretch move, vectorised) with r, A_d, α_d free on the
``SkyModel`` of the 6 frequencies and the kept bins' ℓ_eff, a Knox covariance
(``sample_variance_covariance`` of fiducial signal + white-noise bias on the autos,
f_sky = effective f_sky of the mask), data = fiducial model + one Gaussian draw. One row
in this process (BLAS threads as the environment sets them), one in a child process with
``OPENBLAS_NUM_THREADS=1``: the χ² is a (nwalkers/2 × n) @ (n × n) product per call, and
threaded OpenBLAS on it is ~10× slower when the cores are shared.

Duration on the 2-core development machine with both cores free: ~5.5 min at the
defaults (maps ~10 s, cold ~125 s, warm and cached ~55 s each, MCMC ~5-30 s); ``--nside
128`` takes ~45 s.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import subprocess
import sys
import tempfile
import time
import types
from pathlib import Path

import healpy as hp
import numpy as np
from _util import peak_rss

from qubic_cl.analysis import spectra as spectra_mod
from qubic_cl.analysis.covmat import sample_variance_covariance
from qubic_cl.analysis.likelihood import sample
from qubic_cl.analysis.model import SkyModel
from qubic_cl.analysis.spectra import (
    Binning,
    CrossSpectra,
    effective_fsky,
    make_mask,
    upper_triangle,
)
from qubic_cl.instrument.planck import PLANCK, planck_sigma
from qubic_cl.sky.cmb import cmb_map

QUBIC_NUS = (140.0, 160.0, 205.0, 235.0)        # GHz, nrec 4 over the two bands
QUBIC_FWHM_150 = 0.39268                         # deg at 150 GHz, scales as 1/ν
PLANCK_CHANNELS = (143, 217)
PATCH_CENTRE = (316.45, -58.76)                  # galactic (l, b) [deg]

CLOCK = {"workspace": 0.0, "smooth": 0.0, "field": 0.0, "cl": 0.0}
COUNT = {"smooth": 0}
_IN_WORKSPACE = [False]


class TimedCrossSpectra(CrossSpectra):
    """CrossSpectra with the time spent obtaining workspaces and smoothing maps clocked."""

    def workspace(self, beam1, beam2=None):
        t = time.perf_counter()
        _IN_WORKSPACE[0] = True
        try:
            return super().workspace(beam1, beam2)
        finally:
            _IN_WORKSPACE[0] = False
            CLOCK["workspace"] += time.perf_counter() - t

    def _smooth(self, m, fwhm_deg):
        t = time.perf_counter()
        out = super()._smooth(m, fwhm_deg)
        CLOCK["smooth"] += time.perf_counter() - t
        COUNT["smooth"] += fwhm_deg != 0
        return out


def instrument():
    """Clock the map fields (NmtField built outside ``workspace``) and the coupled C_ℓ of
    the spectra module: its ``nmt`` global is replaced by a namespace whose NmtField and
    compute_coupled_cell are timed (pymaster itself is not modified)."""
    nmt = spectra_mod.nmt

    def field(*a, **k):
        t = time.perf_counter()
        out = nmt.NmtField(*a, **k)
        if not _IN_WORKSPACE[0]:
            CLOCK["field"] += time.perf_counter() - t
        return out

    def coupled(*a, **k):
        t = time.perf_counter()
        out = nmt.compute_coupled_cell(*a, **k)
        CLOCK["cl"] += time.perf_counter() - t
        return out

    proxy = types.SimpleNamespace(**{k: getattr(nmt, k) for k in dir(nmt)
                                     if not k.startswith("__")})
    proxy.NmtField, proxy.compute_coupled_cell = field, coupled
    spectra_mod.nmt = proxy


def patch_mask(nside, radius_deg, aposize_deg):
    seen = np.zeros(hp.nside2npix(nside), bool)
    seen[hp.query_disc(nside, hp.ang2vec(*PATCH_CENTRE, lonlat=True),
                       np.radians(radius_deg))] = True
    return make_mask(seen, aposize_deg=aposize_deg, apotype="C1")


def noise_maps(sigmas, npix, seed):
    """(nmaps, 3, npix) white noise, sigmas (nmaps, 3) [µK per pixel]."""
    rng = np.random.default_rng(seed)
    return rng.standard_normal((len(sigmas), 3, npix)) * np.asarray(sigmas)[:, :, None]


def noise_dell(depth_p, fwhm_deg, ell):
    """White-noise BB D_ℓ [µK²] of a map with polarisation depth [µK·arcmin], deconvolved
    by its beam, at ℓ (the noise bias of the auto-spectrum)."""
    nl = np.radians(depth_p / 60.0) ** 2
    bl2 = np.exp(-ell * (ell + 1) * (np.radians(fwhm_deg) / np.sqrt(8 * np.log(2))) ** 2)
    return nl / bl2 * ell * (ell + 1) / (2 * np.pi)


def spectra_row(name, cs, seconds, cpu, npairs):
    s = cs.stats
    other = seconds - sum(CLOCK.values())
    return (f"| {name:<6} | {s.computed:>8} | {s.loaded:>6} | {s.memory_hits:>6} | "
            f"{s.fields:>6} | {seconds:>7.2f} | {cpu:>7.2f} | {seconds / npairs:>6.3f} | "
            f"{CLOCK['workspace']:>10.2f} | {CLOCK['smooth']:>6.2f} | {CLOCK['field']:>6.2f} | "
            f"{CLOCK['cl']:>6.2f} | {other:>5.2f} | {peak_rss() / 2**30:>7.2f} |")


def setup(args):
    """The maps' geometry: mask, binning, beams [deg], frequencies [Hz], Q/U depths
    [µK·arcmin] and per-pixel noise σ (I, Q, U) [µK]."""
    nside = args.nside
    g = types.SimpleNamespace(nside=nside)
    g.mask = patch_mask(nside, args.radius, args.aposize)
    g.binning = Binning(nside)
    g.fwhm = [QUBIC_FWHM_150 * 150.0 / nu for nu in QUBIC_NUS] + \
        [PLANCK[ch][2] / 60.0 for ch in PLANCK_CHANNELS]
    g.nus = np.array(list(QUBIC_NUS) + list(PLANCK_CHANNELS), float) * 1e9
    g.depth_p = [args.depth] * len(QUBIC_NUS) + [PLANCK[ch][1] for ch in PLANCK_CHANNELS]
    pix_arcmin = hp.nside2resol(nside, arcmin=True)
    g.sigmas = [np.array([d / np.sqrt(2), d, d]) / pix_arcmin for d in g.depth_p[:4]]
    g.sigmas += [planck_sigma(ch, nside) for ch in PLANCK_CHANNELS]
    return g


def run_spectra(args, g, cache_dir):
    nside, mask, binning, fwhm, nus, sigmas = g.nside, g.mask, g.binning, g.fwhm, g.nus, g.sigmas
    npix = hp.nside2npix(nside)
    t = time.perf_counter()
    cmb = cmb_map(nside, seed=args.seed)
    sky = np.stack([hp.smoothing(cmb, fwhm=np.radians(f), pol=True, lmax=3 * nside - 1)
                    for f in fwhm])
    maps1 = sky + noise_maps(sigmas, npix, args.seed + 1)
    maps2 = sky + noise_maps(sigmas, npix, args.seed + 2)
    t_sky = time.perf_counter() - t

    nmaps = len(fwhm)
    probe = CrossSpectra(mask, binning, fwhm)
    beams = {round(probe.pair_kernels(i, j)[2], 12) for i, j in probe.pairs}
    npairs = len(probe.pairs)
    print(f"nside {nside}, {nmaps} maps ({', '.join(f'{n / 1e9:.0f}' for n in nus)} GHz; "
          f"FWHM {', '.join(f'{f * 60:.1f}' for f in fwhm)} arcmin), {npairs} pairs, "
          f"{binning.nbins} bins (l_eff {binning.ell_eff[0]:.1f}..{binning.ell_eff[-1]:.1f}, "
          f"lmax {binning.lmax}, field lmax {3 * nside - 1})")
    print(f"mask: disc {args.radius} deg at (l, b) = {PATCH_CENTRE}, C1 {args.aposize} deg, "
          f"effective fsky {effective_fsky(mask):.4f}; distinct workspaces (relative "
          f"beams) needed: {len(beams)}; maps made in {t_sky:.1f} s")
    print(f"cache dir: {cache_dir}; load average at start {os.getloadavg()[0]:.2f} "
          f"on {os.cpu_count()} CPUs\n")

    head = (f"| {'case':<6} | {'computed':>8} | {'loaded':>6} | {'memory':>6} | "
            f"{'fields':>6} | {'s':>7} | {'CPU s':>7} | {'s/pair':>6} | {'workspaces':>10} | "
            f"{'smooth':>6} | {'fields':>6} | {'Cl':>6} | {'other':>5} | {'RSS GiB':>7} |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|", flush=True)
    def timed(cs, maps):
        before = dict(cs.stats.__dict__)
        for k in CLOCK:
            CLOCK[k] = 0.0
        COUNT["smooth"] = 0
        t, tc = time.perf_counter(), time.process_time()
        D = cs.compute(maps)
        sec, cpu = time.perf_counter() - t, time.process_time() - tc
        # per-case counts (stats accumulate on the object)
        st = types.SimpleNamespace(**{k: v - before[k] for k, v in cs.stats.__dict__.items()})
        print(spectra_row(name, types.SimpleNamespace(stats=st), sec, cpu, npairs), flush=True)
        return dict(s=sec, cpu=cpu, D=D, stats=st, clock=dict(CLOCK), nsmooth=COUNT["smooth"])

    res = {}
    cs = TimedCrossSpectra(mask, binning, fwhm, cache_dir=cache_dir)
    for name, maps in (("cold", maps1), ("warm", maps2)):
        res[name] = timed(cs, maps)
    del cs                                     # free its in-memory workspaces
    name = "cached"
    res[name] = timed(TimedCrossSpectra(mask, binning, fwhm, cache_dir=cache_dir), maps2)

    size = sum(p.stat().st_size for p in Path(cache_dir).glob("nmtws_*.fits"))
    D_w, D_c = res["warm"]["D"], res["cached"]["D"]
    diff = np.max(np.abs(D_c - D_w)) / np.max(np.abs(D_w))
    c, w, k = res["cold"], res["warm"], res["cached"]
    print(f"\ncold / cached = {c['s'] / k['s']:.2f} (CPU {c['cpu'] / k['cpu']:.2f}), "
          f"cold / warm = {c['s'] / w['s']:.2f} (CPU {c['cpu'] / w['cpu']:.2f}); "
          f"cached vs warm spectra (same maps): max |diff| / max |D| = {diff:.1e}")
    print(f"unit costs: workspace computed {c['clock']['workspace'] / c['stats'].computed:.2f} "
          f"s, loaded {k['clock']['workspace'] / max(k['stats'].loaded, 1):.3f} s "
          f"({size / 2**20 / max(k['stats'].loaded, 1):.0f} MiB each, {size / 2**20:.0f} MiB "
          f"on disk); purified spin-2 field {w['clock']['field'] / w['stats'].fields:.2f} s "
          f"(x {w['stats'].fields}); beam-equalising smoothing "
          f"{w['clock']['smooth'] / max(w['nsmooth'], 1):.2f} s (x {w['nsmooth']})")


def blas_threads() -> str:
    """The BLAS thread count this process runs with (from the environment)."""
    for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        if os.environ.get(k):
            return os.environ[k]
    return f"{os.cpu_count()} (default)"


def mcmc_problem(g):
    """SkyModel, Knox covariance, data (fiducial + one Gaussian draw) and parameters."""
    model = SkyModel(g.nus, g.binning.ell_eff)
    fid = {"r": 0.0, "A_d": 4.4, "alpha_d": -0.6}
    signal = model(fid)                                              # (nspec, nbins)
    n = len(g.nus)
    full = np.zeros((n, n, g.binning.nbins))
    i, j = np.triu_indices(n)
    full[i, j] = signal
    full[j, i] = signal
    for k in range(n):                                               # noise bias on autos
        full[k, k] += noise_dell(g.depth_p[k], g.fwhm[k], g.binning.ell_eff)
    cov = sample_variance_covariance(upper_triangle(full), g.binning.ell_eff, g.binning.nlb,
                                     effective_fsky(g.mask))
    rng = np.random.default_rng(0)
    data = signal.ravel() + np.linalg.cholesky(cov) @ rng.standard_normal(cov.shape[0])
    params = {"r": {"free": True, "prior": "uniform", "min": -1, "max": 1, "init": 0.0,
                    "init_width": 0.01},
              "A_d": {"free": True, "prior": "uniform", "min": 0, "max": 10, "init": 4.4,
                      "init_width": 0.1},
              "alpha_d": {"free": True, "prior": "uniform", "min": -10, "max": 10,
                          "init": -0.6, "init_width": 0.1}}
    return model, cov, data, params


def mcmc_row(args, g, label=None) -> dict:
    model, cov, data, params = mcmc_problem(g)
    logging.getLogger("emcee").setLevel(logging.ERROR)    # "chain too short" warnings
    t, tc = time.perf_counter(), time.process_time()
    res = sample(data, cov, model, params, nwalkers=args.nwalkers, nsteps=args.nsteps,
                 seed=args.seed)
    sec, cpu = time.perf_counter() - t, time.process_time() - tc
    tau = ", ".join(f"{x:.0f}" for x in res.autocorr_time)
    row = (f"| {label or blas_threads():>12} | {args.nwalkers:>8} | {args.nsteps:>6} | "
           f"{sec:>6.2f} | {cpu:>6.2f} | "
           f"{args.nsteps / sec:>7.0f} | {args.nwalkers * args.nsteps / sec:>12.0f} | "
           f"{sec / (2 * args.nsteps) * 1e3:>7.3f} | "
           f"{np.mean(res.acceptance_fraction):>6.3f} | {tau:>24} | "
           f"{peak_rss() / 2**30:>7.2f} |")
    s = res.summary
    post = (f"r = {s['r']['mean']:.4f} ± {s['r']['std']:.4f} (95 % < "
            f"{s['r']['upper95']:.4f}), A_d = {s['A_d']['mean']:.2f} ± {s['A_d']['std']:.2f}, "
            f"alpha_d = {s['alpha_d']['mean']:.2f} ± {s['alpha_d']['std']:.2f}; nsteps / "
            f"max tau = {args.nsteps / np.max(res.autocorr_time):.0f}")
    return dict(row=row, posterior=post, names=res.names, size=model.size,
                nspec=model.nspec, nbins=model.nbins)


def run_mcmc(args, g):
    """The MCMC in this process, then in a child with OPENBLAS_NUM_THREADS=1 (the BLAS
    threads of the 16 × n by n × n χ² product are set at import)."""
    r = mcmc_row(args, g)
    print(f"\nMCMC: {r['nspec']} spectra x {r['nbins']} bins = {r['size']} data, free "
          f"{', '.join(r['names'])}, emcee stretch move (vectorised; 2 log-prob calls of "
          f"nwalkers/2 per step), discard nsteps/4\n")
    head = (f"| {'BLAS threads':>12} | {'nwalkers':>8} | {'nsteps':>6} | {'s':>6} | {'CPU s':>6} | "
            f"{'steps/s':>7} | {'logp evals/s':>12} | {'ms/call':>7} | {'accept':>6} | "
            f"{'tau (' + ', '.join(r['names']) + ')':>24} | {'RSS GiB':>7} |")
    print(head)
    print("|" + "|".join("-" * (len(c)) for c in head.split("|")[1:-1]) + "|")
    print(r["row"], flush=True)
    posts = [r["posterior"]]
    if os.environ.get("OPENBLAS_NUM_THREADS") != "1":
        cmd = [sys.executable, __file__, "--mcmc-child", "--nside", str(args.nside),
               "--radius", str(args.radius), "--aposize", str(args.aposize),
               "--depth", str(args.depth), "--nwalkers", str(args.nwalkers),
               "--nsteps", str(args.nsteps), "--seed", str(args.seed)]
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1")
        out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True)
        child = json.loads(out.stdout.strip().splitlines()[-1])
        print(child["row"])
        posts.append(child["posterior"])
    print("\nposterior: " + posts[0] + ("" if len(set(posts)) == 1 else
                                         "\n  1 thread: " + posts[-1]))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nside", type=int, default=256)
    ap.add_argument("--radius", type=float, default=17.0, help="patch radius [deg]")
    ap.add_argument("--aposize", type=float, default=10.0, help="C1 apodisation [deg]")
    ap.add_argument("--depth", type=float, default=15.0,
                    help="QUBIC map depth in Q, U [µK·arcmin]")
    ap.add_argument("--nwalkers", type=int, default=32)
    ap.add_argument("--nsteps", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--cache-dir", default=None,
                    help="workspace cache (must be empty; default a temporary dir)")
    ap.add_argument("--skip-spectra", action="store_true")
    ap.add_argument("--skip-mcmc", action="store_true")
    ap.add_argument("--mcmc-child", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    instrument()
    g = setup(args)
    if args.mcmc_child:
        r = mcmc_row(args, g, label=f"{blas_threads()} (child)")
        print(json.dumps({"row": r["row"], "posterior": r["posterior"]}))
        return
    if not args.skip_spectra:
        with tempfile.TemporaryDirectory(prefix="qubic_bench_ws_") as tmp:
            cache_dir = Path(args.cache_dir or tmp)
            if cache_dir.exists() and any(cache_dir.glob("nmtws_*.fits")):
                ap.error(f"--cache-dir {cache_dir} already holds workspaces (the cold "
                         f"case needs an empty one)")
            run_spectra(args, g, cache_dir)
    if not args.skip_mcmc:
        run_mcmc(args, g)
    print(f"\npeak RSS {peak_rss() / 2**30:.2f} GiB")


if __name__ == "__main__":
    main()
