"""A β_d map in component map-making: the per-pixel mixing on the host against the
constant mixing in the kernel.

One application of the PCG operator A x = Σ Hᵀ N⁻¹ H x on the unknowns (the whole
iteration's operator work, host parts included), for one band (150 GHz, 992 detectors ×
nsamp samples, nside 256, nsub 8 sub-frequencies, kmax 8, fraction 0.99, white noise,
random pointing), two sets of maps:
  FMM          2 reconstructed sub-bands (map_index);
  constant W   CMB + dust at one β_d: W rides in the kernel (``mixing=W``);
  β_d map      CMB + dust at a β_d map (``--nside-beta``): E on the host to the 8
               sub-frequency maps, then the FMM acquisition with a map per sub-frequency
               (``ComponentMapMaker.solve_map``'s operator).
Best over ``--repeat`` rounds, each round timing every operator once; ratios against FMM
in the same run. Prints the CPU. No timed assertions.

    .venv/bin/python benchmarks/beta_map.py                 # float32, ~2 min on 2 cores
"""
from __future__ import annotations

import argparse
import time

import numpy as np
from _util import machine

from qubic_cl import Pointing, QubicInstrument, polychromatic_acquisition, sub_bands
from qubic_cl.cmm import ComponentMapMaker, mixing_matrix
from qubic_cl.mapmaking.problem import FocalPlaneTerm, SpectralImagingProblem
from qubic_cl.operators.acquisition import Acquisition
from qubic_cl.operators.invn import InvN

NSIDE = 256


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--nsamp", type=int, default=1000)
    p.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    p.add_argument("--nside-beta", type=int, default=8)
    p.add_argument("--repeat", type=int, default=3)
    a = p.parse_args()
    dtype = np.dtype(a.dtype)
    print(machine())
    inst = QubicInstrument(150, kmax=8, fraction=0.99)
    pointing = Pointing.random(a.nsamp, seed=1)
    sb = sub_bands(150, 8, 2)
    sigma = np.full(inst.ndet, 1e-17)
    t0 = time.perf_counter()
    acq = Acquisition(inst, pointing, NSIDE, sb.nu, sb.dnu, mixing=mixing_matrix(sb.nu, 1.54),
                      dtype=dtype)
    mm = ComponentMapMaker(acq, np.zeros(acq.shapeout), sigma, tol=1e-6)
    print(f"setup (geometry, sub-frequency blocks) {time.perf_counter() - t0:.1f} s; "
          f"{mm.pixels.n} unknown pixels, nside_beta {a.nside_beta}")
    fmm = polychromatic_acquisition(inst, pointing, NSIDE, sb, dtype=dtype)
    invn = InvN(sigma, fmm.nsamp, pointing.period, nsamp_pad=fmm.nsamp_pad, dtype=dtype,
                device=fmm.device)
    fmm_problem = SpectralImagingProblem(
        [FocalPlaneTerm(fmm, invn, np.zeros(fmm.shapeout), slice(0, 2))], mm.pixels, 2)
    beta = np.random.default_rng(0).uniform(1.4, 1.7, 12 * a.nside_beta ** 2)
    mm.solve_map(beta)                     # builds the β-map system and sets its mixing
    map_problem = mm._map_system(a.nside_beta)[2]
    x = np.random.default_rng(1).normal(size=mm.problem.shape)
    rows = {"FMM (nmap 2)": lambda: fmm_problem.A(x),
            "constant W in the kernel (ncomp 2)": lambda: mm.problem.A(x),
            f"beta_d map, E on the host (nside_beta {a.nside_beta})": lambda: map_problem.A(x)}
    best = dict.fromkeys(rows, np.inf)
    for _ in range(a.repeat):
        for k, f in rows.items():
            t = time.perf_counter()
            f()
            best[k] = min(best[k], time.perf_counter() - t)
    base = best["FMM (nmap 2)"]
    print(f"\n{a.dtype}, nsamp {a.nsamp}, 992 detectors, nsub 8, best of {a.repeat}")
    print(f"{'operator':52s} {'A x [s]':>8s} {'/ FMM':>7s}")
    for k, v in best.items():
        print(f"{k:52s} {v:8.3f} {v / base:7.2f}")


if __name__ == "__main__":
    main()
