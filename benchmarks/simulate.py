"""Time and peak memory of a full dual-band simulation, split by stage.

992 detectors per band × 10 000 samples (random pointing), nside 256, nsub 8 per band
(trapezoid), CMB + dust sky, detector + photon white noise, float32, on the current
OpenCL device. Prints one table: seconds per stage and the process's peak RSS.

    .venv/bin/python benchmarks/simulate.py [--nsamp 10000] [--precision float32]
"""
from __future__ import annotations

import argparse
import time

from _util import peak_rss

from qubic_cl.config import SimulationConfig
from qubic_cl.device import get_device
from qubic_cl.simulation import estimate, run_simulation


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nsamp", type=int, default=10000)
    ap.add_argument("--precision", default="float32")
    args = ap.parse_args()
    cfg = SimulationConfig(nside=256, precision=args.precision)
    cfg.pointing.npointings = args.nsamp
    cfg.bands.nsub = 8
    est = estimate(cfg)
    print(f"device: {get_device().name}")
    print(f"config: 2 bands x 992 detectors x {args.nsamp} samples, nside 256, nsub 8/band, "
          f"{args.precision}; {est['evaluations']:.3g} peak evaluations "
          f"(estimate {est['seconds']:.0f} s, {est['memory_total'] / 2**30:.2f} GiB)")
    t = time.perf_counter()
    sim = run_simulation(cfg, progress=False, log=lambda *a: None)
    total = time.perf_counter() - t
    print(f"\n{'stage':<12} {'seconds':>8}")
    print("-" * 21)
    for k, v in sim.timings.items():
        print(f"{k:<12} {v:>8.2f}")
    print(f"{'total':<12} {total:>8.2f}")
    evals = sum(r.nevaluations for r in sim.bands.values())
    th = sum(v for k, v in sim.timings.items() if k.startswith("H "))
    print(f"\nH (incl. coverage): {evals / th / 1e6:.0f} M peak-evaluations/s")
    tod = sum(r.tod.nbytes for r in sim.bands.values())
    print(f"peak RSS {peak_rss() / 2**30:.2f} GiB (TOD {tod / 2**30:.2f} GiB)")


if __name__ == "__main__":
    main()
