"""The batched operator: seconds per right-hand side of H, Hᵀ and Hᵀ N⁻¹ H for k RHS.

One band (``--band``, 150 GHz), 992 detectors × nsamp samples (default 1 000), nside 256,
nsub 8 sub-frequencies with one map per sub-frequency (nmap 8; ``--maps band``: one map
for the band, nmap 1, as the nrec 1 Monte-Carlo), kmax 8, fraction 0.99,
deterministic Hᵀ, 1/f N⁻¹ (fknee 0.1 Hz, ncorr 10), random pointings (as
benchmarks/operator.py) or a sweeping scan (--pointing sweep). For float32 and float64
and k ∈ {1, 2, 4, 8, 16}, all in this run on the current OpenCL device: the best over
``--repeat`` rounds (each round times every k once, after one warm-up per precision, so
that other load on the machine biases all k alike) of the device-level calls
``forward_device_batch``, ``transpose_device_batch`` and forward → ``apply_device_batch``
→ transpose, divided by k; the speed-up per RHS against k = 1 of the same run; the
single-RHS methods (``single`` row) for reference; and the device buffers alive at the
peak of the chain (maps, two TOD, Hᵀ partial maps and result, geometry), from their
sizes. No timed assertions.

    .venv/bin/python benchmarks/batch.py                   # ~15 min on 2 cores
    .venv/bin/python benchmarks/batch.py --dtype float32 --k 1,4,16 --pointing sweep
    .venv/bin/python benchmarks/batch.py --band 220 --maps band --dtype float32 --k 1,4,8,16
"""
from __future__ import annotations

import argparse

import numpy as np

from qubic_cl import Pointing, QubicInstrument, get_device, polychromatic_acquisition, sub_bands
from qubic_cl.operators.invn import InvN
from qubic_cl.scanning import sweeping_pointing
from qubic_cl.simulation.throughput import best_time

NSIDE = 256


def pointing(kind, nsamp):
    if kind == "random":
        return Pointing.random(nsamp, seed=1)
    p = sweeping_pointing(duration=(nsamp - 0.5) / 3600, period=1.0)
    assert p.nsamp == nsamp
    return p


def setup(args, dtype):
    inst = QubicInstrument(args.band, kmax=8, fraction=0.99)
    p = pointing(args.pointing, args.nsamp)
    H = polychromatic_acquisition(inst, p, args.nside, sub_bands(args.band, args.nsub),
                                  per_subfrequency_maps=args.maps == "subfrequency",
                                  dtype=dtype)
    N = InvN.from_instrument(inst, p.nsamp, p.period, fknee=0.1, ncorr=10,
                             nsamp_pad=H.nsamp_pad, dtype=dtype, device=H.device)
    return H, N


def device_bytes(*arrays) -> int:
    return int(sum(a.nbytes for a in arrays if a is not None))


def time_single(H, N, repeat):
    rng = np.random.default_rng(0)
    m = H.maps_to_device(rng.standard_normal(H.shapein, np.float32))
    y = H.tod_to_device(rng.standard_normal(H.shapeout, np.float32))
    tod = H.forward_device(m)
    ntod = N.apply_device(tod)

    def chain():
        N.apply_device(H.forward_device(m, tod), ntod)
        H.transpose_device(ntod)

    return (best_time(lambda: H.forward_device(m, tod), repeat, warmup=False),
            best_time(lambda: H.transpose_device(y), repeat, warmup=False),
            best_time(chain, repeat, warmup=False))


def time_batch(H, N, k, repeat):
    rng = np.random.default_rng(k)
    m = H.maps_to_device_batch(rng.standard_normal((k,) + H.shapein, np.float32))
    y = H.tod_to_device_batch(rng.standard_normal((k,) + H.shapeout, np.float32))
    tod = H.forward_device_batch(m, k)
    ntod = N.apply_device_batch(tod, k)
    out = []

    def chain():
        N.apply_device_batch(H.forward_device_batch(m, k, tod), k, ntod)
        out[:] = [H.transpose_device_batch(ntod, k)]

    tf = best_time(lambda: H.forward_device_batch(m, k, tod), repeat, warmup=False)
    tt = best_time(lambda: H.transpose_device_batch(y, k), repeat, warmup=False)
    tc = best_time(chain, repeat, warmup=False)
    geometry = device_bytes(*H._buf.values(), N._coef, N._expo)
    # k = 1 runs the single-RHS Hᵀ, whose partial maps are _partials
    partials = H._partials_batch if k > 1 else H._partials
    peak = device_bytes(m, tod, ntod, partials, out[0]) + geometry
    parts = partials.nbytes
    H._partials_batch = None
    return np.array([tf / k, tt / k, tc / k]), peak, parts


def measure(H, N, ks, rounds):
    """Best time per RHS of each k over ``rounds`` rounds, each round timing every k once
    in turn (other load on the machine then biases all k alike)."""
    time_single(H, N, 1)                                     # warm-up: builds, first launch
    time_batch(H, N, 2, 1)
    single = np.full(3, np.inf)
    batch = {k: np.full(3, np.inf) for k in ks}
    memory = {}
    for _ in range(rounds):
        single = np.minimum(single, time_single(H, N, 1))
        for k in ks:
            t, peak, parts = time_batch(H, N, k, 1)
            batch[k] = np.minimum(batch[k], t)
            memory[k] = (peak, parts)
    return single, batch, memory


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--nsamp", type=int, default=1000)
    ap.add_argument("--nside", type=int, default=NSIDE)
    ap.add_argument("--nsub", type=int, default=8)
    ap.add_argument("--band", type=int, choices=(150, 220), default=150)
    ap.add_argument("--maps", choices=("subfrequency", "band"), default="subfrequency",
                    help="one input map per sub-frequency (nmap = nsub) or per band (1)")
    ap.add_argument("--k", default="1,2,4,8,16", help="comma-separated batch sizes")
    ap.add_argument("--dtype", default="float32,float64")
    ap.add_argument("--pointing", choices=("random", "sweep"), default="random")
    ap.add_argument("--repeat", type=int, default=2, help="rounds over all k")
    args = ap.parse_args()
    ks = sorted({int(v) for v in args.k.split(",")} | {1})
    dev = get_device()
    print(f"device: {dev.name} ({dev.compute_units} compute units)")
    head = (f"{'dtype':>7} {'k':>6} {'H s/RHS':>8} {'x':>5} {'HT s/RHS':>8} {'x':>5} "
            f"{'HTNH s/RHS':>10} {'x':>5} {'device MiB':>10} {'partials':>8}")
    for name in args.dtype.split(","):
        dtype = np.dtype(name)
        H, N = setup(args, dtype)
        if name == args.dtype.split(",")[0]:
            print(f"{args.band} GHz, {H.ndet} det x {H.nsamp} samples ({args.pointing} "
                  f"pointing), nside {H.nside}, nsub {H.nu.size}, nmap {H.nmap}, "
                  f"npix_acc {H.npix_acc}, {H.nevaluations:.3g} evaluations per RHS, "
                  f"{H.npartials()} partial maps; x = speed-up per RHS against k = 1 (batch) "
                  "of this run\n")
            print(head)
            print("-" * len(head))
        single, batch, memory = measure(H, N, ks, args.repeat)
        print(f"{name:>7} {'single':>6} {single[0]:>8.3f} {'':>5} {single[1]:>8.3f} {'':>5} "
              f"{single[2]:>10.3f}")
        base = batch[1]
        for k in ks:
            (f, t, c), (peak, parts) = batch[k], memory[k]
            print(f"{name:>7} {k:>6} {f:>8.3f} {base[0] / f:>5.2f} {t:>8.3f} "
                  f"{base[1] / t:>5.2f} {c:>10.3f} {base[2] / c:>5.2f} {peak / 2**20:>10.0f} "
                  f"{parts / 2**20:>8.0f}", flush=True)
        del H, N
    print("\ndevice MiB: buffers alive at the peak of Hᵀ N⁻¹ H (maps (nmap, npix, k, 4), "
          "TOD and N⁻¹ TOD (k, ndet, nsamp_pad), Hᵀ partials and result, geometry);\n"
          "partials: the Hᵀ partial maps alone, npartials x nmap x npix_acc x k x 3 "
          "(column-major; 4 for k = 1) accumulators (float64).")


if __name__ == "__main__":
    main()
