"""The sky of a SimulationConfig: its CMB, foreground templates and band skies.

Maps are (3, npix) or (n, 3, npix) I, Q, U [µK_CMB], HEALPix RING, galactic, at the
configuration's nside; frequencies in Hz.
"""
from __future__ import annotations

import numpy as np

from ..instrument import beams
from ..instrument.bands import SubBands
from .cmb import cmb_map
from .foregrounds import beta_map, dust_maps, dust_template, read_template, sync_maps, sync_template
from .maps import band_maps, subfrequency_maps

__all__ = ["cmb_from_config", "foreground_templates", "foreground_maps", "band_sky",
           "foreground_sky", "sky_at"]


def cmb_from_config(cfg) -> np.ndarray:
    """(3, npix) the CMB realisation of ``[sky]`` (r, A_lens, seed_cmb), zero without
    ``sky.cmb``."""
    s = cfg.sky
    if not s.cmb:
        return np.zeros((3, 12 * cfg.nside ** 2))
    return cmb_map(cfg.nside, s.r, s.A_lens, seed=s.seed_cmb)


def foreground_templates(cfg):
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


def foreground_maps(cfg, nus, templates):
    """(dust, synchrotron) maps (n, 3, npix) at the frequencies ``nus`` [Hz] from the
    ``templates`` of :func:`foreground_templates`; None for a component that is off."""
    dust_t, beta, sync_t = templates
    s = cfg.sky
    dust = dust_maps(nus, dust_t, beta, s.T_d) if dust_t is not None else None
    sync = sync_maps(nus, sync_t, s.beta_s) if sync_t is not None else None
    return dust, sync


def sky_at(cfg, nus, dust: bool = True, synchrotron: bool = True) -> np.ndarray:
    """(n, 3, npix) the configuration's CMB plus (with ``dust`` / ``synchrotron``, when
    the sky model has them) its foregrounds at the frequencies ``nus`` [Hz], unsmoothed
    [µK_CMB] (e.g. the sky Planck-like channels see at their nominal frequencies)."""
    s = cfg.sky
    nus = np.asarray(nus, float)
    maps = np.repeat(cmb_map(cfg.nside, s.r, s.A_lens, seed=s.seed_cmb)[None], len(nus), axis=0)
    dust_t, beta, sync_t = foreground_templates(cfg)
    if dust and dust_t is not None:
        maps += dust_maps(nus, dust_t, beta, s.T_d)
    if synchrotron and sync_t is not None:
        maps += sync_maps(nus, sync_t, s.beta_s)
    return maps


def band_sky(cfg, sb: SubBands, cmb, templates):
    """(nsub, 3, npix) sub-frequency maps and (nrec, 3, npix) true band maps of one band
    [µK_CMB], each sub-map smoothed at its peak FWHM with ``sky.smoothing``."""
    dust, sync = foreground_maps(cfg, sb.nu, templates)
    fwhm = beams.peak_fwhm(sb.nu) if cfg.sky.smoothing else None
    submaps = subfrequency_maps(sb, cmb, dust=dust, sync=sync, fwhm=fwhm)
    return submaps, band_maps(submaps, sb)


def foreground_sky(cfg, sb: SubBands) -> np.ndarray:
    """(nsub, 3, npix) the foregrounds alone (dust + synchrotron) at ``sb.nu`` [µK_CMB],
    smoothed as the simulated sub-maps are (the model of the bandpass correction)."""
    dust_t, beta, sync_t = foreground_templates(cfg)
    npix = 12 * cfg.nside ** 2
    fg = np.zeros((sb.nsub, 3, npix))
    if dust_t is not None:
        fg += dust_maps(sb.nu, dust_t, beta, cfg.sky.T_d)
    if sync_t is not None:
        fg += sync_maps(sb.nu, sync_t, cfg.sky.beta_s)
    if cfg.sky.smoothing:
        fg = subfrequency_maps(sb, np.zeros((3, npix)), dust=fg, fwhm=beams.peak_fwhm(sb.nu))
    return fg
