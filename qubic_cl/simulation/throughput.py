"""How fast H and Hᵀ run now, on this device, for a configuration: the measured rates
that turn ``estimate``'s peak-evaluation count into a time (``--dry-run``).

The nominal rate of :func:`~qubic_cl.simulation.run.estimate` (1.4e8 evaluations/s per
compute unit in float32) is a fixed number; the same kernels ran at 7.3e8/s (H, 2 cores)
on one machine of this project and 1.2e8/s on another, and a GPU differs by orders of
magnitude. This module times the real kernels for a few seconds instead."""
from __future__ import annotations

import time

import numpy as np

from ..device import get_device
from ..instrument.bands import SubBands
from ..instrument.instrument import QubicInstrument
from ..operators.acquisition import Acquisition
from ..pointing import Pointing
from ..scanning import pointing_from_config

__all__ = ["best_time", "measure_rate", "operator_rates"]


def measure_rate(cfg, evaluations: float = 1.5e7, repeat: int = 3) -> dict:
    """Peak evaluations per second of H and Hᵀ, measured now on the current device.

    The operator is that of ``cfg``'s first band at its central sub-frequency (the
    configuration's instrument, nside, precision) over the first samples of its pointing
    (its scanning strategy, so that the repeat pointing's repeat kernels are measured
    when it uses them): as many samples, a multiple of 3, as make about ``evaluations``
    peak evaluations (at least 99). Each is applied once to build and warm up, then
    ``repeat`` times; the best time counts. Returns {"H", "HT"} [evaluations/s],
    "evaluations" (per application), "nsamp", "seconds" (wall time of the measure,
    builds included), "device" and "kernels" (the kernel path and vector width of the
    configuration's precision, and why: ``Device.describe_width``).
    """
    t0 = time.perf_counter()
    cfg.validate()
    band = cfg.bands.bands[0]
    inst = QubicInstrument.from_config(cfg, band)
    sb = SubBands.from_config(cfg, band)
    j = len(sb.nu) // 2
    p = pointing_from_config(cfg)
    per_sample = int(inst.peaks(sb.nu[j], cfg.nside).counts.sum())
    n = min(max(99, 3 * int(evaluations / max(per_sample, 1) / 3)), p.nsamp)
    if n < p.nsamp:
        p = Pointing.from_rotations(p.galactic_to_instrument()[:n], p.angle_hwp[:n],
                                    period=p.period)
    H = Acquisition(inst, p, cfg.nside, [sb.nu[j]], [sb.dnu[j]], dtype=cfg.precision)
    rate_h, rate_ht = operator_rates(H, repeat)
    return {"H": rate_h, "HT": rate_ht, "evaluations": int(H.nevaluations), "nsamp": n,
            "seconds": time.perf_counter() - t0, "device": get_device().name,
            "kernels": _kernels(cfg.precision)}


def _kernels(dtype) -> str:
    """E.g. "vector path, vector width 16 (device preferred 16)"."""
    dev = get_device()
    path = "GPU path" if dev.gpu_path else "vector path"
    return f"{path}, {dev.describe_width(dtype)}"


def best_time(f, repeat: int = 3, warmup: bool = True) -> float:
    """Best wall time [s] of ``repeat`` calls of ``f``, each waited for on the device's
    queue; with ``warmup`` one untimed call first (kernel builds, first launch)."""
    q = get_device().queue
    if warmup:
        f()
    times = []
    for _ in range(repeat):
        q.finish()
        t = time.perf_counter()
        f()
        q.finish()
        times.append(time.perf_counter() - t)
    return min(times)


def operator_rates(H, repeat: int = 3) -> tuple[float, float]:
    """(H, Hᵀ) peak evaluations per second of the acquisition ``H`` applied on the device
    to random maps / TOD (:func:`best_time`, one warm-up each)."""
    rng = np.random.default_rng(0)
    m = H.maps_to_device(rng.normal(size=H.shapein))
    y = H.tod_to_device(rng.normal(size=H.shapeout))
    tod = H.forward_device(m)
    tf = best_time(lambda: H.forward_device(m, tod), repeat)
    tt = best_time(lambda: H.transpose_device(y), repeat)
    return H.nevaluations / tf, H.nevaluations / tt
