"""Bolometer time response R_τ (spec 1.4, 3.1): the last operator of H.

Per detector, along the samples of its TOD (period τ_s):

    y₀ = x₀,   yᵢ = w yᵢ₋₁ + (1 − w) xᵢ,   w = exp(−τ_s / τ),   τ = 0.01 s,

a causal exponential response (pyoperators' ``ConvolutionTruncatedExponentialOperator``).
Its rows sum to 1, so a constant signal passes unchanged. Here the transpose is exact
(the reference's is only approximately the adjoint for large w). At the 1 s sampling of
every reference configuration w = e⁻¹⁰⁰ and R_τ is the identity: it is skipped whenever
w < ``W_MIN`` (``rtau_weight`` returns 0), so those results do not change at all.

The OpenCL kernels are ``kernels/bolometer.cl`` (applied inside
``operators.acquisition.Acquisition``); ``rtau`` and ``rtau_transpose`` here are their
NumPy twins (float64, scipy.signal.lfilter).
"""
from __future__ import annotations

import math

import numpy as np

__all__ = ["TAU", "W_MIN", "rtau_weight", "rtau", "rtau_transpose"]

#: bolometer time constant τ [s] (spec 1.4)
TAU = 0.01
#: below this w = exp(−period/τ) R_τ is the identity to 1e-20 relative and is skipped
W_MIN = 1e-20


def rtau_weight(period: float, tau: float = TAU) -> float:
    """w = exp(−period/τ) of R_τ for a sampling ``period`` [s], or 0.0 when R_τ is the
    identity to ``W_MIN`` (or ``tau`` = 0: no time constant)."""
    if not period > 0:
        raise ValueError(f"period: must be > 0 s (got {period})")
    if tau < 0:
        raise ValueError(f"tau: must be >= 0 s (got {tau})")
    if tau == 0:
        return 0.0
    w = math.exp(-period / tau)
    return w if w >= W_MIN else 0.0


def rtau(x, w: float) -> np.ndarray:
    """R_τ along the last axis of ``x`` (…, nsamp) [W], float64."""
    from scipy.signal import lfilter
    x = np.asarray(x, np.float64)
    if w == 0 or x.shape[-1] == 0:
        return x.copy()
    return lfilter([1 - w], [1, -w], x, axis=-1, zi=w * x[..., :1])[0]


def rtau_transpose(y, w: float) -> np.ndarray:
    """R_τᵀ along the last axis of ``y`` (…, nsamp), float64: zₖ = yₖ + w zₖ₊₁, then
    (1 − w) zₖ for k ≥ 1 and z₀ for k = 0."""
    from scipy.signal import lfilter
    y = np.asarray(y, np.float64)
    if w == 0 or y.shape[-1] == 0:
        return y.copy()
    z = lfilter([1], [1, -w], y[..., ::-1], axis=-1)[..., ::-1]
    out = (1 - w) * z
    out[..., 0] = z[..., 0]
    return out
