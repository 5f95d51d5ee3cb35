"""The seed paper's four-case σ(r) forecast (section 4.2): ``qubic-cl fit`` / ``forecast``.

Cases (``CASES``), all on the dual-band QUBIC maps of the configuration:

1. CMB only: sky without foregrounds, r free, nothing else (A_d fixed to 0).
2. CMB + dust, QUBIC only (one map per physical band): r, A_d, α_d free.
3. As 2, plus the Planck-like HFI maps (``analysis.planck_channels``) in the likelihood.
4. Spectral imaging, ``analysis.nrec_spectral_imaging`` maps per band, plus Planck.

The chain, each stage written atomically under ``<output>/forecast`` and skipped when its
file is already there (a killed run resumes; nothing finished is recomputed):

* ``noise_nrec<n>/noise_<k>.npz``: noise-only simulate + reconstruct realisations
  (``montecarlo.run_noise_realizations``, seeds keyed by realisation), shared by every
  case with the same nrec.
* ``sky_<cmb|cmb_dust>_nrec<n>.npz``: one noiseless reconstruction of the sky (noise off
  in the TOD and in the external data). The estimator is linear in the data, so the
  reconstruction of sky + noise realisation k is this map plus the noise map k (to the
  PCG tolerance); each signal realisation therefore costs no extra PCG.
* ``case<N>/spectra.npz``: NaMaster BB cross-spectra (spec 8.1–8.2) of the signal maps
  (sky + noise k) and of the noise maps, for every realisation k, with the C1-apodised
  patch mask and the beam equalisation of ``spectra.CrossSpectra``; workspaces cached in
  ``workspaces/``.
* ``case<N>/fit.json``, ``chain.npz``, ``triangle.png``, ``spectra.png``: the likelihood
  (spec 8.4): data = mean signal spectra − mean noise spectra, covariance, emcee
  posterior and Fisher σ from the same covariance.
* ``report.md`` and ``forecast.json``: the table of σ(r) per case and their ordering.

Planck-like maps of the likelihood (cases 3, 4): for channel c, the sky at the nominal
frequency (the frequency the model uses; the reference band-averages over ν(1 ± 0.1)),
plus white noise of the channel's depth at the map nside; smoothed by the channel's
beam (spec 6.1) only with ``analysis.planck_beam`` (the reference's option, off by
default like ``mapmaking.planck_beam``: the QUBIC maps of ``convolution = none`` have no
beam either, so every pair shares one NaMaster workspace; with beams, each pair of
different beams needs its own workspace and smoothed fields, ~10× the spectra time). Realisation k uses the noise draw of the external data of noise
realisation k (``default_rng([seed_planck_k, c])``), so the 143 / 217 GHz noise of the
likelihood maps is the very noise that entered the reconstruction, as with real data.

Covariance (``analysis.covariance``): ``mc`` (the paper) is the Monte-Carlo covariance of
the noise spectra (``analysis.noise_covariance``: full, ell, diag) plus the sample
variance of the debiased mean signal; it needs many more realisations than the vector
has elements. ``knox`` is the analytic Gaussian covariance of the cross-spectra,
Cov = [C^{ac} C^{bd} + C^{ad} C^{bc}] / ((2ℓ + 1) f_sky Δℓ), with C = fiducial model +
mean Monte-Carlo noise spectra (all cross-noise terms, so the sub-band noise
correlations enter): positive definite with few realisations (the small configuration).
f_sky: ``analysis.fsky``, 0 = the measured effective f_sky of the apodised mask.
"""
from __future__ import annotations

import copy
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Case", "CASES", "PAPER_SIGMA_R", "PAPER_ORDER", "small_config", "case_config",
           "check_nrec", "fiducial", "parameter_config", "run_forecast", "write_report"]


@dataclass(frozen=True)
class Case:
    """One forecast case: sky content, QUBIC maps per band, Planck maps, free parameters."""

    number: int
    title: str
    dust: bool
    spectral_imaging: bool
    planck: bool
    free: tuple


CASES = {
    1: Case(1, "CMB only", False, False, False, ("r",)),
    2: Case(2, "CMB + dust, QUBIC only", True, False, False, ("r", "A_d", "alpha_d")),
    3: Case(3, "CMB + dust, QUBIC + Planck HFI", True, False, True, ("r", "A_d", "alpha_d")),
    4: Case(4, "CMB + dust, spectral imaging + Planck HFI", True, True, True,
            ("r", "A_d", "alpha_d")),
}
#: σ(r) of the seed paper at full scale (3 years, N_side 256), per case
PAPER_SIGMA_R = {1: 0.0077, 2: 0.0465, 3: 0.0270, 4: 0.0225}
#: the paper's ordering of σ(r), smallest first
PAPER_ORDER = (1, 4, 3, 2)


def small_config():
    """The built-in small configuration: the four cases in about 19 min on 2 cores.

    Dual band, nside 64, 124 detectors per focal plane, 600 random pointings, nsub 4,
    noise scaled to 3 years; 16 noise realisations per nrec; Δℓ = 20 from ℓ_eff ≥ 40 to
    2 nside (4 bins); the analytic (``knox``) covariance, since 16 realisations cannot
    make a positive-definite Monte-Carlo covariance of up to 36 spectra × 4 bins.
    """
    from ..config import SimulationConfig
    cfg = SimulationConfig(nside=64, precision="float32", output="qubic_cl_forecast_small")
    cfg.instrument.ndet, cfg.pointing.npointings = 124, 600
    cfg.bands.nsub = 4
    cfg.mapmaking.tol, cfg.mapmaking.maxiter = 1e-6, 400
    a = cfg.analysis
    a.nreal, a.nlb, a.covariance = 16, 20, "knox"
    return cfg.validate()


def case_config(cfg, case: Case):
    """The simulation configuration of a case: its nrec per band and sky content."""
    c = copy.deepcopy(cfg)
    c.bands.nrec = cfg.analysis.nrec_spectral_imaging if case.spectral_imaging else 1
    c.sky.cmb = True
    c.sky.dust = case.dust
    if case.number == 1:
        c.sky.synchrotron = False
    check_nrec(cfg, c.bands.nrec, f"analysis.nrec_spectral_imaging = {c.bands.nrec} for "
               f"case {case.number}")
    return c.validate()


def check_nrec(cfg, nrec: int, what: str):
    """ConfigError unless bands.nsub and the reconstruction's nsub_out are multiples of
    ``nrec`` (maps per band); ``what`` names where nrec comes from."""
    from ..config import ConfigError
    nsub_out = cfg.mapmaking.nsub_out or cfg.bands.nsub
    for name, n in (("bands.nsub", cfg.bands.nsub), ("mapmaking.nsub_out", nsub_out)):
        if n % nrec:
            raise ConfigError(f"{name}: must be a multiple of {what} (got {n})")


def fiducial(cfg, case: Case) -> dict:
    """The true sky parameters of a case (model.PARAM_NAMES keys)."""
    s = cfg.sky
    fid = {"r": s.r, "A_lens": s.A_lens, "A_d": s.A_d if case.dust else 0.0,
           "alpha_d": s.alpha_d, "beta_d": s.beta_d}
    if s.synchrotron and case.number != 1:
        fid.update(A_s=s.A_s, alpha_s=s.alpha_s, beta_s=s.beta_s)
    return fid


def parameter_config(cfg, case: Case) -> dict:
    """ParameterSet config of a case: the free parameters with uniform priors (spec 8.4:
    r in [−1, 1], A_d in [0, 10] (wider if the truth needs it), α_d in [−10, 10]),
    walkers started near the truth; everything else fixed at its true value."""
    fid = fiducial(cfg, case)
    out = {k: float(v) for k, v in fid.items()}
    boxes = {"r": (-1.0, 1.0, 0.01), "A_d": (0.0, max(10.0, 5 * fid["A_d"]), 0.1),
             "alpha_d": (-10.0, 10.0, 0.05)}
    for name in case.free:
        lo, hi, w = boxes[name]
        out[name] = {"free": True, "prior": "uniform", "min": lo, "max": hi,
                     "init": float(fid[name]), "init_width": w}
    return out


# ---------------------------------------------------------------------------------------
# Stages
# ---------------------------------------------------------------------------------------
def _quiet(*a, **k):
    pass


def _fingerprint(cfg) -> dict:
    d = cfg.to_dict()
    d.pop("analysis")
    d.pop("output")
    return json.loads(json.dumps(d))


def _check_folder(cfg, out: Path):
    """The folder holds (parts of) a forecast of this simulation set-up, or nothing."""
    from ..io import save_text
    f = out / "forecast_config.json"
    mine = _fingerprint(cfg)
    if f.is_file():
        theirs = json.loads(f.read_text())
        if theirs != mine:
            diff = sorted(_diff_keys(theirs, mine))
            raise ValueError(f"{out} holds a forecast of another configuration (differs in "
                             f"{', '.join(diff[:6])}); use another output folder")
    else:
        out.mkdir(parents=True, exist_ok=True)
        save_text(f, json.dumps(mine, indent=1))


def _diff_keys(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in set(a) | set(b):
            yield from _diff_keys(a.get(k), b.get(k), f"{prefix}{k}.")
    elif a != b:
        yield prefix.rstrip(".")


def _noise_maps(cfg, nrec, out, progress, log):
    from .montecarlo import load_realizations, run_noise_realizations
    c = copy.deepcopy(cfg)
    c.bands.nrec = nrec
    c.validate()
    paths = run_noise_realizations(c, cfg.analysis.nreal, out / f"noise_nrec{nrec}",
                                   progress=progress, log=log)
    return load_realizations(paths)


def _sky_reconstruction(cfg, case, out, log) -> dict:
    """Noiseless reconstruction of the case's sky (cached)."""
    from ..io import save_npz
    from ..mapmaking.pipeline import reconstruct
    from ..simulation import run_simulation
    c = case_config(cfg, case)
    path = out / f"sky_{'cmb_dust' if case.dust else 'cmb'}_nrec{c.bands.nrec}.npz"
    if not path.is_file():
        c.noise.enabled = False
        c.mapmaking.planck_noise = False
        t = time.perf_counter()
        sim = run_simulation(c, progress=False, log=_quiet)
        tods = {b: (r.tod, r.sigma) for b, r in sim.bands.items()}
        true = {b: r.true_maps for b, r in sim.bands.items()}
        rec = reconstruct(c, sim.pointing, tods, true, progress=False, log=_quiet)
        save_npz(path, maps=rec.maps, true_maps=rec.true_maps, nus=rec.nus, fwhm=rec.fwhm,
                 bands=rec.bands, seenpix=rec.seenpix, niter=rec.niter,
                 converged=rec.converged)
        log(f"  sky reconstruction ({path.name}): {rec.niter} PCG iterations, "
            f"{time.perf_counter() - t:.0f} s")
    with np.load(path) as f:
        return {k: f[k] for k in f.files}


def _planck_sky(cfg, case, channels, beam: bool) -> np.ndarray:
    """(nch, 3, npix) Planck-like sky maps [µK_CMB] at the nominal channel frequencies,
    smoothed by the channel beams if ``beam``."""
    import healpy as hp

    from ..mapmaking.external import PLANCK
    from ..simulation import foreground_templates
    from ..sky.cmb import cmb_map
    from ..sky.foregrounds import dust_maps, sync_maps
    s, nside = cfg.sky, cfg.nside
    nus = np.array(channels, float) * 1e9
    maps = np.repeat(cmb_map(nside, s.r, s.A_lens, seed=s.seed_cmb)[None], len(nus), axis=0)
    dust_t, beta, sync_t = foreground_templates(cfg)
    if case.dust and dust_t is not None:
        maps += dust_maps(nus, dust_t, beta, s.T_d)
    if case.number != 1 and sync_t is not None:
        maps += sync_maps(nus, sync_t, s.beta_s)
    for k, ch in enumerate(channels if beam else []):
        maps[k] = hp.smoothing(maps[k], fwhm=np.radians(PLANCK[ch][2] / 60), pol=True,
                               lmax=3 * nside - 1)
    return maps


def _planck_noise(channels, nside, seed_planck) -> np.ndarray:
    """(nch, 3, npix) the Planck noise of one realisation (the external data's draw)."""
    from ..mapmaking.external import planck_sigma
    npix = 12 * nside ** 2
    return np.array([np.random.default_rng([seed_planck, int(ch)]).standard_normal((3, npix))
                     * planck_sigma(ch, nside)[:, None] for ch in channels])


def _binning_key(cfg, case, channels) -> str:
    a = cfg.analysis
    return json.dumps([a.aposize, a.nlb, a.lmin, a.lmax, a.nreal,
                       list(channels) if case.planck else [], a.planck_beam])


def _case_spectra(cfg, case, out, noise, sky, progress, log) -> dict:
    """Signal and noise BB cross-spectra of every realisation (cached per binning)."""
    from tqdm import tqdm

    from ..io import save_npz
    from ..mapmaking.external import PLANCK
    from .likelihood import upper_triangle
    from .spectra import Binning, CrossSpectra, effective_fsky, make_mask
    a = cfg.analysis
    channels = list(a.planck_channels) if case.planck else []
    key = _binning_key(cfg, case, channels)
    path = out / f"case{case.number}" / "spectra.npz"
    if path.is_file():
        with np.load(path) as f:
            if str(f["key"]) == key:
                return {k: f[k] for k in f.files}
        log(f"  case {case.number}: binning or map list changed, spectra recomputed")
    seen = noise["seenpix"]
    if not np.array_equal(seen, sky["seenpix"]):
        raise ValueError("the noise and sky reconstructions have different patches")
    mask = make_mask(seen, aposize_deg=a.aposize)
    binning = Binning(cfg.nside, nlb=a.nlb, lmax=a.lmax or None, lmin=a.lmin)
    fwhm = [float(np.degrees(f)) for f in sky["fwhm"]] + \
        [PLANCK[c][2] / 60 if a.planck_beam else 0.0 for c in channels]
    cs = CrossSpectra(mask, binning, fwhm, cache_dir=out / "workspaces")
    psky = (_planck_sky(case_config(cfg, case), case, channels, a.planck_beam)
            if channels else None)
    S, N = [], []
    t = time.perf_counter()
    for k in tqdm(range(a.nreal), desc=f"spectra case {case.number}", unit="real",
                  disable=not progress, leave=False):
        n = noise["maps"][k].astype(np.float64)
        s = sky["maps"] + n
        if channels:
            pn = _planck_noise(channels, cfg.nside, noise["seed_planck"][k])
            n = np.concatenate([n, pn])
            s = np.concatenate([s, psky + pn])
        S.append(upper_triangle(cs.compute(s)))
        N.append(upper_triangle(cs.compute(n)))
    nus = np.concatenate([sky["nus"], np.array(channels, float) * 1e9])
    labels = [f"QUBIC {nu / 1e9:.1f} GHz" for nu in sky["nus"]] + \
             [f"Planck {c} GHz" for c in channels]
    res = dict(key=key, ell_eff=binning.ell_eff, delta_ell=float(a.nlb), nus=nus,
               fwhm_deg=np.array(fwhm), labels=np.array(labels), signal=np.array(S),
               noise=np.array(N), fsky=effective_fsky(mask), mask=mask.astype(np.float32))
    save_npz(path, **res)
    log(f"  case {case.number}: {len(nus)} maps, {res['signal'].shape[1]} spectra × "
        f"{binning.nbins} bins × {a.nreal} realisations in {time.perf_counter() - t:.0f} s "
        f"(workspaces: {cs.stats.computed} computed, {cs.stats.loaded} loaded)")
    return res


def _covariance(cfg, model, fid_full, sp, data):
    from .likelihood import covariance, sample_variance_covariance
    a = cfg.analysis
    fsky = a.fsky or float(sp["fsky"])
    ell, dl = sp["ell_eff"], float(sp["delta_ell"])
    nspec, nbins = sp["noise"].shape[1:]
    if a.covariance == "mc":
        signal = data.reshape(nspec, nbins) if a.sample_variance else None
        return covariance(sp["noise"], signal, ell_eff=ell, delta_ell=dl, fsky=fsky,
                          mode=a.noise_covariance), fsky, 0
    total = sp["noise"].mean(axis=0)
    if a.sample_variance:
        total = total + model(fid_full)
    total, nclip = _positive_spectra(total)
    return sample_variance_covariance(total, ell, dl, fsky), fsky, nclip


def _positive_spectra(total, floor: float = 1e-3):
    """Knox needs the map-map matrix C_b^{ij} of every bin to be positive definite; the
    Monte-Carlo mean noise spectra of a few realisations may not be (a negative
    decoupled auto-spectrum, a cross larger than the autos). Eigenvalues below
    ``floor`` × the largest one are raised to it. Returns the upper-triangle spectra
    and the number of eigenvalues raised."""
    from .likelihood import upper_triangle
    nspec, nbins = total.shape
    n = int(round((np.sqrt(8 * nspec + 1) - 1) / 2))
    i, j = np.triu_indices(n)
    full = np.zeros((nbins, n, n))
    full[:, i, j] = total.T
    full[:, j, i] = total.T
    w, V = np.linalg.eigh(full)
    lo = floor * np.maximum(w[:, -1:], 0)
    nclip = int(np.sum(w < lo))
    full = np.einsum("bik,bk,bjk->bij", V, np.maximum(w, lo), V)
    return upper_triangle(full.transpose(1, 2, 0)), nclip


def _fit_case(cfg, case, sp, out, log) -> dict:
    """Likelihood, emcee posterior and Fisher σ of one case; writes its outputs."""
    from .. import plots
    from ..io import save_npz, save_text
    from .likelihood import ParameterSet, data_vector, fisher, sample
    from .model import PARAM_NAMES, SkyModel
    a = cfg.analysis
    folder = out / f"case{case.number}"
    model = SkyModel(sp["nus"], sp["ell_eff"], T_d=cfg.sky.T_d)
    params = ParameterSet(parameter_config(cfg, case))
    fid = fiducial(cfg, case)
    fid_full = params.full(params.fiducial)
    data = data_vector(sp["signal"], sp["noise"])
    cov, fsky, nclip = _covariance(cfg, model, fid_full, sp, data)
    if nclip:
        log(f"  case {case.number}: {nclip} eigenvalue(s) of the per-bin map-map spectra "
            f"raised to make the Knox covariance positive definite (few realisations)")
    t = time.perf_counter()
    res = sample(data, cov, model, params, nwalkers=a.nwalkers,
                 nsteps=a.nsteps, discard=a.discard, thin=a.thin, seed=a.seed)
    t_mcmc = time.perf_counter() - t
    fis = fisher(model, params, cov, fiducial={n: fid[n] for n in params.free_names})
    kept = a.nsteps - a.discard
    summary = {
        "case": case.number, "title": case.title, "free": list(params.free_names),
        "maps": [str(x) for x in sp["labels"]], "nspec": int(sp["signal"].shape[1]),
        "nbins": int(len(sp["ell_eff"])), "ell_eff": [float(x) for x in sp["ell_eff"]],
        "nreal": int(len(sp["signal"])), "covariance": a.covariance, "fsky": fsky,
        "knox_eigenvalues_raised": nclip,
        "fiducial": {k: float(v) for k, v in fid.items()},
        "posterior": res.summary, "sigma_r": res.summary["r"]["std"],
        "sigma_r_fisher": float(fis.sigma[0]), "fisher_sigma": fis.as_dict(),
        "chi2_fiducial": float(((data - model.flat(fid_full)) @
                                np.linalg.solve(cov, data - model.flat(fid_full)))),
        "ndata": int(data.size),
        "acceptance_fraction": float(np.mean(res.acceptance_fraction)),
        "autocorr_time": [float(x) for x in res.autocorr_time],
        "kept_steps_over_tau": float(kept / np.nanmax(res.autocorr_time)),
        "mcmc_seconds": t_mcmc, "paper_sigma_r": PAPER_SIGMA_R[case.number],
    }
    save_npz(folder / "chain.npz", chain=res.chain, log_prob=res.log_prob,
             names=np.array(params.free_names), data=data, cov=cov,
             model_fiducial=model.flat(fid_full), fisher_covariance=fis.covariance,
             param_names=np.array(PARAM_NAMES))
    save_text(folder / "fit.json", json.dumps(summary, indent=1))
    plots.plot_triangle(folder / "triangle.png", res.flat_chain, list(params.free_names),
                        truths=[fid[n] for n in params.free_names],
                        fisher_cov=fis.covariance,
                        title=f"case {case.number}: {case.title}")
    nspec, nbins = sp["signal"].shape[1:]
    err = np.sqrt(np.diag(cov)).reshape(nspec, nbins)
    plots.plot_bb_data_model(folder / "spectra.png", sp["ell_eff"], data.reshape(nspec, nbins),
                             err, model.flat(fid_full).reshape(nspec, nbins),
                             _pair_labels(list(sp["labels"])))
    if summary["kept_steps_over_tau"] < 50:
        log(f"  case {case.number}: warning: the chain is only {summary['kept_steps_over_tau']:.0f}"
            f" autocorrelation times long (emcee advises ≥ 50): raise analysis.nsteps")
    log(f"  case {case.number} ({case.title}): sigma(r) = {summary['sigma_r']:.4f} (MCMC), "
        f"{summary['sigma_r_fisher']:.4f} (Fisher); paper {PAPER_SIGMA_R[case.number]}")
    return summary


def _pair_labels(labels):
    from .spectra import spectrum_pairs
    short = [s.replace("QUBIC ", "Q").replace("Planck ", "P").replace(" GHz", "")
             for s in labels]
    return [f"{short[i]}×{short[j]}" for i, j in spectrum_pairs(len(labels))]


# ---------------------------------------------------------------------------------------
# Driver and report
# ---------------------------------------------------------------------------------------
def run_forecast(cfg, cases=(1, 2, 3, 4), out=None, progress: bool = True,
                 log=print) -> dict:
    """Run (or resume) the chain for ``cases``; returns {case: fit summary} and writes
    the report of every case fitted so far in ``out`` (default ``<output>/forecast``)."""
    cfg.validate()
    cases = sorted(set(int(c) for c in cases))
    bad = [c for c in cases if c not in CASES]
    if bad or not cases:
        raise ValueError(f"case: must be among {sorted(CASES)} (got {bad or cases})")
    for c in cases:
        case_config(cfg, CASES[c])               # nrec / nsub consistency, before any work
    out = Path(cfg.output) / "forecast" if out is None else Path(out)
    _check_folder(cfg, out)
    t0 = time.perf_counter()
    results = {}
    noise = {}
    for c in cases:
        case = CASES[c]
        cc = case_config(cfg, case)
        nrec = cc.bands.nrec
        if nrec not in noise:
            log(f"noise Monte-Carlo, nrec {nrec} per band ({cfg.analysis.nreal} realisations)")
            noise[nrec] = _noise_maps(cfg, nrec, out, progress, log)
        sky = _sky_reconstruction(cfg, case, out, log)
        sp = _case_spectra(cfg, case, out, noise[nrec], sky, progress, log)
        results[c] = _fit_case(cfg, case, sp, out, log)
    report = write_report(cfg, out)
    log(f"forecast of case(s) {', '.join(map(str, cases))} in {time.perf_counter() - t0:.0f} s;"
        f" report: {report}")
    return results


def _ordering(sig: dict) -> tuple:
    return tuple(sorted(sig, key=sig.get))


def write_report(cfg, out) -> Path:
    """``report.md`` and ``forecast.json`` from every ``case<N>/fit.json`` in ``out``."""
    from ..io import save_text
    out = Path(out)
    fits = {}
    for c in CASES:
        f = out / f"case{c}" / "fit.json"
        if f.is_file():
            fits[c] = json.loads(f.read_text())
    a, m = cfg.analysis, cfg.mapmaking
    lines = [
        "# qubic_cl forecast: σ(r) for the seed paper's four cases", "",
        f"Configuration: bands {cfg.bands.bands} GHz, nside {cfg.nside}, "
        f"{cfg.instrument.ndet} detectors per focal plane, {cfg.pointing.strategy} pointing "
        f"({cfg.pointing.npointings} pointings), nsub {cfg.bands.nsub} ({cfg.bands.rule}), "
        f"noise scaled to {cfg.noise.effective_duration} years, {m.external} estimator "
        f"(external data outside the patch), convolution {m.convolution}, "
        f"{cfg.precision}.", "",
        f"Spectra: NaMaster BB, C1 apodisation {a.aposize}°, B purification, Δℓ = {a.nlb}, "
        f"ℓ_eff ≥ {a.lmin}, ℓ < {a.lmax or 2 * cfg.nside}. Likelihood: {a.nreal} noise "
        f"realisations, covariance '{a.covariance}'"
        + (f" (noise part '{a.noise_covariance}')" if a.covariance == "mc" else "")
        + f", sample variance {'on' if a.sample_variance else 'off'}; emcee "
        f"{a.nwalkers} walkers × {a.nsteps} steps (discard {a.discard}).", "",
        "| case | sky and data | free | maps | spectra × bins | f_sky | σ(r) MCMC | "
        "σ(r) Fisher | ⟨r⟩ | r 95% | acceptance | steps/τ | paper σ(r) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for c, f in fits.items():
        p = f["posterior"]["r"]
        lines.append(
            f"| {c} | {f['title']} | {', '.join(f['free'])} | {len(f['maps'])} | "
            f"{f['nspec']} × {f['nbins']} | {f['fsky']:.4f} | {f['sigma_r']:.4f} | "
            f"{f['sigma_r_fisher']:.4f} | {p['mean']:+.4f} | {p['upper95']:.4f} | "
            f"{f['acceptance_fraction']:.2f} | {f['kept_steps_over_tau']:.0f} | "
            f"{f['paper_sigma_r']} |")
    lines.append("")
    ordering = None
    if len(fits) == len(CASES):
        ordering = _ordering({c: f["sigma_r"] for c, f in fits.items()})
        same = ordering == PAPER_ORDER
        lines += [f"Ordering of σ(r) (smallest first): "
                  f"{' < '.join(f'case {c}' for c in ordering)}; the paper's: "
                  f"{' < '.join(f'case {c}' for c in PAPER_ORDER)} — "
                  f"{'reproduced' if same else 'NOT reproduced'}.", ""]
    lines += ["Per case: `case<N>/fit.json` (posterior summary, Fisher σ, diagnostics), "
              "`chain.npz`, `triangle.png` (posterior with Fisher ellipses), `spectra.png` "
              "(debiased data, 1σ errors and the fiducial model), `spectra.npz` (spectra of "
              "every realisation).", ""]
    save_text(out / "forecast.json", json.dumps(
        {"cases": {str(c): f for c, f in fits.items()},
         "ordering": list(ordering) if ordering else None,
         "paper_ordering": list(PAPER_ORDER)}, indent=1))
    return save_text(out / "report.md", "\n".join(lines))
