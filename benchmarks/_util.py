"""Shared helpers of the benchmark scripts."""
import resource


def peak_rss() -> int:
    """Peak resident set size of this process [bytes] (VmHWM: unlike ru_maxrss it is not
    inherited from the parent across exec)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) * 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


def machine() -> str:
    """The CPU model, family and model numbers, widest vector extension, and the number
    of CPUs this process may use, e.g. "AMD EPYC (family 26, model 2, AVX-512), 2 CPUs":
    recorded with benchmark rows, whose timings are comparable only on the same machine
    kind (and with agreeing ``machine_probe``). The model name alone does not tell
    machines apart: "AMD EPYC" was a Zen 3 with AVX2 and a Zen 5 with AVX-512 here, and
    the H probe of the Monte-Carlo rows (float32, 1 000 samples) ran at 194–378 and
    394–850 M peak evaluations/s on them."""
    import os
    import platform
    model, fields = platform.processor() or platform.machine(), {}
    try:
        with open("/proc/cpuinfo") as f:
            for ln in f:
                if not ln.strip():
                    break  # the first CPU's block is enough
                key, _, value = ln.partition(":")
                fields[key.strip()] = value.strip()
    except OSError:
        pass
    model = fields.get("model name", model)
    flags = fields.get("flags", "").split()
    vector = ("AVX-512" if "avx512f" in flags else "AVX2" if "avx2" in flags
              else "no AVX2" if flags else "")
    kind = ", ".join(x for x in (f"family {fields['cpu family']}" if "cpu family" in fields
                                 else "", f"model {fields['model']}" if "model" in fields
                                 else "", vector) if x)
    return f"{model}{f' ({kind})' if kind else ''}, {len(os.sched_getaffinity(0))} CPUs"


def machine_probe(seconds: float = 2.0) -> float:
    """Speed of this machine now, in M nonzeros/s of one fixed float32 scipy CSR
    matrix-vector product (200 000 × 200 000, 2e6 random nonzeros, one thread).

    Benchmark rows measured in different sessions, or on a shared machine, are
    comparable only when their probes agree: on one 2-core machine of this project the
    CSR baseline of ``operator.py --quick`` ran at 53–75 M/s and H at 124 M/s, against
    297–310 and 728 M/s (10 000 samples) on another."""
    import time

    import numpy as np
    import scipy.sparse as sp
    rng = np.random.default_rng(0)
    n, nnz = 200_000, 2_000_000
    a = sp.csr_matrix((rng.standard_normal(nnz).astype(np.float32),
                       (rng.integers(0, n, nnz), rng.integers(0, n, nnz))), shape=(n, n))
    x = rng.standard_normal(n).astype(np.float32)
    a @ x
    t, k = time.perf_counter(), 0
    while time.perf_counter() - t < seconds:
        a @ x
        k += 1
    return a.nnz * k / (time.perf_counter() - t) / 1e6
