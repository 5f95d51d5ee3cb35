"""Throughput and memory of the matrix-free H / Hᵀ against a stored CSR matrix.

Prints one table, all rows measured in this run on the current OpenCL device:
peak-evaluations per second (one evaluation = one detector × sample × sub-frequency ×
kept peak) for 992 detectors × {1 000, 10 000} samples, nside 256, kmax 8,
fraction {0.99, 1.0}, nsub {1, 4} (150 GHz band, trapezoid nodes), float32 and float64,
random pointing; then the same for each scanning strategy (random, repeat with 3 HWP
angles per direction — repeat kernels, and the generic ones for comparison —, sweeping
with 1 s samples) at fraction 0.99, nsub 1, with throughputs relative to random; the
stored-matrix baseline (scipy CSR built by the NumPy twin, interleaved IQU columns,
float32 values, one thread) with its build time and size; and the peak memory of
processes applying H and Hᵀ at 10 000 and 100 000 samples, minus the TOD itself.

    .venv/bin/python benchmarks/operator.py            # full tables (several minutes on 2 cores)
    .venv/bin/python benchmarks/operator.py --quick    # 1 000 samples only

With ``--widths`` the script prints instead one table of the kernels' vector widths, all
rows measured in this run: H and Hᵀ at each width (``QUBIC_CL_VECTOR_WIDTH``: the same
lanes in both precisions) for 992 detectors × {1 000, 10 000} samples, fraction 0.99,
nsub {1, 4}, float32 and float64, random pointing, the widths of each row timed in
turn, ``--rounds`` times (the best kept), against the CSR baseline (the best of the
start and the end of the run); with ``--avx2-target`` the same rows again in a child
process whose PoCL compiles for an AVX2 CPU on this machine
(``POCL_LLVM_CPU_NAME=haswell POCL_KERNELLIB_NAME=avx2``, its own kernel cache), the
proxy of the AVX2 machines; ``--json`` writes the rows with the CPU (``_util.machine``);
``--quick``: 1 000 samples only:

    .venv/bin/python benchmarks/operator.py --widths 4 8 16 --avx2-target --quick \
        --json benchmarks/results/operator_widths.json
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from _util import machine, peak_rss

from qubic_cl import Pointing, QubicInstrument, get_device, polychromatic_acquisition, sub_bands
from qubic_cl.device import Device
from qubic_cl.operators.acquisition import Acquisition
from qubic_cl.operators.reference import reference_matrix
from qubic_cl.scanning import repeat_pointing, sweeping_pointing
from qubic_cl.simulation.throughput import best_time, operator_rates

NSIDE = 256


def pointing(strategy, nsamp):
    """About nsamp samples of a scanning strategy: random directions; repeat (the paper's
    runs: nsamp // 3 directions, each seen at 3 HWP angles); sweeping (1 s samples)."""
    if strategy == "random":
        return Pointing.random(nsamp, seed=1)
    if strategy == "repeat":
        return repeat_pointing(nsamp, 3, seed=1)
    if strategy == "sweeping":
        return sweeping_pointing(duration=nsamp / 3600)
    raise ValueError(strategy)


#: the Hᵀ mode of the operators (--transpose)
TRANSPOSE = "deterministic"


def operator(nsamp, fraction, nsub, dtype, strategy="random", grouping=True, device=None):
    inst = QubicInstrument(150, kmax=8, fraction=fraction)
    p = pointing(strategy, nsamp)
    kw = dict(dtype=dtype, grouping=grouping, device=device, transpose=TRANSPOSE)
    if nsub == 1:
        return Acquisition(inst, p, NSIDE, [150e9], [37.5e9], **kw)
    return polychromatic_acquisition(inst, p, NSIDE, sub_bands(150, nsub), **kw)


def mode_note(H) -> str:
    """With --transpose auto: the mode the operator kept and the two timings."""
    if TRANSPOSE != "auto":
        return ""
    t = H.transpose_timings
    return (f"  kept {H.transpose_mode} (deterministic {t['deterministic'] * 1e3:.1f} ms, "
            f"atomic {t['atomic'] * 1e3:.1f} ms)")


def csr_baseline(nsamp, interleaved):
    H = operator(nsamp, 0.99, 1, np.float32)
    t = time.perf_counter()
    M = reference_matrix(H, interleaved=interleaved).astype(np.float32)
    M.indices = M.indices.astype(np.int32)
    build = time.perf_counter() - t
    size = M.data.nbytes + M.indices.nbytes + M.indptr.nbytes
    rng = np.random.default_rng(0)
    x = rng.normal(size=M.shape[1]).astype(np.float32)
    y = rng.normal(size=M.shape[0]).astype(np.float32)
    tf = best_time(lambda: M @ x, 3)
    tt = best_time(lambda: M.T @ y, 3)
    return H, H.nevaluations / tf, H.nevaluations / tt, build, size




def memory_child(nsamp):
    """Apply H and Hᵀ once at 992 × nsamp (float32) and report peak RSS minus the TOD."""
    H = operator(nsamp, 0.99, 1, np.float32)
    m = H.maps_to_device(np.ones(H.shapein))
    tod = H.forward_device(m)
    H.transpose_device(tod)
    get_device().queue.finish()
    rss = peak_rss()
    tod_bytes = H.ndet * H.nsamp_pad * 4
    print(json.dumps(dict(nsamp=nsamp, rss=rss, tod=tod_bytes)))


#: the PoCL settings of the AVX2 target (a Haswell: AVX2 + FMA) on an x86 machine
AVX2_TARGET = {"POCL_LLVM_CPU_NAME": "haswell", "POCL_KERNELLIB_NAME": "avx2"}


def width_rows(widths, nsamps, target, rounds):
    """H, Hᵀ rates [evaluations/s] at each vector width (both precisions), yielded as
    dicts, one configuration (nsamp, nsub, dtype) at a time. The widths of a
    configuration are timed in turn, ``rounds`` times, and each keeps its best rate:
    on a shared machine the load drifts over minutes, and timing the widths one after the
    other within a configuration keeps that drift out of their ratios."""
    base = get_device()
    devs = {w: Device(base.context, base.queue, widths={np.float32: w, np.float64: w},
                      gpu_path=False) for w in widths}
    for nsamp in nsamps:
        for nsub in (1, 4):
            for dtype in (np.float32, np.float64):
                ops = {w: operator(nsamp, 0.99, nsub, dtype, device=d) for w, d in devs.items()}
                best = dict.fromkeys(widths, (0.0, 0.0))
                for _ in range(rounds):
                    for w, H in ops.items():
                        f, t = operator_rates(H, 2 if nsamp > 1000 else 3)
                        best[w] = (max(best[w][0], f), max(best[w][1], t))
                for w in widths:
                    yield dict(target=target, width=w, precision=np.dtype(dtype).name,
                               nsamp=nsamp, nsub=nsub, fraction=0.99,
                               evaluations=int(ops[w].nevaluations), H=best[w][0],
                               HT=best[w][1])
                del ops


WIDTH_HEAD = (f"{'target':>16} {'width':>5} {'dtype':>7} {'nsamp':>6} {'nsub':>4} "
              f"{'H M/s':>7} {'HT M/s':>7} {'H/CSR':>6} {'HT/CSR':>6}")


def width_line(r, csr):
    return (f"{r['target']:>16} {r['width']:>5} {r['precision']:>7} {r['nsamp']:>6} "
            f"{r['nsub']:>4} {r['H'] / 1e6:>7.0f} {r['HT'] / 1e6:>7.0f} "
            f"{r['H'] / csr[0]:>6.2f} {r['HT'] / csr[1]:>6.2f}")


def csr_best(csr):
    """The faster CSR layout of each direction, or ``csr`` where that is faster."""
    for interleaved in (False, True):
        H0, f, t, _, _ = csr_baseline(1000, interleaved)
        csr = (max(csr[0], f), max(csr[1], t))
        del H0
    return csr


def widths_child(args):
    """The rows of ``width_rows`` as JSON lines on stdout (the AVX2-target process)."""
    for r in width_rows(args.widths, args.nsamps, args.target_name, args.rounds):
        print(json.dumps(r), flush=True)


def widths_main(args):
    dev = get_device()
    cpu = machine()
    print(f"machine: {cpu}")
    print(f"device: {dev.name} ({dev.compute_units} compute units); "
          f"{dev.describe_kernels()}")
    csr = csr_best((0.0, 0.0))
    print(f"CSR baseline (992 det x 1000 samples, fraction 0.99, nsub 1, float32, one "
          f"thread, the faster layout; measured again at the end, the best kept): "
          f"H {csr[0] / 1e6:.0f} M/s, H^T {csr[1] / 1e6:.0f} M/s\n")
    print(WIDTH_HEAD)
    print("-" * len(WIDTH_HEAD))
    native = f"native ({dev.target_bits()}-bit)" if dev.target_bits() else "native"
    rows = []
    for r in width_rows(args.widths, args.nsamps, native, args.rounds):
        rows.append(r)
        print(width_line(r, csr), flush=True)
    if args.avx2_target:
        env = dict(os.environ, **AVX2_TARGET,
                   POCL_CACHE_DIR=str(Path.home() / ".cache" / "pocl" / "qubic_cl-avx2"))
        cmd = [sys.executable, __file__, "--widths-child", "--target-name", "AVX2 (haswell)",
               "--widths", *map(str, args.widths), "--nsamps", *map(str, args.nsamps),
               "--rounds", str(args.rounds)]
        with subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, text=True) as p:
            for line in p.stdout:
                r = json.loads(line)
                rows.append(r)
                print(width_line(r, csr), flush=True)
        if p.returncode:
            raise SystemExit(f"the AVX2-target process failed ({p.returncode})")
    end = csr_best(csr)
    if end != csr:
        print(f"\nCSR baseline at the end: H {end[0] / 1e6:.0f} M/s, H^T {end[1] / 1e6:.0f} "
              "M/s; the ratios against the best of both:")
        csr = end
        print(WIDTH_HEAD)
        print("-" * len(WIDTH_HEAD))
        for r in rows:
            print(width_line(r, csr))
    if args.json:
        out = {"benchmark": "benchmarks/operator.py",
               "command": ".venv/bin/python benchmarks/operator.py " + " ".join(sys.argv[1:]),
               "machine": cpu, "device": dev.name,
               "config": {"ndet": 992, "nside": NSIDE, "kmax": 8, "band_GHz": 150,
                          "pointing": "random", "fraction": 0.99, "rounds": args.rounds},
               "unit": "million peak evaluations per second (detector x sample x "
                       "sub-frequency x kept peak)",
               "csr": {"H": round(csr[0] / 1e6), "HT": round(csr[1] / 1e6)},
               "rows": [dict(r, H=round(r["H"] / 1e6), HT=round(r["HT"] / 1e6),
                             H_csr=round(r["H"] / csr[0], 2), HT_csr=round(r["HT"] / csr[1], 2))
                        for r in rows]}
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
        print(f"\nwrote {args.json}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--widths", type=int, nargs="+",
                    help="the vector-width table at these widths (1 2 4 8 16)")
    ap.add_argument("--avx2-target", action="store_true",
                    help="with --widths: the same rows with PoCL compiling for an AVX2 CPU")
    ap.add_argument("--json", help="with --widths: write the rows to this file")
    ap.add_argument("--rounds", type=int, default=3,
                    help="with --widths: rounds over the widths of each row, the best kept")
    ap.add_argument("--transpose", default="deterministic",
                    choices=("deterministic", "atomic", "auto"),
                    help="the Hᵀ mode (auto: each operator times both on its first Hᵀ and "
                         "keeps the faster)")
    ap.add_argument("--memory-child", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--widths-child", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--target-name", help=argparse.SUPPRESS)
    ap.add_argument("--nsamps", type=int, nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    global TRANSPOSE
    TRANSPOSE = args.transpose
    if args.memory_child:
        return memory_child(args.memory_child)
    if args.widths:
        args.nsamps = args.nsamps or ([1000] if args.quick else [1000, 10000])
        return widths_child(args) if args.widths_child else widths_main(args)
    dev = get_device()
    print(f"machine: {machine()}")
    print(f"device: {dev.name} ({dev.compute_units} compute units); {dev.describe_kernels()}")
    print({"deterministic": "H^T mode: deterministic (partial maps per compute unit, ordered "
                            "reduction)",
           "atomic": "H^T mode: atomic (compare-and-swap additions)",
           "auto": "H^T mode: auto (each operator keeps the faster of deterministic and "
                   "atomic on its first H^T)"}[TRANSPOSE] + "\n")
    print("CSR baseline: NumPy twin's matrix, 992 det x 1000 samples, fraction 0.99, nsub 1, "
          "float32 values, int32 indices")
    best = (0.0, 0.0)
    for interleaved in (False, True):
        H0, csr_f, csr_t, build, size = csr_baseline(1000, interleaved)
        name = "interleaved (npix, 3) columns" if interleaved else "healpy (3, npix) columns"
        print(f"  {name}: H {csr_f / 1e6:.0f} M/s, H^T {csr_t / 1e6:.0f} M/s; build {build:.1f} s, "
              f"{size / 2**20:.0f} MiB ({size / H0.nsamp / 1e3:.0f} kB and "
              f"{build / H0.nsamp * 1e3:.1f} ms per pointing)")
        best = (max(best[0], csr_f), max(best[1], csr_t))
        del H0
    csr_f, csr_t = best
    print("  ratios below are against the faster CSR of each direction\n")
    head = (f"{'nsamp':>6} {'frac':>5} {'nsub':>4} {'dtype':>7} {'evals':>9} "
            f"{'H M/s':>7} {'HT M/s':>7} {'H/CSR':>6} {'HT/CSR':>6}")
    print(head)
    print("-" * len(head))
    for nsamp in ((1000,) if args.quick else (1000, 10000)):
        for fraction in (0.99, 1.0):
            for nsub in (1, 4):
                for dtype in (np.float32, np.float64):
                    H = operator(nsamp, fraction, nsub, dtype)
                    f, t = operator_rates(H, 2 if nsamp > 1000 else 3)
                    print(f"{nsamp:>6} {fraction:>5} {nsub:>4} {np.dtype(dtype).name:>7} "
                          f"{H.nevaluations:>9.3g} {f / 1e6:>7.0f} {t / 1e6:>7.0f} "
                          f"{f / csr_f:>6.2f} {t / csr_t:>6.2f}{mode_note(H)}", flush=True)
                    del H
    print("\nby scanning strategy (fraction 0.99, nsub 1; repeat: repeat kernels, "
          "repeat-gen: grouping off; /rand: against random, same nsamp and dtype):")
    head = (f"{'pointing':>10} {'nsamp':>6} {'dtype':>7} {'evals':>9} "
            f"{'H M/s':>7} {'HT M/s':>7} {'H/CSR':>6} {'HT/CSR':>6} "
            f"{'H/rand':>6} {'HT/rand':>7}")
    print(head)
    print("-" * len(head))
    rows = (("random", "random", True), ("repeat", "repeat", True),
            ("repeat-gen", "repeat", False), ("sweeping", "sweeping", True))
    for nsamp in ((1000,) if args.quick else (1000, 10000)):
        for dtype in (np.float32, np.float64):
            for label, strategy, grouping in rows:
                H = operator(nsamp, 0.99, 1, dtype, strategy, grouping)
                f, t = operator_rates(H, 2 if nsamp > 1000 else 3)
                if strategy == "random":
                    rand = (f, t)
                print(f"{label:>10} {H.nsamp:>6} {np.dtype(dtype).name:>7} "
                      f"{H.nevaluations:>9.3g} {f / 1e6:>7.0f} {t / 1e6:>7.0f} "
                      f"{f / csr_f:>6.2f} {t / csr_t:>6.2f} "
                      f"{f / rand[0]:>6.2f} {t / rand[1]:>7.2f}{mode_note(H)}", flush=True)
                del H
    print("\nmemory (992 det, float32, fraction 0.99, nsub 1; peak RSS of a fresh process):")
    for nsamp in ((10000,) if args.quick else (10000, 100000)):
        out = subprocess.run([sys.executable, __file__, "--memory-child", str(nsamp)],
                             capture_output=True, text=True, check=True).stdout
        r = json.loads(out.strip().splitlines()[-1])
        print(f"  {nsamp:>6} samples: peak RSS {r['rss'] / 2**30:.2f} GiB, "
              f"TOD {r['tod'] / 2**30:.2f} GiB, "
              f"RSS - TOD {(r['rss'] - r['tod']) / 2**30:.2f} GiB")


if __name__ == "__main__":
    main()
