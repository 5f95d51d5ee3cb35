"""Noise of the QUBIC TOD: white levels, PSD model and seeded realizations (spec 5.1, 5.2,
5.4).

Model. Each detector d sees two independent Gaussian noises, the detector noise
(NEP_det, 4.7e-17 W/√Hz) and the photon noise (NEP_pho,d of
:mod:`qubic_cl.instrument.nep`). A NEP [W/√Hz] becomes a white level per sample
σ = NEP/√(2 τ_s) [W], τ_s the sampling period [s], and the two add in quadrature:
σ_d² = σ_det² + σ_pho,d². Both share the spectral shape

    S(f) = 1 + (fknee/|f|)^fslope,    PSD_d(f) = σ_d² τ_s S(f)   [W²/Hz, two-sided],

so the white part integrates over [−f_s/2, f_s/2] to σ_d² (fknee = 0: white noise). This
is the PSD from which the reference builds N⁻¹ (spec 5.2); the reference's simulator puts
the 1/f part on the detector noise only.

Effective duration (spec 5.1): the nsamp simulated samples stand for T_eff years of
data, so noise levels are multiplied by √(nsamp τ_s/(T_eff · 31557600 s)) (off when
``effective_duration`` is None).

Random streams. Every (seed, band, detector, purpose) has its own stream,
``Generator(PCG64(SeedSequence([seed, band, packed index, purpose])))`` with purpose 0
for the detector noise and 1 for the photon noise: a detector's noise does not depend on
which other detectors are simulated, or in which order, and the detector and photon
draws are independent (the paper-era reference code reseeded both with the same seed,
so its detector and photon draws were identical: total noise (σ_det + σ_pho) z per sample,
while its N⁻¹ assumed σ_det² + σ_pho²).
"""
from __future__ import annotations

import numpy as np

from . import constants as C
from .device import real_dtype
from .instrument.nep import DETECTOR_NEP, photon_nep

__all__ = ["PURPOSE_DETECTOR", "PURPOSE_PHOTON", "check_int", "check_one_over_f",
           "duration_factor", "noise_psd", "noise_rng", "noise_sigma", "noise_tod", "psd_shape",
           "white_sigma"]

PURPOSE_DETECTOR = 0
PURPOSE_PHOTON = 1
#: largest number of (detector × FFT sample) values held at once by noise_tod
_BLOCK = 1 << 22


# --- validation ------------------------------------------------------------------------
def check_int(value, name, minimum=1) -> int:
    """``value`` as an int, which must be >= ``minimum`` (ValueError naming ``name``)."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < minimum:
        raise ValueError(f"{name}: must be an integer >= {minimum} (got {value!r})")
    return int(value)


def _positive(value, name) -> float:
    v = float(value)
    if not (np.isfinite(v) and v > 0):
        raise ValueError(f"{name}: must be finite and > 0 (got {value!r})")
    return v


def _non_negative(value, name) -> float:
    v = float(value)
    if not (np.isfinite(v) and v >= 0):
        raise ValueError(f"{name}: must be finite and >= 0 (got {value!r})")
    return v


def check_one_over_f(fknee, fslope):
    """Validated (fknee [Hz] >= 0, fslope > 0)."""
    return _non_negative(fknee, "fknee"), _positive(fslope, "fslope")


# --- white levels ----------------------------------------------------------------------
def white_sigma(nep, period):
    """σ = NEP/√(2 τ_s): white noise per sample [W] from a NEP [W/√Hz] and the sampling
    period τ_s [s] (spec 5.1)."""
    nep = np.asarray(nep, float)
    if not np.all(np.isfinite(nep) & (nep >= 0)):
        raise ValueError("nep: must be finite and >= 0 (W/√Hz)")
    return nep / np.sqrt(2 * _positive(period, "period"))


def duration_factor(nsamp, period, effective_duration=None) -> float:
    """√(nsamp τ_s/(T_eff · 31557600 s)), the noise rescaling that makes nsamp samples
    stand for ``effective_duration`` = T_eff years (spec 5.1); 1 when None."""
    nsamp = check_int(nsamp, "nsamp")
    period = _positive(period, "period")
    if effective_duration is None:
        return 1.0
    years = _positive(effective_duration, "effective_duration")
    return float(np.sqrt(nsamp * period / (years * C.JULIAN_YEAR)))


def _sigmas(instrument, nsamp, period, effective_duration, photon, detector_nep):
    """(σ_det, σ_pho) per sample [W], both (ndet,), with the duration rescaling."""
    scale = duration_factor(nsamp, period, effective_duration)
    det = np.full(instrument.ndet, _non_negative(detector_nep, "detector_nep"))
    pho = photon_nep(instrument) if photon else np.zeros(instrument.ndet)
    return white_sigma(det, period) * scale, white_sigma(pho, period) * scale


def noise_sigma(instrument, nsamp, period, effective_duration=None, photon=True,
                detector_nep=DETECTOR_NEP) -> np.ndarray:
    """(ndet,) white noise per sample σ_d = √(σ_det² + σ_pho,d²) [W] (spec 5.1-5.2), with
    the effective-duration rescaling; the white level of :func:`noise_tod` and the σ of
    N⁻¹."""
    s_det, s_pho = _sigmas(instrument, nsamp, period, effective_duration, photon, detector_nep)
    return np.hypot(s_det, s_pho)


# --- spectral model --------------------------------------------------------------------
def noise_psd(freq, sigma, period, fknee=0.0, fslope=1.0) -> np.ndarray:
    """Two-sided PSD σ² τ_s (1 + (fknee/|f|)^fslope) [W²/Hz] at ``freq`` [Hz] (f ≠ 0 when
    fknee > 0): (nfreq,) for a scalar ``sigma`` [W per sample], (ndet, nfreq) for (ndet,)."""
    fknee, fslope = check_one_over_f(fknee, fslope)
    period = _positive(period, "period")
    f = np.abs(np.asarray(freq, float))
    sigma = np.asarray(sigma, float)
    with np.errstate(divide="ignore"):
        shape = 1 + (fknee / f) ** fslope if fknee > 0 else np.ones_like(f)
    return (sigma[..., None] ** 2 * period) * shape


def psd_shape(nfft, period, fknee, fslope) -> np.ndarray:
    """(nfft//2 + 1,) S(f_k) = 1 + (fknee/f_k)^fslope on the non-negative frequencies
    f_k = k/(nfft τ_s) of an FFT grid, with S(0) = S(f_1) (the reference's p[0] = p[1])."""
    fknee, fslope = check_one_over_f(fknee, fslope)
    f = np.fft.rfftfreq(nfft, _positive(period, "period"))
    f[0] = f[1] if nfft > 1 else 1.0
    return 1 + (fknee / f) ** fslope


# --- realizations ----------------------------------------------------------------------
def noise_rng(seed, band, index, purpose) -> np.random.Generator:
    """The random stream of one (seed, band [GHz], packed detector index, purpose)."""
    key = [check_int(seed, "seed", 0), int(band), int(index), int(purpose)]
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence(key)))


def noise_tod(instrument, nsamp, period, seed, effective_duration=None, photon=True,
              detector_nep=DETECTOR_NEP, fknee=0.0, fslope=1.0,
              dtype=np.float64) -> np.ndarray:
    """A noise realization (ndet, nsamp) [W] of the detectors of ``instrument``.

    n_d = σ_det z_det,d + σ_pho,d z_pho,d (white, fknee = 0), with z_det, z_pho standard
    normal draws of the detector's two independent streams (:func:`noise_rng`), σ from
    :func:`white_sigma` and the :func:`duration_factor` rescaling.

    With fknee > 0 both are shaped by S(f) in Fourier space: each stream gives nfft
    normal draws, nfft the smallest power of 2 >= 2 nsamp; the sum's real FFT is
    multiplied by √S(f_k) (:func:`psd_shape`), transformed back, and its first nsamp
    samples kept. The realization is thus not periodic over nsamp; its autocovariance is
    r(j) = σ_d²/nfft Σ_k S(f_k) cos(2π jk/nfft) (the inverse DFT of σ_d² S), and the
    white part alone (S = 1) is exactly the white noise above, of variance σ_d².

    Parameters
    ----------
    instrument : QubicInstrument (band, detector subset).
    nsamp : number of samples (>= 1). period : sampling period τ_s [s].
    seed : non-negative integer. effective_duration : T_eff [years] or None.
    photon : add the photon noise. detector_nep : [W/√Hz], >= 0.
    fknee : 1/f knee frequency [Hz], >= 0 (0: white). fslope : 1/f slope, > 0.
    dtype : float32 or float64 of the returned array (draws are made in float64).
    """
    nsamp = check_int(nsamp, "nsamp")
    seed = check_int(seed, "seed", 0)
    fknee, fslope = check_one_over_f(fknee, fslope)
    dtype = real_dtype(dtype)
    s_det, s_pho = _sigmas(instrument, nsamp, period, effective_duration, photon, detector_nep)
    index = instrument.detectors.index
    ndet = instrument.ndet
    nfft = 1 << int(np.ceil(np.log2(2 * nsamp))) if fknee > 0 else nsamp
    shape = np.sqrt(psd_shape(nfft, period, fknee, fslope)) if fknee > 0 else None
    out = np.empty((ndet, nsamp), dtype)
    step = max(1, _BLOCK // nfft)
    for d0 in range(0, ndet, step):
        rows = range(d0, min(ndet, d0 + step))
        z = np.empty((len(rows), nfft))
        for i, d in enumerate(rows):
            z[i] = s_det[d] * noise_rng(seed, instrument.band, index[d],
                                        PURPOSE_DETECTOR).standard_normal(nfft)
            if photon:
                z[i] += s_pho[d] * noise_rng(seed, instrument.band, index[d],
                                             PURPOSE_PHOTON).standard_normal(nfft)
        if shape is not None:
            z = np.fft.irfft(np.fft.rfft(z, axis=1) * shape, n=nfft, axis=1)
        out[d0:d0 + len(rows)] = z[:, :nsamp]
    return out
