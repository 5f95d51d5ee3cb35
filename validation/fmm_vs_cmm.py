"""Frequency against component map-making: r bias and σ(r) from the CMB component map of
component map-making (CMM), beside the frequency map-making (FMM) rows of the dust-sky
scan, on the depth-matched small configuration.

For each sky (``sky.dust_model`` ``mbb`` and ``decorrelated``; the scan's
``scan_config(small_config(), sky, 1)``, the very configuration of
``validation/results/scan_small.json``: nside 64, 124 detectors per band standing for
992 × 3 yr, 600 random pointings, nsub 4, 16 realisations, covariance ``namaster``):

1. **Sky** (``<sky>/cmm_sky.npz``): the noiseless TOD of both bands (150, 220 GHz)
   simulated by the pipeline's own simulation (``simulation.run_simulation``, noise off;
   the sky at the configuration's nsub = 4 sub-frequencies per band, independent of nrec)
   in float64; one mixing acquisition per band on the same sub-frequencies and Δν_j
   (``Acquisition(inst, pointing, nside, sb.nu, sb.dnu, mixing=W(β))``, float64); the
   σ per detector of the simulation (``noise.noise_sigma``, the σ FMM's N⁻¹ is made of)
   and N⁻¹ = ``InvN(σ, nsamp, period, fknee, fslope)`` as FMM builds it (white here:
   fknee = 0). ``ComponentMapMaker.fit_beta`` fits one β_d from the configuration's
   β_d + 0.1 with ``beta_tol`` 1e-3; each PCG to the relative residual ``--fit-tol``
   = 1e-8, float64. At FMM's sky tolerance (``mapmaking.tol`` = 1e-6) the profile of the
   ``mbb`` sky, whose true β_d the model contains exactly, bottoms out at χ² ≈ 7–9·10⁻⁷
   per sample, the PCG error, which varies with the start by more than the profile rises
   within Δβ ≈ 0.03 of the minimum (the rise is ≈ 2·10⁻⁴ Δβ² per sample). At 1e-8,
   χ²(1.5400) = 4.1·10⁻¹⁰ and χ²(1.5419) = 1.14·10⁻⁹ per sample, the difference the
   curvature predicts: 1e-8 resolves Δβ ≈ 10⁻³. Components CMB and dust (T_d = 20 K,
   ν₀ = 353 GHz); unknowns on every pixel a peak reaches; QUBIC alone (no Planck data,
   inside or outside the patch). β is fitted on the noiseless data: its noise scatter
   does not enter σ(r) (FMM's fixed-β_d likelihood does not propagate it either).
2. **Noise Monte-Carlo** (``<sky>/cmm_noise.npz``): at the fitted β (fixed: the solve is
   linear), the component maps of the 16 noise-only TOD realisations of FMM's Monte-Carlo
   (the same seeds, ``montecarlo.noise_config(c, k).noise.seed``, the same draws of
   ``noise.noise_tod``), all 16 right-hand sides at once (``problem.b_batch``) solved by
   one block PCG (``mapmaking.pcg_block``, FMM's ``batch_solver = "block"``) with
   ``problem.A_batch`` and the CMM block preconditioner, to FMM's Monte-Carlo tolerance
   ``mapmaking.mc_tol`` = 1e-4, in the configuration's float32 as FMM's Monte-Carlo
   (checkpointed in ``<sky>/.pcg_noise.npz``).
3. **Spectra** (``<sky>/spectra.npz``): ``workflows.forecast.cross_spectra`` with the one
   CMB component map and no Planck channel: the scan's mask (the FMM patch, coverage of
   the first 150 GHz sub-frequency > ``mapmaking.coverage_cut``, C1-apodised by
   ``analysis.aposize`` = 10°), Δℓ = 20 from ℓ = 40 to 2 nside (4 bins), B purification;
   the BB spectrum of sky + noise k and of noise k for each k. The data vector is the
   scan's, mean signal − mean noise spectrum, which for one map is the auto-spectrum
   debiased by the mean noise auto-spectrum (FMM's vectors hold the auto- and
   cross-spectra of all maps, debiased the same way).
4. **Fit** (``<sky>/fit.json``): the scan's ``fit_point`` with the likelihood of the
   paper's case 1 (CMB only, r free, A_lens fixed to 1: CMM has removed the dust), the
   covariance ``namaster`` of one realisation; **bias** = best-fit r of the
   noise-debiased mean data vector − fiducial r (0), with its Monte-Carlo scatter (the
   spread of the 16 single-realisation best fits / 4); **σ(r)** the emcee posterior
   standard deviation; total √(bias² + σ²): the definitions of the scan's rows. Also
   the best-fit r of the noiseless CMB component's BB alone and of the input CMB's
   (``r_noiseless``, ``r_noiseless_input_cmb``: the sky's part of the bias, with no
   Monte-Carlo error), and, for the other skies, the shift of r̂ from the ``mbb`` sky,
   paired through the noise seeds (the noise maps differ a little: each sky's
   Monte-Carlo is at its own fitted β).

``--diagnostic``: the same 16 noise TOD solved by a CMM model without dust (components
``("cmb",)``, ``<mbb>/cmm_noise_cmb_only.npz``) and fitted with the ``mbb`` CMB map as
the sky (``<mbb>/cmb_only/``): σ(r) when nothing is separated, QUBIC alone, so that the
cost of the dust separation and the cost of the unregularised edges can be told apart
(``diagnostics`` of the JSON).

Then ``validation/results/fmm_vs_cmm_small.json`` (the CMM rows and the FMM rows of
``scan_small.json`` for the same skies, nrec 1 and 2: the forecast's cases 3 and 4,
QUBIC + Planck 100-353 GHz, CMB + one MBB likelihood) and ``fmm_vs_cmm_small.png`` (bias
and σ(r) per sky, FMM against CMM), and the markdown table on stdout. Seconds: wall
time of each CMM stage on this machine; FMM's from the scan rows' ``stage_seconds``.

Every stage is a file in ``--out``, skipped when present: a killed run resumes.

    .venv/bin/python validation/fmm_vs_cmm.py --out OUT --diagnostic

The run kept (``validation/results/fmm_vs_cmm_small.json``) took 31 min on 2 shared
cores (load 4–6).
"""
from __future__ import annotations

import argparse
import copy
import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from qubic_cl.analysis.likelihood import GaussianLikelihood
from qubic_cl.analysis.namaster_covariance import case_cross_spectra
from qubic_cl.analysis.spectra import upper_triangle
from qubic_cl.cmm import ComponentMapMaker, mixing_matrix
from qubic_cl.instrument.bands import SubBands
from qubic_cl.io import load_npz, save_npz, save_text
from qubic_cl.mapmaking.pcg_block import pcg_block
from qubic_cl.noise import noise_tod
from qubic_cl.operators.acquisition import Acquisition, polychromatic_acquisition
from qubic_cl.operators.invn import InvN
from qubic_cl.plots.base import new_figure, save_png
from qubic_cl.simulation import run_simulation
from qubic_cl.sky.model import cmb_from_config
from qubic_cl.workflows.cases import Case, small_config
from qubic_cl.workflows.forecast import cross_spectra
from qubic_cl.workflows.forecast_files import binning_key
from qubic_cl.workflows.forecast_fit import case_likelihood
from qubic_cl.workflows.montecarlo import noise_config
from qubic_cl.workflows.scan import _best_fit, _fingerprint, fit_point, scan_config

ROOT = Path(__file__).resolve().parent
SKIES = ("mbb", "decorrelated")
#: the likelihood of the CMB component: the paper's case 1 (CMB only, r free)
CMB_CASE = Case(1, "CMB component of CMM", False, False, False, ("r",))
#: relative residual of each PCG of the β fit (docstring, stage 1)
FIT_TOL = 1e-8


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')}] {msg}", flush=True)


def simulate(c, precision="float64"):
    """The noiseless simulation of ``c`` in ``precision`` (its TOD, σ, instrument,
    sub-bands and pointing)."""
    c = copy.deepcopy(c)
    c.noise.enabled = False
    c.precision = precision
    return run_simulation(c.validate(), progress=False, log=lambda *a: None)


def invn_like_fmm(c, sigma, acq):
    """N⁻¹ of one focal plane as FMM's ``build_system`` makes it."""
    n = c.noise
    return InvN(sigma, acq.nsamp, acq.pointing.period, n.fknee, n.fslope,
                nsamp_pad=acq.nsamp_pad, dtype=acq.dtype)


def cmm(c, sim, beta, dtype, tods=None, tol=None, maxiter=1000, components=("cmb", "dust")):
    """The ComponentMapMaker of both bands of ``sim`` at β (acquisitions in ``dtype``)."""
    acqs, invns = [], []
    for r in sim.bands.values():
        W = mixing_matrix(r.subbands.nu, beta, c.sky.T_d, components)
        a = Acquisition(r.instrument, sim.pointing, c.nside, r.subbands.nu, r.subbands.dnu,
                        mixing=W, dtype=dtype)
        acqs.append(a)
        invns.append(invn_like_fmm(c, r.sigma, a))
    tods = [r.tod for r in sim.bands.values()] if tods is None else tods
    return ComponentMapMaker(acqs, tods, [r.sigma for r in sim.bands.values()], invns,
                             components=components, T_d=c.sky.T_d,
                             tol=c.mapmaking.tol if tol is None else tol, maxiter=maxiter)


def patch(c, sim):
    """(npix,) bool: FMM's patch, normalised coverage of its first 150 GHz acquisition
    > ``mapmaking.coverage_cut`` (``mapmaking.system.build_system``)."""
    b = sim.bands[c.bands.bands[0]]
    acq = polychromatic_acquisition(b.instrument, sim.pointing, c.nside,
                                    SubBands.from_config(c, b.band, reconstruction=True),
                                    dtype=np.dtype(c.precision))
    cov = acq.coverage()
    return cov / cov.max() > c.mapmaking.coverage_cut


def sky_stage(c, sky, out, fit_tol=FIT_TOL) -> dict:
    path = out / sky / "cmm_sky.npz"
    if path.is_file() and float(load_npz(path)["tol"]) == fit_tol:
        log(f"{sky}: CMM sky fit reused ({path})")
        return load_npz(path)
    t0 = time.perf_counter()
    sim = simulate(c)
    beta0 = c.sky.beta_d + 0.1
    mm = cmm(c, sim, beta0, np.float64, tol=fit_tol)
    fit = mm.fit_beta(beta0, beta_tol=1e-3)
    seen = patch(c, sim)
    cmb_true = cmb_from_config(c)
    res = fit.solution.maps[0] - cmb_true
    rms = lambda m: np.sqrt(np.mean(m[1:, seen] ** 2, axis=-1))      # noqa: E731
    dt = time.perf_counter() - t0
    h = fit.history
    save_npz(path, maps=fit.solution.maps, beta_d=fit.beta_d, converged=fit.converged,
             seenpix=seen, pixels=mm.pixels.pixels, steps_beta=[s.beta_d for s in h],
             steps_chi2=[s.chi2_per_sample for s in h], steps_niter=[s.niter for s in h],
             steps_converged=[s.converged for s in h], steps_seconds=[s.seconds for s in h],
             cmb_residual_rms_qu=rms(res), cmb_rms_qu=rms(cmb_true), seconds=dt,
             fit_seconds=fit.seconds, tol=fit_tol)
    log(f"{sky}: β_d = {fit.beta_d:.4f} (true {c.sky.beta_d}), {len(h)} outer steps, "
        f"{sum(s.niter for s in h)} PCG iterations, converged {fit.converged}; CMB Q/U "
        f"residual RMS on the patch {rms(res)} against RMS {rms(cmb_true)} µK; {dt:.0f} s")
    return load_npz(path)


def noise_stage(c, sky, out, beta, components=("cmb", "dust")) -> dict:
    """The CMM noise Monte-Carlo at β; ``components`` ("cmb",): the diagnostic solve of a
    model without dust (the noise of the CMB map when nothing is separated)."""
    name = "cmm_noise.npz" if len(components) == 2 else "cmm_noise_cmb_only.npz"
    path = out / sky / name
    if path.is_file() and float(load_npz(path)["beta_d"]) == beta:
        log(f"{sky}: CMM noise Monte-Carlo reused ({path})")
        return load_npz(path)
    t0 = time.perf_counter()
    sim = simulate(c, c.precision)                 # float32, as FMM's Monte-Carlo
    dtype = np.dtype(c.precision)
    zero = [np.zeros_like(r.tod, np.float64) for r in sim.bands.values()]
    mm = cmm(c, sim, beta, dtype, tods=zero, tol=c.mapmaking.mc_tol,
             maxiter=c.mapmaking.maxiter, components=components)
    Ws = mm.mixing(beta)
    for a, W in zip(mm.acqs, Ws):
        a.set_mixing(W)
    M = mm.preconditioner(Ws)
    n = c.noise
    nep = n.detector_nep if n.detector else 0.0
    T_eff = n.effective_duration or None
    nreal = c.analysis.nreal
    seeds = [noise_config(c, k).noise.seed for k in range(nreal)]
    tods = [[noise_tod(r.instrument, sim.pointing.nsamp, sim.pointing.period, s, T_eff,
                       n.photon, nep, n.fknee, n.fslope, dtype=np.float64)
             for r in sim.bands.values()] for s in seeds]
    t1 = time.perf_counter()
    B = mm.problem.b_batch(tods)
    res = pcg_block(mm.problem.A_batch, B, M.apply, tol=c.mapmaking.mc_tol,
                    maxiter=c.mapmaking.maxiter, checkpoint=out / sky / ".pcg_noise.npz")
    t_pcg = time.perf_counter() - t1
    comp = np.array([mm.pixels.unpack(r.x) for r in res], np.float32)
    dt = time.perf_counter() - t0
    save_npz(path, maps=comp[:, 0], dust=comp[:, 1:], beta_d=beta, seeds=np.array(seeds),
             niter=[r.niter for r in res],
             converged=[r.converged for r in res], tol=c.mapmaking.mc_tol, seconds=dt,
             pcg_seconds=t_pcg)
    (out / sky / ".pcg_noise.npz").unlink(missing_ok=True)
    log(f"{sky}: noise Monte-Carlo ({'+'.join(components)}) of {nreal} at β = {beta:.4f}: "
        f"{max(r.niter for r in res)} block-PCG iterations, "
        f"{sum(r.converged for r in res)} converged, {dt:.0f} s (PCG {t_pcg:.0f} s)")
    return load_npz(path)


def spectra_stage(c, sky, out, skyf, noisef, name="spectra.npz") -> dict:
    seen = np.asarray(skyf["seenpix"], bool)
    nreal = c.analysis.nreal
    sky_d = dict(maps=np.asarray(skyf["maps"])[:1], fwhm=np.zeros(1),
                 nus=np.array([150e9]), seenpix=seen)
    noise_d = dict(maps=np.asarray(noisef["maps"])[:, None], seenpix=seen,
                   seed_planck=np.zeros(nreal, np.int64))
    key = json.dumps(json.loads(binning_key(c, CMB_CASE, [])) + [["cmm", sky]])
    t = time.perf_counter()
    sp = cross_spectra(c, out / sky / name, key, [], lambda: None, noise_d, sky_d,
                       f"CMM {sky}", False, log)
    sp = dict(sp)
    sp["labels"] = np.array(["CMM CMB component"])
    sec = np.asarray(sp.get("seconds", []), float)
    return sp, float(sec[np.isfinite(sec)].sum()) if sec.size else time.perf_counter() - t


def fit_stage(c, sky, out, sp, name="fit.json") -> dict:
    path = out / sky / name
    if path.is_file():
        row = json.loads(path.read_text())
        if row.get("spectra_fingerprint") == _fingerprint(sp):
            log(f"{sky}: fit reused ({path})")
            return row
    point = SimpleNamespace(sky=sky, nrec=None, case=lambda: CMB_CASE)
    row = fit_point(c, point, sp, log, cache_dir=out / "workspaces")
    save_text(path, json.dumps(row, indent=1))
    return row


def noiseless_r(c, out, sp, maps) -> list:
    """The best-fit r of the BB spectra of noiseless CMB maps ``maps`` (k, 3, npix)
    [µK_CMB] alone, with the likelihood and the mask of the spectra ``sp``: the part of
    the bias that is the sky's (no Monte-Carlo error)."""
    a = c.analysis
    cs = case_cross_spectra(sp, nlb=a.nlb, lmin=a.lmin, lmax=a.lmax or None,
                            cache_dir=out / "workspaces")
    cs.prepare()
    lk = case_likelihood(c, CMB_CASE, sp, cache_dir=out / "workspaces")
    out_r = []
    for m in maps:
        bb = upper_triangle(cs.compute(np.asarray(m, np.float64)[None]))
        like = GaussianLikelihood(bb.ravel(), lk["icov"], lk["model"], lk["params"])
        out_r.append(float(_best_fit(like, [0.0])[0]))
    return out_r


def cmm_row(c, sky, out, fit_tol=FIT_TOL) -> dict:
    skyf = sky_stage(c, sky, out, fit_tol)
    beta = float(skyf["beta_d"])
    noisef = noise_stage(c, sky, out, beta)
    sp, spec_sec = spectra_stage(c, sky, out, skyf, noisef)
    fit = fit_stage(c, sky, out, sp)
    r_cmm, r_input = noiseless_r(c, out, sp, [np.asarray(skyf["maps"])[0], cmb_from_config(c)])
    return {
        "sky": sky, "method": "CMM",
        "r_noiseless": r_cmm, "r_noiseless_input_cmb": r_input, "r_single": fit["r_single"],
        "nrec": None, "r_fiducial": fit["r_fiducial"],
        "r_best": fit["r_best"], "r_bias": fit["r_bias"],
        "r_bias_error": fit["r_bias_error"], "r_single_std": fit["r_single_std"],
        "sigma_r": fit["sigma_r"], "sigma_r_fisher": fit["sigma_r_fisher"],
        "r_total": fit["r_total"], "chi2_best": fit["chi2_best"], "ndof": fit["ndof"],
        "covariance": fit["covariance"], "nreal": fit["nreal"],
        "beta_d_fitted": beta, "beta_d_true": c.sky.beta_d,
        "outer_steps": int(len(skyf["steps_beta"])),
        "fit_pcg_iterations": [int(x) for x in skyf["steps_niter"]],
        "fit_converged": bool(skyf["converged"]),
        "fit_steps": [{"beta_d": float(b), "chi2_per_sample": float(x), "niter": int(n)}
                      for b, x, n in zip(skyf["steps_beta"], skyf["steps_chi2"],
                                         skyf["steps_niter"])],
        "noise_pcg_iterations": int(np.max(noisef["niter"])),
        "noise_converged": int(np.sum(noisef["converged"])),
        "ell_eff": [float(x) for x in sp["ell_eff"]],
        "noise_bb": np.asarray(sp["noise"], float).mean(0)[0].tolist(),
        "data_bb": (np.asarray(sp["signal"], float).mean(0)
                    - np.asarray(sp["noise"], float).mean(0))[0].tolist(),
        "cmb_residual_rms_qu": [float(x) for x in skyf["cmb_residual_rms_qu"]],
        "cmb_rms_qu": [float(x) for x in skyf["cmb_rms_qu"]],
        "stage_seconds": {"sky_fit": float(skyf["seconds"]),
                          "noise": float(noisef["seconds"]), "spectra": spec_sec,
                          "fit": fit["fit_seconds"]},
    }


def cmb_only_diagnostic(c, sky, out, fit_tol=FIT_TOL) -> dict:
    """σ(r) when the CMB map's noise is that of a CMM model without dust (the sky signal
    the CMB component of the two-component fit): how much of CMM's σ(r) the separation of
    the dust costs, and how much QUBIC alone without it gives."""
    skyf = sky_stage(c, sky, out, fit_tol)
    noisef = noise_stage(c, sky, out, float(skyf["beta_d"]), components=("cmb",))
    (out / sky / "cmb_only").mkdir(exist_ok=True)
    sp, spec_sec = spectra_stage(c, sky, out, skyf, noisef, "cmb_only/spectra.npz")
    fit = fit_stage(c, sky, out, sp, "cmb_only/fit.json")
    return {"sky": sky, "method": "CMM, model without dust (noise diagnostic)",
            "r_bias": fit["r_bias"], "r_bias_error": fit["r_bias_error"],
            "sigma_r": fit["sigma_r"], "sigma_r_fisher": fit["sigma_r_fisher"],
            "noise_pcg_iterations": int(np.max(noisef["niter"])),
            "noise_seconds": float(noisef["seconds"]), "spectra_seconds": spec_sec,
            "noise_bb": np.asarray(sp["noise"], float).mean(0)[0].tolist()}


def fmm_rows(skies) -> list:
    scan = json.loads((ROOT / "results" / "scan_small.json").read_text())
    rows = []
    for r in scan["rows"]:
        if r["sky"] in skies and r["nrec"] in (1, 2):
            rows.append({
                "sky": r["sky"], "method": "FMM", "nrec": r["nrec"],
                "case": 3 if r["nrec"] == 1 else 4, "r_fiducial": r["r_fiducial"],
                "r_best": r["r_best"], "r_bias": r["r_bias"],
                "r_bias_error": r["r_bias_error"], "r_single_std": r["r_single_std"],
                "sigma_r": r["sigma_r"], "sigma_r_fisher": r["sigma_r_fisher"],
                "r_total": r["r_total"], "chi2_best": r["chi2_best"], "ndof": r["ndof"],
                "covariance": r["covariance"], "nreal": r["nreal"], "maps": r["maps"],
                "r_shift_vs_mbb": r.get("r_shift_vs_mbb"),
                "r_shift_vs_mbb_error": r.get("r_shift_vs_mbb_error"),
                "stage_seconds": r["stage_seconds"]})
    return rows


def total_seconds(r) -> float:
    return float(sum(v or 0.0 for v in r["stage_seconds"].values()))


def markdown(rows) -> str:
    lines = ["| sky | method | r bias | shift from mbb | σ(r) | σ(r) Fisher | total | β_d fitted | "
             "outer steps / PCG iterations | seconds (sky, noise, spectra, fit) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        s = r["stage_seconds"]
        if r["method"] == "CMM":
            meth = "CMM"
            beta = f"{r['beta_d_fitted']:.4f}"
            its = (f"{r['outer_steps']} / {sum(r['fit_pcg_iterations'])} (sky), "
                   f"{r['noise_pcg_iterations']} (noise, block)")
            sec = [s["sky_fit"], s["noise"], s["spectra"], s["fit"]]
        else:
            meth = f"FMM nrec {r['nrec']} (case {r['case']})"
            beta, its = "1.54 (fixed)", "—"
            sec = [s["sky_reconstruction"], s["noise"], s["spectra"], s["fit"]]
        shift = "—" if r.get("r_shift_vs_mbb") is None else \
            f"{r['r_shift_vs_mbb']:+.4f} ± {r['r_shift_vs_mbb_error']:.4f}"
        lines.append(
            f"| {r['sky']} | {meth} | {r['r_bias']:+.4f} ± {r['r_bias_error']:.4f} | {shift} | "
            f"{r['sigma_r']:.4f} | {r['sigma_r_fisher']:.4f} | {r['r_total']:.4f} | {beta} | "
            f"{its} | {', '.join(f'{x:.0f}' for x in sec)} (total {sum(sec):.0f}) |")
    return "\n".join(lines) + "\n"


def plot(path, rows):
    skies = list(dict.fromkeys(r["sky"] for r in rows))
    fig = new_figure((3.8 * len(skies) + 0.6, 3.6))
    axes = np.atleast_1d(fig.subplots(1, len(skies), sharey=True, squeeze=False)[0])
    for ax, sky in zip(axes, skies):
        mine = [r for r in rows if r["sky"] == sky]
        x = np.arange(len(mine))
        labels = [f"FMM nrec {r['nrec']}" if r["method"] == "FMM" else "CMM" for r in mine]
        ax.bar(x - 0.2, [r["sigma_r"] for r in mine], 0.4, label="σ(r)", color="C1")
        ax.errorbar(x + 0.2, [r["r_bias"] for r in mine],
                    yerr=[r["r_bias_error"] for r in mine], fmt="o", capsize=3,
                    color="C0", label="bias ± MC error")
        ax.axhline(0, color="k", lw=0.6)
        ax.set_xticks(x)
        ax.set_xticklabels(labels, fontsize=8)
        ax.set_title(f"{sky} dust")
        ax.grid(True, axis="y", alpha=0.3)
    axes[0].set_ylabel("r")
    axes[0].legend(fontsize=7)
    return save_png(fig, path)


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("fmm_vs_cmm_small"),
                   help="folder of the stage files (resumable)")
    p.add_argument("--skies", nargs="+", default=list(SKIES), choices=SKIES)
    p.add_argument("--stage", choices=("sky", "noise", "all"), default="all",
                   help="stop after this stage for every sky")
    p.add_argument("--fit-tol", type=float, default=FIT_TOL,
                   help="relative residual of each PCG of the β fit")
    p.add_argument("--diagnostic", action="store_true",
                   help="also the noise of a CMM model without dust, on the first sky")
    a = p.parse_args()
    t0 = time.perf_counter()
    cfg = small_config()
    rows = []
    for sky in a.skies:
        c = scan_config(cfg, sky, 1)
        (a.out / sky).mkdir(parents=True, exist_ok=True)
        if a.stage == "sky":
            sky_stage(c, sky, a.out, a.fit_tol)
            continue
        if a.stage == "noise":
            noise_stage(c, sky, a.out, float(sky_stage(c, sky, a.out, a.fit_tol)["beta_d"]))
            continue
        rows.append(cmm_row(c, sky, a.out, a.fit_tol))
    if a.stage != "all":
        return
    diag = [cmb_only_diagnostic(scan_config(cfg, a.skies[0], 1), a.skies[0], a.out,
                                a.fit_tol)] \
        if a.diagnostic else []
    fmm = fmm_rows(a.skies)
    mbb = next((r for r in rows if r["sky"] == "mbb"), None)
    for r in rows:
        if mbb is not None and r is not mbb:
            d = np.array(r["r_single"]) - np.array(mbb["r_single"])
            r["r_shift_vs_mbb"] = r["r_best"] - mbb["r_best"]
            r["r_shift_vs_mbb_error"] = float(d.std(ddof=1) / np.sqrt(d.size))
            r["r_noiseless_shift_vs_mbb"] = r["r_noiseless"] - mbb["r_noiseless"]
    ordered = [r for sky in a.skies for r in [x for x in fmm if x["sky"] == sky]
               + [x for x in rows if x["sky"] == sky]]
    result = {"rows": ordered, "skies": list(a.skies), "configuration": "small_config()",
              "nreal": cfg.analysis.nreal, "covariance": "namaster",
              "cmm": {"components": ["cmb", "dust"], "beta0": "beta_d + 0.1",
                      "beta_tol": 1e-3, "fit_pcg_tol": a.fit_tol,
                      "fit_precision": "float64",
                      "noise_pcg": "block", "noise_tol": cfg.mapmaking.mc_tol,
                      "noise_precision": cfg.precision, "external_data": None,
                      "likelihood": "CMB only (case 1): r free, A_lens = 1 fixed"},
              "fmm": "validation/results/scan_small.json rows nrec 1, 2 (cases 3, 4: "
                     "QUBIC + Planck 100-353 GHz, CMB + MBB likelihood, r, A_d, alpha_d)",
              "diagnostics": diag,
              "seconds": time.perf_counter() - t0,
              "seconds_total": {"CMM": {r["sky"]: total_seconds(r) for r in rows},
                                "FMM": {f"{r['sky']} nrec {r['nrec']}": total_seconds(r)
                                        for r in fmm}}}
    save_text(ROOT / "results" / "fmm_vs_cmm_small.json", json.dumps(result, indent=1))
    plot(ROOT / "results" / "fmm_vs_cmm_small.png", ordered)
    print(markdown(ordered))
    log(f"done in {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
