"""The system A x = b of a reconstruction: from a configuration, a pointing and the TOD of
each band, the focal-plane terms (acquisition, N⁻¹, bandpass-corrected TOD, optional
convolution), the unknown pixels and external data of the estimator
(``mapmaking.estimator``; :mod:`qubic_cl.mapmaking.pipeline` describes them), the
resolution and reference frequency of each map, and the block-Jacobi preconditioner
(``mapmaking.preconditioner``). The solve is :mod:`qubic_cl.mapmaking.pipeline`."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from .. import parallel
from ..config import ConfigError
from ..instrument import beams
from ..instrument.bands import SubBands
from ..instrument.instrument import QubicInstrument
from ..operators.acquisition import polychromatic_acquisition
from ..operators.convolution import (
    ConvolvedMaps,
    GaussianConvolution,
    kernel_fwhm,
    reconstructed_fwhm,
)
from ..operators.invn import InvN
from ..parallel import local_rows
from ..sky import bandpass_correction_maps
from ..sky.maps import SMOOTHING_ITER
from ..sky.model import foreground_sky
from ..sky.seds import dust_sed
from .blocks import block_diagonal, coupled_block_diagonal, sum_coupled_maps
from .external import external_data
from .preconditioner import BandsPreconditioner, BlockPreconditioner, CoupledBlockPreconditioner
from .problem import FocalPlaneTerm, PixelSet, SpectralImagingProblem
from .resolution import effective_frequency, effective_fwhm, scalar_response

__all__ = ["System", "batch_rhs", "build_system", "check_inputs", "check_truth",
           "inverse_noise", "make_preconditioner"]


def check_inputs(cfg, pointing, tods, rows=None):
    """ValueError naming the band and the array when the TOD ``tods`` {band: (tod, σ)}
    do not fit ``cfg`` and ``pointing``. ``rows`` {band: slice}: this rank's detectors
    under MPI, whose TOD and σ may be given alone instead of those of all the detectors."""
    ndet = cfg.instrument.ndet
    for band, (tod, sigma) in tods.items():
        if band not in cfg.bands.bands:
            raise ValueError(f"tod: band {band} is not in bands.bands = {cfg.bands.bands}")
        tod = np.asarray(tod)
        nloc = ndet if rows is None else rows[band].stop - rows[band].start
        if tod.shape not in ((ndet, pointing.nsamp), (nloc, pointing.nsamp)):
            raise ValueError(f"tod {band}: shape {tod.shape} does not match "
                             f"(instrument.ndet, pointing samples) = "
                             f"({ndet}, {pointing.nsamp})")
        if not np.all(np.isfinite(tod)):
            raise ValueError(f"tod {band}: contains NaN or inf")
        if np.asarray(sigma).shape != (len(tod),) or not np.all(np.asarray(sigma) > 0):
            raise ValueError(f"sigma {band}: must be ({ndet},) and > 0")
    missing = set(cfg.bands.bands) - set(tods)
    if missing:
        raise ValueError(f"tod: no data for band(s) {sorted(missing)}")



def inverse_noise(cfg, sigma, pointing, acq) -> InvN:
    """N⁻¹ on the device of one focal plane of ``cfg``: the white level σ (ndet,) [W] per
    sample, with the 1/f noise of ``[noise]`` (fknee, fslope), for the TOD of ``acq``
    (its padding and precision)."""
    n = cfg.noise
    return InvN(sigma, pointing.nsamp, pointing.period, n.fknee, n.fslope,
                nsamp_pad=acq.nsamp_pad, dtype=acq.dtype)


def check_truth(cfg, true_maps):
    """ValueError unless ``true_maps`` is None or {band: (nrec, 3, npix)} for ``cfg``."""
    if true_maps is None:
        return
    shape = (cfg.bands.nrec, 3, 12 * cfg.nside ** 2)
    for band in cfg.bands.bands:
        if band not in true_maps:
            raise ValueError(f"true_maps: no maps for band {band}")
        got = np.shape(true_maps[band])
        if got != shape:
            raise ValueError(f"true_maps {band}: shape {got} does not match (bands.nrec, 3, "
                             f"12 nside²) = {shape}")



@dataclass
class System:
    """The assembled map-making system: ``problem`` (A, pixels), ``b``, preconditioner
    ``M`` (or None) and what describes the maps."""

    problem: SpectralImagingProblem
    b: np.ndarray
    M: object
    nus: np.ndarray
    fwhm: np.ndarray
    bands: np.ndarray
    coverage: np.ndarray
    seenpix: np.ndarray
    truth: np.ndarray | None
    timings: dict
    #: {band: the TOD subtracted by the bandpass correction (ndet, nsamp) [W], or None}
    corrections: dict = field(default_factory=dict)
    #: per focal plane of ``problem``: its SubBands and its σ (ndet,) [W] (this rank's detectors)
    subbands: list = field(default_factory=list)
    sigmas: list = field(default_factory=list)
    #: {band: the range of packed detectors this rank holds} (all of them in one process)
    rows: dict = field(default_factory=dict)



def batch_rhs(sys_: System, cfgs, tods_list, true_maps_list) -> tuple:
    """(B (k, nmaps, 3, n), truths): the right-hand sides of k data sets that share the
    system ``sys_`` (built by :func:`build_system` for the first of them; the arguments
    as :func:`reconstruct_batch`, checked there), computed by one batched Hᵀ N⁻¹ pass, and
    the true maps of each (None where not given)."""
    problem = sys_.problem
    data, truths, ext = [], [], []
    for c, tods, true in zip(cfgs, tods_list, true_maps_list):
        per_band = []
        for band in c.bands.bands:
            tod = local_rows(np.asarray(tods[band][0], np.float64), sys_.rows[band],
                             c.instrument.ndet)
            if sys_.corrections.get(band) is not None:
                tod = tod - sys_.corrections[band]
            per_band.append(tod)
        data.append(per_band)
        truth = _truth(c, true, sys_.fwhm)
        truths.append(truth)
        if problem.ext_weight is not None:
            ext.append(_external(c, truth, sys_.bands, sys_.seenpix).maps)
    return problem.b_batch(data, ext if ext else None), truths



def build_system(cfg, pointing, tods: dict, true_maps: dict | None = None,
                 comm=None) -> System:
    """Everything :func:`reconstruct` needs before the PCG (same arguments); all input
    checks happen here, before any kernel runs. Under MPI (``comm`` of several ranks)
    this rank's focal-plane terms hold its range of detectors (:func:`parallel.detector_range`)."""
    cfg.validate()
    comm = parallel.current() if comm is None else comm
    rows = {band: parallel.detector_range(cfg, band, comm) for band in cfg.bands.bands}
    check_inputs(cfg, pointing, tods, rows)
    check_truth(cfg, true_maps)
    m = cfg.mapmaking
    if m.estimator in ("generic", "fixed-outside") and true_maps is None:
        raise ConfigError(f"mapmaking.estimator = {m.estimator!r} needs the true band maps "
                         "(to simulate the external data / the fixed outside sky)")
    if m.convolution == "appendix-b" and not cfg.sky.smoothing:
        raise ConfigError("mapmaking.convolution = 'appendix-b' describes data simulated with "
                         "sky.smoothing = true (convolution_in without convolution_out)")
    dtype = np.dtype(cfg.precision)
    nrec = cfg.bands.nrec
    timings = {}

    t = time.perf_counter()
    terms, acqs, sbs, nus, fwhms, band_of_map = [], [], [], [], [], []
    corrections = {}
    ndet = cfg.instrument.ndet
    for k, band in enumerate(cfg.bands.bands):
        inst = QubicInstrument.from_config(cfg, band)
        if comm.size > 1:
            inst = inst.subset(rows[band])
        sb = SubBands.from_config(cfg, band, reconstruction=True)
        conv = None
        fwhm_j = beams.peak_fwhm(sb.nu)
        if m.convolution == "operator":
            # H_i = Σ_j Δν_ij H_ij C_Kij: one input map per sub-frequency
            acq = polychromatic_acquisition(inst, pointing, cfg.nside, sb,
                                            per_subfrequency_maps=True, dtype=dtype)
            # Pass-through kernels I + A (B_K − 1) P M (convolution module docstring):
            # plain S_K S_min differs from the healpy.smoothing at fwhm_j of the simulated
            # sub-maps by 1.5-2% (iter 3) / 4-6% (iter 0) of the map RMS at nside 32,
            # the pass-through form by 1-3e-4 (iter 3, as healpy.smoothing) / 2-8e-4
            # (iter 0). iter 0: 2 transforms per kernel instead of 8 (the host part of an
            # iteration at nside 256 drops ~4x) for noiseless Q/U errors of 6-8% instead
            # of 6-7% at nside 32. Exact transpose, and symmetric, with iter 0.
            conv = ConvolvedMaps(cfg.nside, kernel_fwhm(fwhm_j, sb.map_index), sb.map_index,
                                 iter=0, passthrough=True)
            fwhms.append(reconstructed_fwhm(fwhm_j, sb.map_index))
            nus.append(sb.nu_rec)
        elif m.convolution == "appendix-b":
            acq = polychromatic_acquisition(inst, pointing, cfg.nside, sb, dtype=dtype)
            h = scalar_response(inst, pointing, cfg.nside, sb, dtype=dtype)
            sed = _sed(cfg)
            sed_j = np.ones(sb.nsub) if sed is None else sed(sb.nu)
            fwhms.append(effective_fwhm(h, sed_j, fwhm_j, sb.map_index))
            nus.append(effective_frequency(h, sb.nu, sb.map_index, sed))
        else:
            acq = polychromatic_acquisition(inst, pointing, cfg.nside, sb, dtype=dtype)
            fwhms.append(np.zeros(sb.nrec))
            nus.append(sb.nu_rec)
        tod, sigma = tods[band]
        tod = local_rows(np.asarray(tod, np.float64), rows[band], ndet)
        sigma = local_rows(np.asarray(sigma, np.float64), rows[band], ndet)
        corrections[band] = None
        if m.bandpass_correction and (cfg.sky.dust or cfg.sky.synchrotron):
            # The correction is part of the data's model (spec 4.5: the input sub-maps are
            # corrected), so it uses the simulation's sub-bands, not nsub_out / rule_out:
            # the corrected data are then those of the true band maps ⟨m_j^corr⟩ over the
            # simulation's nodes, whatever the reconstruction's sub-bands.
            sb_in = SubBands.from_config(cfg, band)
            fg = foreground_sky(cfg, sb_in)
            corr = bandpass_correction_maps(fg, sb_in)
            Hj = polychromatic_acquisition(inst, pointing, cfg.nside, sb_in,
                                           per_subfrequency_maps=True, dtype=dtype)
            corrections[band] = Hj(corr)
            tod = tod - corrections[band]
        invn = inverse_noise(cfg, sigma, pointing, acq)
        terms.append(FocalPlaneTerm(acq, invn, tod, slice(k * nrec, (k + 1) * nrec), conv,
                                    comm))
        acqs.append(acq)
        sbs.append(sb)
        band_of_map += [band] * nrec
    nmaps = nrec * len(terms)
    nus = np.concatenate(nus)
    fwhm_rec = np.concatenate(fwhms)
    band_of_map = np.array(band_of_map)
    timings["setup"] = time.perf_counter() - t

    # --- coverage, patch and unknowns ---------------------------------------------
    t = time.perf_counter()
    coverage = comm.sum(acqs[0].coverage())
    coverage = coverage / coverage.max()
    seenpix = coverage > m.coverage_cut
    reached = np.zeros_like(seenpix)
    for acq in acqs:
        cov_all = acq.T(np.ones(acq.shapeout)).reshape(acq.nmap, 3, -1)[:, 0].sum(axis=0)
        reached |= comm.sum(cov_all) > 0
    if m.convolution == "operator" and m.estimator == "generic":
        # H C depends on the sky far outside the pixels the peaks reach: the healpy
        # kernels C_K are band-limited (ℓ ≤ 3 nside − 1) hence global, not local (a
        # plain S_K keeps ~0.74 of a one-pixel impulse and rings over the whole sphere
        # at nside 32; the pass-through form leaks ~50x less, but not nothing).
        # Unknowns on the reached pixels only leave the sky outside them out of the
        # model (plain S_K: ~10% of the map RMS leaks in, Q/U errors of 2-3x their RMS
        # on noiseless data; the truth is not a solution). The unknowns
        # are therefore the full sky, the external data constraining them outside the
        # patch (fixed-outside models the outside sky through x_out instead).
        reached = np.ones_like(reached)
    on_patch = m.estimator in ("fixed-outside", "patch")
    pixels = PixelSet(cfg.nside, np.flatnonzero(seenpix if on_patch else reached))
    truth = _truth(cfg, true_maps, fwhm_rec)
    ext_w = ext_m = x_out = None
    if m.estimator == "generic":
        ext = _external(cfg, truth, band_of_map, seenpix)
        ext_w, ext_m = ext.weight, ext.maps
    elif m.estimator == "fixed-outside":
        x_out = truth
    problem = SpectralImagingProblem(terms, pixels, nmaps, ext_w, ext_m, x_out)
    b = problem.b()
    timings["coverage+rhs"] = time.perf_counter() - t

    # --- preconditioner -----------------------------------------------------------
    t = time.perf_counter()
    sigmas = [local_rows(np.asarray(tods[band][1], np.float64), rows[band], ndet)
              for band in cfg.bands.bands]
    M = make_preconditioner(m.preconditioner, problem, sbs, sigmas)
    timings["preconditioner"] = time.perf_counter() - t

    return System(problem, b, M, nus, fwhm_rec, band_of_map, coverage, seenpix, truth, timings,
                  corrections, sbs, sigmas, rows)



def make_preconditioner(kind: str, problem: SpectralImagingProblem, subbands, sigmas):
    """The PCG preconditioner M (a callable on the unknowns (nmaps, 3, n)) or None.

    kind : ``mapmaking.preconditioner``: ``coupled`` (per pixel, the inverse of the
    (3 nrec)² block of Hᵀ N⁻¹ H coupling the nrec sub-band maps of a band, plus the
    external weights on its diagonal), ``stokes`` (per map, the inverse 3×3 (I, Q, U)
    blocks) or ``none``. subbands, sigmas : per focal plane of ``problem``, its SubBands (the
    groups, for the per-sub-frequency maps of the convolution) and σ (ndet,) [W].
    Both are exact blocks of A; ``coupled`` equals ``stokes`` for nrec = 1 and captures
    the near-degeneracy of the sub-bands at a pixel (their central peaks coincide), which
    ``stokes`` leaves to the PCG (the comparison in validation/preconditioners.py).
    """
    if kind == "none":
        return None
    pixels, ext_w = problem.pixels, problem.ext_weight          # ext_w packed or None
    if kind == "stokes":
        blk = np.zeros((problem.nmaps, pixels.npix, 6))
        for term, sb, sigma in zip(problem.terms, subbands, sigmas):
            bd = term.reduce(block_diagonal(term.acq, sigma))
            if term.conv is not None:        # per sub-frequency → sum over each group
                bd = np.array([bd[sb.map_index == i].sum(axis=0) for i in range(sb.nrec)])
            blk[term.map_slice] = bd
        if ext_w is not None:                 # external weights on the II, QQ, UU entries
            for e, i in ((0, 0), (3, 1), (5, 2)):
                blk[:, pixels.pixels, e] += ext_w[:, i]
        return BlockPreconditioner(blk, pixels.pixels, stokes_axis=1).apply
    if kind != "coupled":
        raise ConfigError(f"mapmaking.preconditioner: must be one of coupled, stokes, none "
                         f"(got {kind!r})")
    parts = []
    for term, sb, sigma in zip(problem.terms, subbands, sigmas):
        c = term.reduce(coupled_block_diagonal(term.acq, sigma, pixels.pixels))
        if term.conv is not None:            # one map per sub-frequency → groups
            c = sum_coupled_maps(c, sb.map_index, sb.nrec)
        sl = term.map_slice
        parts.append((sl, CoupledBlockPreconditioner(
            c, pixels.pixels, sl.stop - sl.start,
            diag_extra=None if ext_w is None else ext_w[sl])))
    return BandsPreconditioner(parts).apply



def _truth(cfg, true_maps, fwhm_rec):
    """(nmaps, 3, npix) the true maps at the resolution of the reconstructed ones, or None."""
    if true_maps is None:
        return None
    truth = np.concatenate([true_maps[b] for b in cfg.bands.bands])
    if cfg.mapmaking.convolution == "operator" and not cfg.sky.smoothing:
        # the reconstructed map i is at the resolution of its highest frequency. With
        # sky.smoothing the given true maps are already the mean of the sub-maps smoothed
        # at their own fwhm_j (the reference's maps_input_convolved), within ~1e-2 of the
        # sub-maps at min fwhm_j: smoothing them again would double-smooth (7% of the I
        # RMS at nside 32), and the external data, made from the truth, would then
        # contradict the QUBIC data.
        truth = np.array([GaussianConvolution(cfg.nside, f, iter=SMOOTHING_ITER)(t)
                          for f, t in zip(fwhm_rec, truth)])
    return truth



def _external(cfg, truth, band_of_map, seenpix):
    m = cfg.mapmaking
    return external_data(truth, band_of_map, seenpix, seed=m.seed_planck,
                         noise=m.planck_noise, beam=m.planck_beam)



def _sed(cfg):
    """The SED (K_CMB, callable of ν [Hz]) weighting Appendix-B averages: the dust MBB
    when the sky has dust, None (CMB, flat) otherwise (spec 4.4)."""
    if not cfg.sky.dust:
        return None
    return lambda nu: dust_sed(nu, cfg.sky.beta_d, cfg.sky.T_d)
