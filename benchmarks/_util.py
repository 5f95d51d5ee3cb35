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
    """The CPU model and the number of CPUs this process may use, e.g. "Intel(R) Xeon(R)
    Processor @ 2.00GHz, 2 CPUs": recorded with benchmark rows, whose timings are
    comparable only on the same machine kind (and with agreeing ``machine_probe``)."""
    import os
    import platform
    model = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo") as f:
            model = next((ln.split(":", 1)[1].strip() for ln in f
                          if ln.startswith("model name")), model)
    except OSError:
        pass
    return f"{model}, {len(os.sched_getaffinity(0))} CPUs"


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
