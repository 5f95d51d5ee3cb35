"""Noise budget of the reconstructed maps: from the detectors' NEP to the map depth and
N_ℓ^BB, against an ideal imager (issue 12; spec 5, the NEP → NET → depth chain of the
reference's ``Qforecast.AnalyticalForecast``, spec 8.4).

Written by ``qubic-cl noise`` and by the forecast into each Monte-Carlo folder
(``<output>/forecast/noise_nrec<n>/noise_budget.md`` and ``noise_budget.json``).

Formulas, per physical band b, for the detectors d = 1..ndet of its focal plane:

* NEP_tot,d = √(NEP_det² + NEP_pho,d²) [W/√Hz]: the detector NEP (``noise.detector_nep``,
  0 without ``noise.detector``) and the photon NEP of :func:`~qubic_cl.instrument.nep.
  photon_nep` (0 without ``noise.photon``), the two white noises of the simulation.
* σ_d = NEP_tot,d/√(2τ) · f_T [W per sample] (:func:`~qubic_cl.noise.white_sigma`,
  :func:`~qubic_cl.noise.duration_factor`): τ the sampling period, f_T = √(nsamp τ/T),
  T = ``noise.effective_duration`` × 31557600 s (f_T = 1 and T = nsamp τ when it is 0).
  This is the σ of the simulated TOD and of N⁻¹.
* R_d [W/µK_CMB]: the response of the TOD to the CMB, the mean over samples of H·1_I, with
  H the band's polychromatic operator (:func:`~qubic_cl.operators.acquisition.
  polychromatic_acquisition`: Σ_j over every sub-frequency of the band) applied to a
  uniform 1 µK_CMB I map (Q = U = 0) in every sub-band; R_d,i with the map of sub-band i
  only (Σ_i R_d,i = R_d). For a uniform map every peak sees the same pixel value, so
  (H·1_I)_dt = Σ_j ½ K_νj Δν_j A_ap T_inst D_d Σ_p val_p(ν_j) whatever the pointing: the
  mean is taken over the first ``max_samples`` samples of the real pointing.
* NET_d = NEP_tot,d/(√2 R_d) [µK_CMB √s] (σ_d/R_d is the noise of one sample in µK_CMB,
  for the time T/nsamp each sample stands for); the array's NET_b = (Σ_d NET_d⁻²)^(−1/2).
* Ideal depth: an imager with one beam (the synthesized beam's total response R_d in a
  single peak), the same detectors, the same nsamp samples and the same effective
  duration T, spreading its time uniformly over the patch of area A (the seenpix area
  [arcmin²]), gives each pixel of area a the time T a/A per detector, so
  σ_pix² = NET_b² A/(T a), i.e.

      depth_I = σ_pix √a = NET_b √(A/T) = √(A/(nsamp Σ_d (R_d/σ_d)²))   [µK·arcmin],
      depth_Q = depth_U = √2 depth_I

  (a polarimeter measures I + Q cos 2φ + U sin 2φ with the same response R_d to Q, U as
  to I, and with uniformly spread angles ⟨cos² 2φ⟩ = ½). It scales as 1/√(ndet T).
* Measured depth of map k, Stokes s: depth_k,s = ⟨√(mean_{p∈patch} m_r,k,s,p²)⟩_r θ_pix,
  the RMS over the patch of noise realisation r times the pixel side θ_pix = √Ω_pix
  [arcmin], averaged over the realisations (with its standard error). For nrec > 1, also
  the depth of the mean of a band's nrec maps (their correlations included).
* N_ℓ^BB: the mean over realisations of the NaMaster BB auto-spectrum D_ℓ [µK²] of each
  noise map on the patch with the analysis' settings (spec 8.1: C1-apodised seenpix,
  B purification, ``analysis.nlb``, ``lmin``, ``lmax``; ``spectra.CrossSpectra``), reusing
  the forecast's noise spectra when given; and the white-noise spectrum of the ideal
  Q/U depth, D_ℓ = ℓ(ℓ+1)/2π (depth_QU π/10800)² (depth in µK·rad).
* ratio = measured depth / ideal depth of the map's band: what the synthesized-beam
  deconvolution (nrec = 1) and the spectral imaging (nrec > 1) cost in sensitivity.
  An imager with one beam cannot split its band (its sub-band maps are degenerate), so
  the sub-band maps are compared with the whole band's ideal depth.

``noise_budget(cfg, realisations, nrec)`` is the computation (a dict, JSON-ready);
``write_noise_budget(budget, folder)`` writes the Markdown and JSON files atomically.
"""
from __future__ import annotations

import copy
import json
from pathlib import Path

import healpy as hp
import numpy as np

__all__ = ["BUDGET_JSON", "BUDGET_MD", "budget_markdown", "forecast_noise_spectra",
           "ideal_depth", "measured_depth", "noise_bb_spectra", "noise_budget",
           "tod_response", "white_noise_dell", "write_noise_budget"]

BUDGET_MD = "noise_budget.md"
BUDGET_JSON = "noise_budget.json"
#: arcmin per radian
_ARCMIN = 10800.0 / np.pi


# --------------------------------------------------------------------------------------
# The pieces
# --------------------------------------------------------------------------------------
def _short_pointing(pointing, max_samples):
    from ..pointing import Pointing
    if max_samples is None or pointing.nsamp <= max_samples:
        return pointing
    n = int(max_samples)
    return Pointing.from_rotations(pointing.galactic_to_instrument()[:n],
                                   pointing.angle_hwp[:n], period=pointing.period)


def tod_response(cfg, band: int, pointing=None, max_samples: int | None = 64,
                 instrument=None) -> np.ndarray:
    """(ndet, nrec) R_d,i [W/µK_CMB]: mean over samples of the band's polychromatic H
    (the simulation's sub-frequencies, ``bands.nsub``/``rule``, ``bands.nrec`` maps)
    applied to a uniform 1 µK_CMB I map in sub-band i (Q = U = 0), per detector.

    The TOD of a uniform map does not depend on the pointing; the mean is over the first
    ``max_samples`` samples of ``pointing`` (default the configuration's; None: all)."""
    from ..instrument.bands import SubBands
    from ..instrument.instrument import QubicInstrument
    from ..operators.acquisition import polychromatic_acquisition
    from ..scanning import pointing_from_config
    inst = QubicInstrument.from_config(cfg, band) if instrument is None else instrument
    sb = SubBands.from_config(cfg, band)
    p = _short_pointing(pointing_from_config(cfg) if pointing is None else pointing,
                        max_samples)
    H = polychromatic_acquisition(inst, p, cfg.nside, sb, dtype=cfg.precision)
    out = np.empty((inst.ndet, sb.nrec))
    for i in range(sb.nrec):
        x = np.zeros((sb.nrec, 3, H.npix))
        x[i, 0] = 1.0
        out[:, i] = np.asarray(H(x.reshape(H.shapein)), float).mean(axis=1)
    return out


def ideal_depth(net, duration_s: float, area_arcmin2: float) -> tuple[float, float]:
    """(depth_I, depth_QU) [µK·arcmin] of the ideal imager: detectors of NETs ``net``
    [µK·√s] (any shape, all combined), each observing for ``duration_s`` [s] spread
    uniformly over ``area_arcmin2``: depth_I = (Σ_d NET_d⁻²)^(−1/2) √(A/T),
    depth_QU = √2 depth_I."""
    net = np.asarray(net, float).ravel()
    if net.size == 0 or np.any(np.isnan(net) | (net < 0)):
        raise ValueError("net: need NETs >= 0 (µK·√s)")
    if not (duration_s > 0 and area_arcmin2 > 0):
        raise ValueError(f"duration_s and area_arcmin2 must be > 0 (got {duration_s}, "
                         f"{area_arcmin2})")
    if np.any(net == 0):
        return 0.0, 0.0
    net_array = float(np.sum(net ** -2.0) ** -0.5)      # inf NETs (R = 0) add nothing
    d = net_array * np.sqrt(area_arcmin2 / duration_s)
    return float(d), float(np.sqrt(2) * d)


def measured_depth(maps, seenpix, nside: int | None = None):
    """Depth [µK·arcmin] of noise maps (nreal, nmaps, 3, npix) [µK] on ``seenpix``:
    (mean over realisations, standard error), each (nmaps, 3), of RMS_patch × θ_pix,
    θ_pix = √Ω_pix [arcmin]."""
    m = np.asarray(maps)
    if m.ndim != 4 or m.shape[2] != 3:
        raise ValueError(f"maps: need (nreal, nmaps, 3, npix) (got {m.shape})")
    seen = np.asarray(seenpix, bool)
    if seen.shape != (m.shape[-1],) or not seen.any():
        raise ValueError("seenpix: need a non-empty (npix,) patch of the maps' nside")
    nside = hp.npix2nside(m.shape[-1]) if nside is None else int(nside)
    return _patch_depth(m[..., seen], hp.nside2resol(nside, arcmin=True))


def _patch_depth(x, side):
    """(mean, standard error) over axis 0 of √(mean over the last axis of x²) × side."""
    depth = np.sqrt(np.mean(np.asarray(x, np.float64) ** 2, axis=-1)) * side
    nreal = depth.shape[0]
    err = depth.std(axis=0, ddof=1) / np.sqrt(nreal) if nreal > 1 else np.full(
        depth.shape[1:], np.nan)
    return depth.mean(axis=0), err


def white_noise_dell(depth_uk_arcmin, ell) -> np.ndarray:
    """D_ℓ = ℓ(ℓ+1)/2π (depth/θ)² [µK²] of white noise of ``depth`` [µK·arcmin]
    (θ = 1 arcmin in rad): the spectrum N_ℓ = (depth [µK·rad])²."""
    ell = np.asarray(ell, float)
    return ell * (ell + 1) / (2 * np.pi) * (float(depth_uk_arcmin) / _ARCMIN) ** 2


def noise_bb_spectra(cfg, realisations, cache_dir=None) -> dict:
    """NaMaster BB auto-spectra of every noise map with the analysis' settings (spec 8.1;
    ``spectra.CrossSpectra``, workspaces cached in ``cache_dir``): dict ``ell_eff``
    (nbins,), ``bb`` (nreal, nmaps, nbins) D_ℓ [µK²], ``source``. The auto-spectra carry
    a unit beam whatever the maps' resolutions (spec 8.2), so one workspace serves all."""
    from .spectra import Binning, CrossSpectra, make_mask
    a = cfg.analysis
    maps = realisations["maps"]
    mask = make_mask(realisations["seenpix"], aposize_deg=a.aposize)
    binning = Binning(cfg.nside, nlb=a.nlb, lmax=a.lmax or None, lmin=a.lmin)
    cs = CrossSpectra(mask, binning, np.zeros(maps.shape[1]), cache_dir=cache_dir)
    bb = np.array([np.diagonal(cs.compute(maps[r].astype(np.float64))).T
                   for r in range(maps.shape[0])])
    return {"ell_eff": binning.ell_eff, "bb": bb, "source": "computed (NaMaster)"}


def forecast_noise_spectra(cfg, out, nrec: int, nmaps: int, nreal: int,
                           noise: dict | None = None) -> dict | None:
    """The noise BB auto-spectra of the first ``nmaps`` (QUBIC) maps from a forecast
    case of ``nrec`` maps per band already in ``out`` (``case<N>/spectra.npz`` with the
    current binning and at least ``nreal`` realisations: the first ``nreal``), or None.

    noise : the realisations the budget is of (``montecarlo.load_realizations``). When
        given, a case whose rows carry the fingerprint of their maps is used only if
        they are those of these noise maps and of the case's sky reconstruction in
        ``out`` (``forecast._map_fingerprints``): the spectra of noise maps recomputed
        since (with another batching, say) are not taken for these. Files of earlier
        versions, without fingerprints, are trusted."""
    from ..io import load_npz
    from .cases import CASES, case_config
    from .forecast import _binning_key, _map_fingerprints, _sky_path, same_binning
    from .spectra import spectrum_pairs
    for number, case in CASES.items():
        if case_config(cfg, case).bands.nrec != nrec:
            continue
        path = Path(out) / f"case{number}" / "spectra.npz"
        if not path.is_file():
            continue
        channels = list(cfg.analysis.planck_channels) if case.planck else []
        try:
            sp = load_npz(path)
        except ValueError:
            continue
        if not same_binning(sp.get("key"), _binning_key(cfg, case, channels)):
            continue
        nl = np.asarray(sp["noise"])[:nreal]
        ntot = len(sp["labels"])
        if nl.shape[0] != nreal or ntot < nmaps:
            continue
        if noise is not None and "fingerprint" in sp:
            sky = _sky_path(cfg, case, out)
            try:
                fps = _map_fingerprints(noise, load_npz(sky), nreal)
            except (OSError, ValueError):           # no sky file (or damaged): unverified
                continue
            if not np.array_equal(np.asarray(sp["fingerprint"])[:nreal], fps):
                continue
        pairs = spectrum_pairs(ntot)
        idx = [pairs.index((i, i)) for i in range(nmaps)]
        return {"ell_eff": np.asarray(sp["ell_eff"]), "bb": nl[:, idx],
                "source": f"forecast case {number} ({path.name})"}
    return None


# --------------------------------------------------------------------------------------
# The budget
# --------------------------------------------------------------------------------------
def _stats(x) -> dict:
    x = np.asarray(x, float)
    return {"mean": float(x.mean()), "min": float(x.min()), "max": float(x.max())}


def noise_budget(cfg, realisations, nrec: int, spectra=None, cache_dir=None,
                 max_samples: int | None = 64, pointing=None) -> dict:
    """The noise budget of ``nrec`` maps per band (the module docstring's formulas).

    Parameters
    ----------
    cfg : SimulationConfig of the Monte-Carlo (its ``bands.nrec`` is replaced by nrec).
    realisations : dict with ``maps`` (nreal, nrec·nbands, 3, npix) noise maps [µK_CMB]
        and ``seenpix`` (npix,) (``montecarlo.load_realizations``), ``nus`` [Hz]
        optional.
    spectra : None (compute the NaMaster N_ℓ^BB, workspaces in ``cache_dir``), False
        (skip them), or a dict ``ell_eff``, ``bb`` (nreal, nmaps, nbins) [µK²], ``source``
        (e.g. :func:`forecast_noise_spectra`).
    max_samples, pointing : for :func:`tod_response`.

    Returns a JSON-ready dict: ``bands`` (per band: NEPs, σ, response, NET, ideal
    depths), ``maps`` (per map: measured depth, ratio, N_ℓ^BB), ``band_mean`` (nrec > 1),
    ``patch``, ``ell_eff``, ``pcg`` (how far the realisations' PCGs went,
    ``montecarlo.pcg_summary``, when ``realisations`` has their record), and the
    settings.
    """
    from .. import constants as C
    from ..instrument.instrument import QubicInstrument
    from ..instrument.nep import photon_nep
    from ..noise import duration_factor, white_sigma
    from ..scanning import pointing_from_config
    from .montecarlo import pcg_summary
    c = copy.deepcopy(cfg)
    c.bands.nrec = int(nrec)
    c.validate()
    bands = list(c.bands.bands)
    maps = np.asarray(realisations["maps"])
    seen = np.asarray(realisations["seenpix"], bool)
    nmaps = nrec * len(bands)
    if maps.ndim != 4 or maps.shape[1] != nmaps or maps.shape[2] != 3:
        raise ValueError(f"realisations: maps must be (nreal, {nmaps}, 3, npix) for nrec "
                         f"{nrec} and bands {bands} (got {maps.shape})")
    if maps.shape[-1] != 12 * c.nside ** 2:
        raise ValueError(f"realisations: maps of {maps.shape[-1]} pixels, not nside {c.nside}")
    nreal = maps.shape[0]
    nside = c.nside
    side = hp.nside2resol(nside, arcmin=True)
    npatch = int(seen.sum())
    if npatch == 0:
        raise ValueError("realisations: empty seenpix")
    area = npatch * side ** 2                                   # arcmin²
    pointing = pointing_from_config(c) if pointing is None else pointing
    nsamp, tau = pointing.nsamp, pointing.period
    n = c.noise
    T_eff = n.effective_duration or None
    duration = T_eff * C.JULIAN_YEAR if T_eff else nsamp * tau
    f_T = duration_factor(nsamp, tau, T_eff)
    nep_det = float(n.detector_nep if n.detector else 0.0)

    out_bands = []
    for band in bands:
        inst = QubicInstrument.from_config(c, band)
        pho = photon_nep(inst) if n.photon else np.zeros(inst.ndet)
        tot = np.hypot(nep_det, pho)
        sigma = white_sigma(tot, tau) * f_T
        R_i = tod_response(c, band, pointing, max_samples, instrument=inst)
        R = R_i.sum(axis=1)
        with np.errstate(divide="ignore"):
            net = tot / (np.sqrt(2) * R)
            net_array = float(np.sum(net ** -2.0) ** -0.5)
        dI, dP = ideal_depth(net, duration, area)
        out_bands.append({
            "band": band, "ndet": inst.ndet, "nsub": c.bands.nsub,
            "detector_nep": nep_det, "photon_nep": _stats(pho), "total_nep": _stats(tot),
            "sigma_sample": _stats(sigma),
            "response": _stats(R), "response_subband_mean": R_i.mean(axis=0).tolist(),
            "net_det": _stats(net), "net_array": net_array,
            "ideal_depth_I": dI, "ideal_depth_QU": dP,
            "per_detector": {"photon_nep": pho.tolist(), "sigma_sample": sigma.tolist(),
                             "response": R.tolist(), "net": net.tolist()},
        })

    depth, err = measured_depth(maps, seen, nside)
    nus = realisations.get("nus")
    nus = np.full(nmaps, np.nan) if nus is None else np.asarray(nus, float)
    ideal = np.array([[b["ideal_depth_I"], b["ideal_depth_QU"], b["ideal_depth_QU"]]
                      for b in out_bands])                        # (nbands, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = depth / np.repeat(ideal, nrec, axis=0)

    sp, sp_note = None, None
    if spectra is None:
        try:
            sp = noise_bb_spectra(c, realisations, cache_dir)
        except ValueError as e:            # patch or binning unusable at this nside
            sp_note = str(e)
    elif spectra is not False:
        sp = spectra
        if np.asarray(sp["bb"]).shape[:2] != (nreal, nmaps):
            raise ValueError(f"spectra: bb must be ({nreal}, {nmaps}, nbins) "
                             f"(got {np.asarray(sp['bb']).shape})")
    ell = None if sp is None else np.asarray(sp["ell_eff"], float)
    nl = None if sp is None else np.asarray(sp["bb"], float).mean(axis=0)
    nl_err = None if sp is None or nreal < 2 else \
        np.asarray(sp["bb"], float).std(axis=0, ddof=1) / np.sqrt(nreal)

    out_maps = []
    for k in range(nmaps):
        b = k // nrec
        entry = {"index": k, "band": bands[b], "subband": k % nrec,
                 "nu_GHz": float(nus[k]) / 1e9 if np.isfinite(nus[k]) else None,
                 "depth": depth[k].tolist(), "depth_err": err[k].tolist(),
                 "ratio": ratio[k].tolist(),
                 "ratio_QU": float(np.mean(ratio[k, 1:]))}
        if nl is not None:
            entry["nl_bb"] = nl[k].tolist()
            entry["nl_bb_err"] = None if nl_err is None else nl_err[k].tolist()
            entry["nl_bb_over_ideal_white"] = (
                nl[k] / white_noise_dell(out_bands[b]["ideal_depth_QU"], ell)).tolist()
        out_maps.append(entry)
    for ob in out_bands:
        if nl is not None:
            ob["nl_bb_ideal_white"] = white_noise_dell(ob["ideal_depth_QU"], ell).tolist()

    band_mean = []
    if nrec > 1:
        for b, band in enumerate(bands):
            mm = maps[:, b * nrec:(b + 1) * nrec][..., seen].astype(np.float64).mean(axis=1)
            d, e = _patch_depth(mm[:, None], side)
            with np.errstate(divide="ignore", invalid="ignore"):
                r = d[0] / ideal[b]
            band_mean.append({"band": band, "depth": d[0].tolist(), "depth_err": e[0].tolist(),
                              "ratio": r.tolist(), "ratio_QU": float(np.mean(r[1:]))})

    return _clean({
        "nrec": int(nrec), "bands_GHz": bands, "nside": nside, "nreal": int(nreal),
        "nmaps": nmaps, "nsamp": int(nsamp), "period_s": float(tau),
        "effective_duration_yr": float(n.effective_duration),
        "duration_s": float(duration), "duration_factor": float(f_T),
        "response_samples": int(min(nsamp, max_samples or nsamp)),
        "estimator": c.mapmaking.estimator, "precision": c.precision,
        "patch": {"npix": npatch, "fsky": npatch / seen.size,
                  "area_arcmin2": float(area), "area_deg2": float(area / 3600),
                  "pixel_side_arcmin": float(side)},
        "bands": out_bands, "maps": out_maps, "band_mean": band_mean,
        "ell_eff": None if ell is None else ell.tolist(),
        "nl_bb_source": None if sp is None else sp.get("source", "given"),
        "nl_bb_unavailable": sp_note if spectra is None and sp is None else
        ("not computed" if spectra is False else None),
        "pcg": pcg_summary(realisations) if "niter" in realisations else None,
        "units": {"nep": "W/sqrt(Hz)", "sigma_sample": "W", "response": "W/uK_CMB",
                  "net": "uK_CMB sqrt(s)", "depth": "uK_CMB arcmin", "nl_bb": "D_ell uK^2"},
    })


def _clean(x):
    """JSON-ready: numpy scalars to Python, non-finite floats to None."""
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x


# --------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------
def _g(x, p=4):
    return "—" if x is None else f"{x:.{p}g}"


def budget_markdown(budget: dict, reference: dict | None = None) -> str:
    """The Markdown report of a budget; ``reference``: the nrec = 1 budget of the same
    set-up (its band maps' depths are then compared with the sub-band maps')."""
    B = budget
    nrec = B["nrec"]
    pt = B["patch"]
    dur = (f"{B['effective_duration_yr']:g} years ({B['duration_s']:.4g} s, noise per "
           f"sample × {B['duration_factor']:.4g})" if B["effective_duration_yr"]
           else f"{B['duration_s']:.4g} s (no rescaling)")
    lines = [
        f"# Noise budget: {nrec} map{'s' if nrec > 1 else ''} per band", "",
        f"Bands {B['bands_GHz']} GHz, nside {B['nside']}, {B['nsamp']} samples of "
        f"{B['period_s']:g} s standing for {dur}; {B['nreal']} noise realisations "
        f"({B['estimator']} estimator, {B['precision']}). Patch (seenpix): {pt['npix']} "
        f"pixels, {pt['area_deg2']:.4g} deg² (f_sky {pt['fsky']:.4f}), pixel side "
        f"{pt['pixel_side_arcmin']:.4g} arcmin.", "",
    ]
    if B.get("pcg"):
        from .montecarlo import pcg_text
        lines += [f"PCG of the noise maps: {pcg_text(B['pcg'])}.", ""]
    lines += [
        "## Detectors: NEP → σ → NET → ideal depth", "",
        "Per band, mean [min, max] over the detectors. NEP_tot = √(NEP_det² + NEP_pho²); "
        "σ = NEP_tot/√(2τ) × duration factor (the TOD white noise); R = mean of H·1 (a "
        "uniform 1 µK_CMB I map, all sub-frequencies of the band, over the first "
        f"{B['response_samples']} samples: it does not depend on the pointing); "
        "NET = NEP_tot/(√2 R); NET_array = (Σ NET⁻²)^-1/2. Ideal depth: one beam, the "
        "same detectors, samples and duration T, time spread uniformly over the patch "
        "area A: depth_I = NET_array √(A/T), depth_Q/U = √2 depth_I.", "",
        "| band | ndet | NEP_det [W/√Hz] | NEP_pho [W/√Hz] | NEP_tot [W/√Hz] | σ/sample [W] | "
        "R [W/µK_CMB] | NET_det [µK√s] | NET_array [µK√s] | ideal depth I [µK·arcmin] | "
        "ideal depth Q/U [µK·arcmin] |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]

    def s(d, p=4):
        return f"{d['mean']:.{p}g} [{d['min']:.3g}, {d['max']:.3g}]"
    for b in B["bands"]:
        lines.append(
            f"| {b['band']} | {b['ndet']} | {b['detector_nep']:.4g} | {s(b['photon_nep'])} | "
            f"{s(b['total_nep'])} | {s(b['sigma_sample'])} | {s(b['response'])} | "
            f"{s(b['net_det'])} | {b['net_array']:.4g} | {b['ideal_depth_I']:.4g} | "
            f"{b['ideal_depth_QU']:.4g} |")
    if nrec > 1:
        lines += ["", "Response per sub-band (mean over detectors) [W/µK_CMB]: " + "; ".join(
            f"{b['band']} GHz " + ", ".join(f"{r:.4g}" for r in b["response_subband_mean"])
            for b in B["bands"])]
    lines += [
        "", "## Measured map depth on the patch", "",
        "RMS over the patch × pixel side, mean ± standard error over the realisations; "
        "ratio = measured / ideal depth of the band (I: depth_I, Q and U: depth_Q/U).", "",
        "| map | ν [GHz] | depth I | depth Q | depth U | ratio I | ratio Q | ratio U |",
        "|---|---|---|---|---|---|---|---|",
    ]

    def pm(v, e):
        return _g(v) if e is None or v is None else f"{v:.4g} ± {e:.2g}"
    for m in B["maps"]:
        lines.append(
            f"| {m['index']} ({m['band']} GHz, sub-band {m['subband']}) | {_g(m['nu_GHz'], 5)} | "
            + " | ".join(pm(v, e) for v, e in zip(m["depth"], m["depth_err"])) + " | "
            + " | ".join(_g(r, 3) for r in m["ratio"]) + " |")
    for m in B["band_mean"]:
        lines.append(
            f"| mean of the {m['band']} GHz maps | — | "
            + " | ".join(pm(v, e) for v, e in zip(m["depth"], m["depth_err"])) + " | "
            + " | ".join(_g(r, 3) for r in m["ratio"]) + " |")

    lines += ["", "## N_ℓ^BB of the noise maps on the patch", ""]
    if B["ell_eff"] is None:
        lines.append(f"Not available: {B['nl_bb_unavailable']}.")
    else:
        lines += [
            f"D_ℓ [µK²], mean over the realisations ({B['nl_bb_source']}); 'white ideal': "
            "ℓ(ℓ+1)/2π × (ideal Q/U depth in µK·rad)², the spectrum of the ideal imager's "
            "white noise.", "",
            "| ℓ_eff | " + " | ".join(f"map {m['index']}" for m in B["maps"]) + " | "
            + " | ".join(f"white ideal {b['band']}" for b in B["bands"]) + " |",
            "|---" * (1 + len(B["maps"]) + len(B["bands"])) + "|"]
        for j, ell in enumerate(B["ell_eff"]):
            lines.append(f"| {ell:.1f} | " + " | ".join(f"{m['nl_bb'][j]:.4g}" for m in B["maps"])
                         + " | " + " | ".join(f"{b['nl_bb_ideal_white'][j]:.4g}"
                                             for b in B["bands"]) + " |")

    lines += ["", "## What the deconvolution and the spectral imaging cost", ""]
    for b in B["bands"]:
        ms = [m for m in B["maps"] if m["band"] == b["band"]]
        qu = [m["ratio_QU"] for m in ms]
        iq = [m["ratio"][0] for m in ms]
        what = ("the synthesized-beam deconvolution" if nrec == 1 else
                f"the synthesized-beam deconvolution and the spectral imaging into {nrec} "
                f"sub-bands")
        text = (f"- {b['band']} GHz: the Q/U depth of the reconstructed map"
                f"{'s' if nrec > 1 else ''} is "
                + ", ".join(_g((m["depth"][1] + m["depth"][2]) / 2) for m in ms)
                + f" µK·arcmin against {_g(b['ideal_depth_QU'])} µK·arcmin for the ideal "
                f"imager: {what} cost{'s' if nrec == 1 else ''} a factor "
                + ", ".join(_g(r, 3) for r in qu) + " in Q/U depth (I: "
                + ", ".join(_g(r, 3) for r in iq) + "), i.e. "
                + ", ".join(_g(None if r is None else r * r, 3) for r in qu)
                + " × the observing time for the same depth.")
        bm = [m for m in B["band_mean"] if m["band"] == b["band"]]
        if bm:
            text += (f" The mean of the {nrec} sub-band maps reaches "
                     f"{_g((bm[0]['depth'][1] + bm[0]['depth'][2]) / 2)} µK·arcmin in Q/U "
                     f"({_g(bm[0]['ratio_QU'], 3)} × ideal; I: {_g(bm[0]['ratio'][0], 3)}).")
        if reference is not None and nrec > 1:
            ref = [m for m in reference["maps"] if m["band"] == b["band"]]
            r1 = ref[0]["ratio_QU"] if ref else None
            if r1 and all(r is not None for r in qu):
                text += (f" With one map per band (noise_nrec1) the ratio is {r1:.3g}: the "
                         f"spectral imaging alone costs "
                         + ", ".join(f"{r / r1:.3g}" for r in qu) + " per sub-band map.")
        lines.append(text)
    return "\n".join(lines) + "\n"


def write_noise_budget(budget: dict, folder) -> tuple[Path, Path]:
    """Write ``noise_budget.md`` and ``noise_budget.json`` into ``folder`` (atomically);
    for nrec > 1 the Markdown compares with ``../noise_nrec1/noise_budget.json`` when
    present. Returns the two paths."""
    from ..io import read_json, save_text
    folder = Path(folder)
    reference = None
    if budget["nrec"] > 1:
        ref = folder.parent / "noise_nrec1" / BUDGET_JSON
        if ref.is_file():
            try:
                r = read_json(ref)
                if r.get("bands_GHz") == budget["bands_GHz"] and r.get("nrec") == 1:
                    reference = r
            except ValueError:
                reference = None
    md = save_text(folder / BUDGET_MD, budget_markdown(budget, reference))
    js = save_text(folder / BUDGET_JSON, json.dumps(budget, indent=1))
    return md, js
