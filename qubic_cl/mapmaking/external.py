"""External (Planck-like) data regularising the QUBIC patch edges.

For each reconstructed sub-band i, a Planck-like map of the band's sky: the "true" band
map (smoothed by the Planck beam of the matching channel if asked) plus white noise of
the channel's depth (``instrument.planck``), acquired by the identity (no beam in the
operator, no bandpass). Channel: 143 GHz for the 150-band maps, 217 GHz for the 220-band
maps. Weights N⁻¹_ext = 1/σ² per pixel and Stokes, multiplied by 0 inside the QUBIC
patch (the reference's ``weight_planck = 0``) and 1 outside.
"""
from __future__ import annotations

from dataclasses import dataclass

import healpy as hp
import numpy as np

from ..instrument.planck import CHANNEL, planck_noise, planck_sigma, smooth_to_beam

__all__ = ["ExternalData", "external_data"]


@dataclass
class ExternalData:
    """Planck-like data for the nmaps reconstructed maps.

    maps : (nmaps, 3, npix) data [µK_CMB]; weight : (nmaps, 3, npix) N⁻¹_ext [µK⁻²],
    zero inside the patch; channels : (nmaps,) Planck channel of each map [GHz].
    """

    maps: np.ndarray
    weight: np.ndarray
    channels: np.ndarray


def external_data(true_maps, bands_of_maps, inside, seed: int = 7, noise: bool = True,
                  beam: bool = True, level: float = 1.0) -> ExternalData:
    """Simulate the Planck-like data.

    true_maps : (nmaps, 3, npix) band maps [µK_CMB]; bands_of_maps : (nmaps,) 150/220 of
    each map; inside : (npix,) bool, the QUBIC patch (weight 0 there).
    The noise realisation of a channel (``planck_noise(channel, nside, seed)``) is drawn
    once and shared by all maps of that channel, as the reference does. ``level``
    scales σ.
    """
    true_maps = np.asarray(true_maps, float)
    nside = hp.npix2nside(true_maps.shape[-1])
    maps = np.empty_like(true_maps)
    weight = np.empty_like(true_maps)
    channels = np.array([CHANNEL[int(b)] for b in bands_of_maps])
    noises = {}
    for i, ch in enumerate(channels):
        sigma = planck_sigma(ch, nside) * level
        m = true_maps[i]
        if beam:
            m = smooth_to_beam(m, ch)
        if noise:
            if ch not in noises:
                noises[ch] = planck_noise(ch, nside, seed, level)
            m = m + noises[ch]
        maps[i] = m
        weight[i] = np.where(inside[None, :], 0.0, 1.0 / sigma[:, None] ** 2)
    return ExternalData(maps, weight, channels)
