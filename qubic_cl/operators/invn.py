"""The inverse noise covariance N⁻¹ on the OpenCL device (spec 5.2).

White noise (fknee = 0): N⁻¹ = diag(1/σ_d²) per detector. Stationary 1/f noise: as in
the reference, N⁻¹ of detector d is approximated by a symmetric band-Toeplitz matrix whose
first row c_d[0..ncorr] is that of the inverse of the circulant covariance built from the
PSD model of :mod:`qubic_cl.noise` on an FFT grid,

    c_d[j] = (1/nfft) Σ_k cos(2π jk/nfft) / (σ_d² S(f_k)),   j = 0..ncorr,

nfft the smallest power of 2 >= nsamp, S(f) = 1 + (fknee/|f|)^fslope with S(0) = S(f_1).
This is an approximation of the true inverse of the (Toeplitz) covariance of an nsamp
segment: the band is cut after ncorr lags (default 10; correlations of 1/S beyond ncorr
samples are dropped, which matters when fknee approaches 1/(ncorr τ_s)) and the matrix
is truncated at the two ends of the TOD rather than corrected there. Both approximations
are the reference's (``SymmetricBandToeplitzOperator``).

The coefficients are computed on the host in float64; the operator is applied by the
``invn_band_toeplitz`` kernel (kernels/invn.cl) on device TOD (ndet, nsamp_pad), the
padding samples nsamp <= t < nsamp_pad being ignored on input and set to zero on output.
"""
from __future__ import annotations

import numpy as np

from ..device import MAX_SAMPLES_PER_ITEM, get_device, real_dtype
from ..instrument.nep import DETECTOR_NEP
from ..noise import check_int, check_one_over_f, noise_sigma, psd_shape
from .core import Operator

__all__ = ["InvN", "invntt_coefficients", "PAD"]

#: default padding quantum of device TOD: a multiple of the acquisition's at every vector
#: width and precision
PAD = MAX_SAMPLES_PER_ITEM


def invntt_coefficients(sigma, nsamp, period, fknee=0.0, fslope=1.0, ncorr=10) -> np.ndarray:
    """First rows of the band-Toeplitz N⁻¹, (ndet, m + 1) float64 [W⁻²] (module docstring).

    ``sigma`` (ndet,) white σ per sample [W] (with any duration rescaling). m = 0 (the
    diagonal 1/σ²) when fknee = 0, else m = min(ncorr, nsamp − 1)."""
    sigma = np.atleast_1d(np.asarray(sigma, float))
    if sigma.ndim != 1 or sigma.size == 0 or not np.all(np.isfinite(sigma) & (sigma > 0)):
        raise ValueError("sigma: must be a non-empty 1-d array of finite values > 0 (W)")
    nsamp = check_int(nsamp, "nsamp")
    ncorr = check_int(ncorr, "ncorr", 0)
    fknee, fslope = check_one_over_f(fknee, fslope)
    w = 1 / sigma[:, None] ** 2
    if fknee == 0:
        return w
    nfft = max(2, 1 << int(np.ceil(np.log2(nsamp))))
    row = np.fft.irfft(1 / psd_shape(nfft, period, fknee, fslope), n=nfft)
    return w * row[:min(ncorr, nsamp - 1) + 1]


class InvN(Operator):
    """N⁻¹ of the TOD of ndet detectors: (ndet, nsamp) → (ndet, nsamp), self-adjoint.

    Parameters
    ----------
    sigma : (ndet,) white noise per sample [W] (e.g. :func:`qubic_cl.noise.noise_sigma`).
    nsamp : number of samples. period : sampling period τ_s [s].
    fknee [Hz], fslope, ncorr : 1/f model and band half-width (see the module docstring).
    nsamp_pad : length of the device TOD rows, >= nsamp and a multiple of the kernel
        vector width (``device.vector_width(dtype)``); default nsamp rounded up to a
        multiple of 128 (:data:`PAD`, a multiple of every width's).
    dtype : float32 (default) or float64, of the kernel and the arrays.
    """

    def __init__(self, sigma, nsamp, period, fknee=0.0, fslope=1.0, ncorr=10,
                 nsamp_pad=None, dtype=np.float32, device=None):
        self.dtype = real_dtype(dtype)
        self.coefficients = invntt_coefficients(sigma, nsamp, period, fknee, fslope, ncorr)
        self.ndet = self.coefficients.shape[0]
        self.ncorr = self.coefficients.shape[1] - 1
        self.nsamp = int(nsamp)
        self.period, self.fknee, self.fslope = float(period), float(fknee), float(fslope)
        self.device = device if device is not None else get_device()
        #: samples per kernel vector (the device's width for this precision)
        self.vector_width = self.device.vector_width(self.dtype)
        if nsamp_pad is None:
            nsamp_pad = -(-self.nsamp // PAD) * PAD
        nsamp_pad = check_int(nsamp_pad, "nsamp_pad")
        if nsamp_pad < self.nsamp or nsamp_pad % self.vector_width:
            raise ValueError(f"nsamp_pad: must be >= nsamp = {self.nsamp} and a multiple of "
                             f"{self.vector_width} for {self.dtype} (got {nsamp_pad})")
        self.nsamp_pad = nsamp_pad
        self.shapein = self.shapeout = (self.ndet, self.nsamp)
        # coefficients sent as 2^e_d × (order-1 mantissas): 1/σ² [W⁻²] overflows float32
        expo = np.frexp(self.coefficients[:, 0])[1]
        self._coef = self.device.to_device(np.ldexp(self.coefficients, -expo[:, None]),
                                           self.dtype)
        self._expo = self.device.to_device(expo, np.int32)

    @classmethod
    def from_instrument(cls, instrument, nsamp, period, effective_duration=None, photon=True,
                        detector_nep=DETECTOR_NEP, fknee=0.0, fslope=1.0, ncorr=10,
                        **kw) -> InvN:
        """N⁻¹ of the noise model of :func:`qubic_cl.noise.noise_tod` for ``instrument``:
        σ from :func:`qubic_cl.noise.noise_sigma` (same arguments)."""
        sigma = noise_sigma(instrument, nsamp, period, effective_duration, photon, detector_nep)
        return cls(sigma, nsamp, period, fknee, fslope, ncorr, **kw)

    @property
    def T(self) -> InvN:
        return self

    # --- device-level application ---------------------------------------------------
    def apply_device(self, tod_dev, out=None):
        """tod_dev: device TOD (ndet, nsamp_pad) → N⁻¹ tod in ``out`` (a new device array by
        default; must not be ``tod_dev``), zero in the padding."""
        shape = (self.ndet, self.nsamp_pad)
        for name, a in (("tod_dev", tod_dev), ("out", out)):
            if a is not None and (a.shape != shape or a.dtype != self.dtype):
                raise ValueError(f"{name}: expected a {self.dtype} device array of shape "
                                 f"{shape}, got {a.dtype} {a.shape}")
        dev = self.device
        if out is None:
            out = dev.empty(shape, self.dtype)
        elif out.data == tod_dev.data:
            raise ValueError("out: must not be the input array (N⁻¹ is not applied in place)")
        k = dev.kernel(self.dtype, "invn_band_toeplitz")
        nitems = self.ndet * self.nsamp_pad // self.vector_width
        with dev.timed("kernels"):
            k(dev.queue, (nitems,), None, tod_dev.data, out.data, self._coef.data,
              self._expo.data, np.int32(self.ncorr), np.int32(self.nsamp),
              np.int32(self.nsamp_pad))
        return out

    def apply_device_batch(self, tod_dev, k, out=None):
        """N⁻¹ on k TOD sets at once: device TOD (k, ndet, nsamp_pad) → N⁻¹ of each of the
        k (ndet, nsamp_pad) slices in ``out`` (a new device array by default; must not be
        ``tod_dev``), zero in the padding. Each row is computed exactly as by
        ``apply_device`` (a detector's coefficients serve its k rows)."""
        if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
            raise ValueError(f"k: must be a positive integer (got {k!r})")
        k = int(k)
        shape = (k, self.ndet, self.nsamp_pad)
        for name, a in (("tod_dev", tod_dev), ("out", out)):
            if a is not None and (tuple(a.shape) != shape or a.dtype != self.dtype):
                raise ValueError(f"{name}: expected a {self.dtype} device array of shape "
                                 f"{shape}, got {a.dtype} {tuple(a.shape)}")
        dev = self.device
        if out is None:
            out = dev.empty(shape, self.dtype)
        elif out.data == tod_dev.data:
            raise ValueError("out: must not be the input array (N⁻¹ is not applied in place)")
        kern = dev.kernel(self.dtype, "invn_band_toeplitz_batch")
        nitems = k * self.ndet * self.nsamp_pad // self.vector_width
        with dev.timed("kernels"):
            kern(dev.queue, (nitems,), None, tod_dev.data, out.data, self._coef.data,
                 self._expo.data, np.int32(self.ncorr), np.int32(self.nsamp),
                 np.int32(self.nsamp_pad), np.int32(self.ndet))
        return out

    # --- host-level application -----------------------------------------------------
    def tod_to_device(self, y):
        """(ndet, nsamp) host TOD → padded device TOD (ndet, nsamp_pad)."""
        pad = np.zeros((self.ndet, self.nsamp_pad), self.dtype)
        pad[:, :self.nsamp] = y
        return self.device.to_device(pad)

    def _apply(self, x):
        return self.apply_device(self.tod_to_device(x)).get()[:, :self.nsamp]

    _apply_transpose = _apply
