"""The one module that talks to OpenCL: device selection, program builds, buffers.

Device selection follows pyopencl conventions: if ``PYOPENCL_CTX`` is set, the context
is created by ``pyopencl.create_some_context(interactive=False)`` (e.g.
``PYOPENCL_CTX=0:1``); otherwise the first GPU of any platform is used, else a CPU
device, preferring PoCL. ``QUBIC_CL_DEVICE`` (a substring of the device or platform
name) can also pick a device. Programs are built from ``kernels/*.cl`` with ``-D``
options for the precision and the vector width, and cached per (device, options) in the
process.

The vector width (samples per OpenCL vector in the kernels) comes from the device, once
per device and precision (:meth:`Device.width_choice`): on a GPU 1 (the GPU path: one
sample per work-item, work-groups of the device's size); on a CPU two registers of the
instruction set its kernel compiler targets per vector, at most 512 bits (the target
found by building a probe kernel: AVX-512 512-bit registers, AVX / AVX2 256, SSE / NEON
128): AVX-512 and AVX2 16 floats / 8 doubles, SSE and NEON 8 / 4; on a device whose
target is unknown, its preferred width (``CL_DEVICE_PREFERRED_VECTOR_WIDTH_FLOAT`` /
``_DOUBLE``).
``QUBIC_CL_VECTOR_WIDTH`` overrides it: one of 1, 2, 4, 8, 16 for both precisions, or
two, float32 then float64 (``16,8``). ``QUBIC_CL_KERNEL_PATH=gpu`` runs the GPU path on
any device (tests on PoCL), ``cpu`` the vector path.
"""
from __future__ import annotations

import os
import time
import warnings
from collections import defaultdict
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources

import numpy as np

from .config import ConfigError
from .errors import UserError

__all__ = ["Device", "get_device", "list_devices", "real_dtype", "NoOpenCLError",
           "WidthError", "WIDTHS", "VECTOR_BITS", "VECTORS_PER_ITEM", "MAX_SAMPLES_PER_ITEM",
           "vector_width", "samples_per_item"]

#: the vector widths the kernels are built for (samples per OpenCL vector, -DQCL_VW);
#: 1 is scalar code
WIDTHS = (1, 2, 4, 8, 16)
#: vectors of consecutive samples one work-item of the projection kernels handles on the
#: vector (CPU) path, -DQCL_NB; the GPU path handles one sample per work-item
VECTORS_PER_ITEM = 8
#: the most samples a work-item handles at any width: TOD padded to a multiple of it fit
#: every device (N⁻¹'s default padding)
MAX_SAMPLES_PER_ITEM = max(WIDTHS) * VECTORS_PER_ITEM
#: the most bits of a kernel vector on a CPU: two registers of the target per vector up
#: to this (measured on an AMD EPYC with AVX-512, PoCL compiling for AVX-512 and for
#: AVX2: 16 floats beat 8 by 1.2-1.3× on both targets, 8 doubles beat 4 by 1.2-1.4× on
#: AVX2 and tie with 16 on AVX-512; benchmarks/results/operator_widths.json)
VECTOR_BITS = 512
#: the environment variables of the width and of the kernel path
WIDTH_ENV = "QUBIC_CL_VECTOR_WIDTH"
PATH_ENV = "QUBIC_CL_KERNEL_PATH"
#: the most work-items of a GPU-path work-group
GPU_GROUP_MAX = 256

#: the OpenCL sources, concatenated in this order into one program (a file uses what the
#: files before it define): types, HEALPix, the peaks, the gathers and scatters, the loop
#: nest of the projections, H and Hᵀ (one column, k columns, repeated directions), the
#: preconditioner blocks, N⁻¹, the bolometer response
_KERNEL_FILES = ("common.cl", "healpix.cl", "peaks.cl", "gather_scatter.cl",
                 "projection_loop.cl", "projection.cl", "projection_batch.cl",
                 "projection_repeat.cl", "preconditioner.cl", "invn.cl", "bolometer.cl")

_INSTALL_HINT = (
    "qubic_cl needs an OpenCL platform. On Debian/Ubuntu install the CPU implementation "
    "PoCL with `apt-get install pocl-opencl-icd` (or run scripts/setup.sh), or "
    "`pip install pocl-binary-distribution`; on a GPU node install the vendor's OpenCL "
    "driver (NVIDIA: the driver's libnvidia-opencl ICD).")


class NoOpenCLError(UserError, RuntimeError):
    """No usable OpenCL platform or device."""


class WidthError(ConfigError):
    """A bad QUBIC_CL_VECTOR_WIDTH or QUBIC_CL_KERNEL_PATH (the message names the
    variable and the accepted values)."""


def _env_widths():
    """QUBIC_CL_VECTOR_WIDTH as {dtype: width}, or None when unset."""
    raw = os.environ.get(WIDTH_ENV, "").strip()
    if not raw:
        return None
    parts = [x.strip() for x in raw.split(",")]
    ok = [x for x in parts if x.isdigit() and int(x) in WIDTHS]
    if len(ok) != len(parts) or len(parts) not in (1, 2):
        raise WidthError(f"{WIDTH_ENV}={raw!r}: expected one of {', '.join(map(str, WIDTHS))} "
                         "(both precisions), or two of them, float32 then float64 "
                         "(e.g. '16,8')")
    w = [int(x) for x in parts]
    return {np.dtype(np.float32): w[0], np.dtype(np.float64): w[-1]}


def _env_path():
    """QUBIC_CL_KERNEL_PATH: 'gpu', 'cpu', or None when unset."""
    raw = os.environ.get(PATH_ENV, "").strip().lower()
    if raw not in ("", "gpu", "cpu"):
        raise WidthError(f"{PATH_ENV}={os.environ[PATH_ENV]!r}: expected 'gpu' (one sample "
                         "per work-item) or 'cpu' (vectors of samples)")
    return raw or None


#: the probe of the kernel compiler's target: register bits of its widest vector unit
_PROBE = """
__kernel void qcl_target_bits(__global int *out)
{
#if defined(__AVX512F__)
    out[0] = 512;
#elif defined(__AVX__)
    out[0] = 256;
#elif defined(__SSE2__) || defined(__ARM_NEON) || defined(__ARM_NEON__) || defined(__ALTIVEC__)
    out[0] = 128;
#else
    out[0] = 0;
#endif
}
"""
#: the instruction sets of the probe's register widths
TARGET_NAMES = {512: "AVX-512", 256: "AVX/AVX2", 128: "SSE/NEON"}


def real_dtype(dtype) -> np.dtype:
    """Validate the precision switch: float32 or float64."""
    dt = np.dtype(dtype)
    if dt not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"dtype: must be float32 or float64 (got {dt})")
    return dt


def vector_width(dtype, device=None) -> int:
    """Samples per kernel vector for the precision ``dtype`` on ``device`` (default: the
    process-wide device)."""
    return (device or get_device()).vector_width(dtype)


def samples_per_item(dtype, device=None) -> int:
    """Samples one projection work-item handles on ``device`` (default: the process-wide
    device); TOD on the device are padded to a multiple of it (the padding is zero and
    never read back)."""
    return (device or get_device()).samples_per_item(dtype)


def _cl():
    try:
        import pyopencl as cl
    except ImportError as exc:  # pragma: no cover - pyopencl is a dependency
        raise NoOpenCLError("pyopencl is not installed. " + _INSTALL_HINT) from exc
    return cl


def list_devices():
    """All OpenCL devices as (platform index, device index, platform, device)."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise NoOpenCLError(f"no OpenCL platform found ({exc}). " + _INSTALL_HINT) from exc
    out = []
    for ip, p in enumerate(platforms):
        try:
            devs = p.get_devices()
        except cl.Error:
            continue
        for idv, d in enumerate(devs):
            out.append((ip, idv, p, d))
    if not out:
        raise NoOpenCLError("no OpenCL device found. " + _INSTALL_HINT)
    return out


def _choose_device():
    """QUBIC_CL_DEVICE's first match, else the first GPU, else PoCL's CPU device. Under
    MPI the ranks of a node take the matching devices / GPUs in turn (local rank modulo
    their number), so a node with several GPUs gives one to each rank."""
    from .parallel import launched_by_mpi, local_rank
    cl = _cl()
    devices = list_devices()
    turn = local_rank() if launched_by_mpi() else 0
    want = os.environ.get("QUBIC_CL_DEVICE")
    if want:
        match = [d for _, _, p, d in devices
                 if want.lower() in d.name.lower() or want.lower() in p.name.lower()]
        if match:
            return match[turn % len(match)]
        names = ", ".join(f"{p.name}: {d.name}" for _, _, p, d in devices)
        raise NoOpenCLError(f"QUBIC_CL_DEVICE={want!r} matches no device (have: {names})")
    gpus = [d for _, _, _, d in devices if d.type & cl.device_type.GPU]
    if gpus:
        return gpus[turn % len(gpus)]
    cpus = [(p, d) for _, _, p, d in devices if d.type & cl.device_type.CPU]
    pocl = [d for p, d in cpus if "portable" in p.name.lower() or "pocl" in p.name.lower()]
    if pocl:
        return pocl[0]
    return (cpus[0][1] if cpus else devices[0][3])


@dataclass
class Device:
    """An OpenCL context + in-order queue on one device, and its program cache.

    ``widths`` ({dtype: width}) and ``gpu_path`` fix the vector width and the kernel
    path; by default (None) they come from ``QUBIC_CL_VECTOR_WIDTH``,
    ``QUBIC_CL_KERNEL_PATH`` and the device (see the module docstring)."""

    context: object
    queue: object
    _programs: dict = field(default_factory=dict, repr=False)
    widths: dict | None = None
    gpu_path: bool | None = None
    #: wall time [s] per category ("kernels", "transfers") of the timed device calls,
    #: accumulated while ``profiling`` is on (benchmarks); off by default
    profiling: bool = False
    timings: dict = field(default_factory=lambda: defaultdict(float), repr=False)

    @contextmanager
    def timed(self, category: str):
        """Add the wall time of the block, queue drained before and after, to
        ``timings[category]`` when ``profiling`` is on; a no-op otherwise."""
        if not self.profiling:
            yield
            return
        self.queue.finish()
        t = time.perf_counter()
        try:
            yield
        finally:
            self.queue.finish()
            self.timings[category] += time.perf_counter() - t

    def __post_init__(self):
        if self.gpu_path is None:
            path = _env_path()
            self.gpu_path = self.is_gpu if path is None else path == "gpu"
        if self.widths is not None:
            self.widths = {real_dtype(k): int(v) for k, v in self.widths.items()}
            bad = [v for v in self.widths.values() if v not in WIDTHS]
            if bad:
                raise ValueError(f"widths: must be in {WIDTHS} (got {bad[0]})")
        self._choices, self._group_sizes = {}, {}

    @property
    def device(self):
        return self.context.devices[0]

    def width_choice(self, dtype) -> tuple:
        """(width, why) of the kernels' vectors for the precision ``dtype``, e.g.
        ``(16, "AVX/AVX2 target: two 256-bit registers per vector; device preferred 8")``;
        chosen once per device and precision."""
        dt = real_dtype(dtype)
        got = self._choices.get(dt)
        if got is None:
            got = self._choices[dt] = self._choose_width(dt)
        return got

    def _choose_width(self, dt) -> tuple:
        if self.widths is not None and dt in self.widths:
            return self.widths[dt], "set by the caller"
        env = _env_widths()
        if env is not None:
            return env[dt], f"set by {WIDTH_ENV}={os.environ[WIDTH_ENV].strip()}"
        if self.gpu_path:
            return 1, ("GPU path: one sample per work-item" if self.is_gpu else
                       f"GPU path ({PATH_ENV}=gpu): one sample per work-item")
        pref = self.preferred_width(dt)
        bits = self.target_bits()
        if bits:
            # two registers per vector, at most 512 bits (VECTOR_BITS)
            vbits = min(VECTOR_BITS, 2 * bits)
            width = max(w for w in WIDTHS if w <= vbits // (8 * dt.itemsize))
            regs = "one" if vbits == bits else "two"
            return width, (f"{TARGET_NAMES[bits]} target: {regs} {bits}-bit register"
                           f"{'s' if regs == 'two' else ''} per vector; device preferred "
                           f"{pref}")
        width = max([w for w in WIDTHS if w <= pref] or [1])
        return width, (f"device preferred {pref}" if pref else "device has no preferred width")

    def preferred_width(self, dtype) -> int:
        """The device's CL_DEVICE_PREFERRED_VECTOR_WIDTH_FLOAT / _DOUBLE for ``dtype``."""
        d = self.device
        return int(d.preferred_vector_width_double if real_dtype(dtype) == np.float64
                   else d.preferred_vector_width_float)

    def target_bits(self) -> int:
        """Register bits of the widest vector unit the kernel compiler targets (512, 256,
        128; 0 when unknown, e.g. on a GPU), from a probe kernel built once per device."""
        bits = getattr(self, "_target_bits", None)
        if bits is None:
            bits = 0
            if self.device.type & _cl().device_type.CPU:
                cl = _cl()
                try:
                    prg = cl.Program(self.context, _PROBE).build()
                    out = np.zeros(1, np.int32)
                    buf = cl.Buffer(self.context, cl.mem_flags.WRITE_ONLY, out.nbytes)
                    prg.qcl_target_bits(self.queue, (1,), (1,), buf)
                    cl.enqueue_copy(self.queue, out, buf)
                    bits = int(out[0])
                except cl.Error:          # pragma: no cover - a device that cannot probe
                    bits = 0
            self._target_bits = bits
        return bits

    def vector_width(self, dtype) -> int:
        """Samples per kernel vector for the precision ``dtype`` (-DQCL_VW)."""
        return self.width_choice(dtype)[0]

    @property
    def vectors_per_item(self) -> int:
        """Vectors one projection work-item handles (-DQCL_NB): 1 on the GPU path."""
        return 1 if self.gpu_path else VECTORS_PER_ITEM

    def samples_per_item(self, dtype) -> int:
        """Samples one projection work-item handles; device TOD are padded to a multiple
        of it (the padding is zero and never read back)."""
        return self.vector_width(dtype) * self.vectors_per_item

    def describe_width(self, dtype) -> str:
        """E.g. "vector width 16 (device preferred 16)"."""
        w, why = self.width_choice(dtype)
        return f"vector width {w} ({why})"

    def describe_kernels(self) -> str:
        """The kernel path and the widths of both precisions, in one line."""
        path = ("GPU path (one sample per work-item)" if self.gpu_path
                else "vector path")
        parts = [f"float32 {self.describe_width(np.float32)}"]
        if self.has_fp64:
            parts.append(f"float64 {self.describe_width(np.float64)}")
        return f"{path}; " + "; ".join(parts)

    def launch(self, kernel, nitems: int):
        """(global, local) sizes of a launch of ``nitems`` work-items: (nitems, None) on
        the vector path (PoCL picks the work-group); on the GPU path work-groups of the
        kernel's size on this device (at most GPU_GROUP_MAX, a multiple of its preferred
        multiple) and the global size rounded up to them (the kernels return for
        work-items past the last item)."""
        nitems = max(int(nitems), 1)
        if not self.gpu_path:
            return (nitems,), None
        size = self._group_sizes.get(id(kernel))
        if size is None:
            cl = _cl()
            d = self.device
            size = min(GPU_GROUP_MAX, kernel.get_work_group_info(
                cl.kernel_work_group_info.WORK_GROUP_SIZE, d))
            mult = kernel.get_work_group_info(
                cl.kernel_work_group_info.PREFERRED_WORK_GROUP_SIZE_MULTIPLE, d)
            if mult and size >= mult:
                size -= size % mult
            size = self._group_sizes[id(kernel)] = max(1, size)
        return (-(-nitems // size) * size,), (size,)

    @property
    def name(self) -> str:
        d = self.device
        return f"{d.platform.name.strip()}: {d.name.strip()}"

    @property
    def is_gpu(self) -> bool:
        return bool(self.device.type & _cl().device_type.GPU)

    @property
    def has_fp64(self) -> bool:
        return "cl_khr_fp64" in self.device.extensions or self.device.double_fp_config != 0

    @property
    def compute_units(self) -> int:
        return int(self.device.max_compute_units)

    @property
    def max_alloc(self) -> int:
        return int(self.device.max_mem_alloc_size)

    def options(self, dtype) -> tuple:
        dt = real_dtype(dtype)
        opts = []
        if dt == np.float64:
            if not self.has_fp64:
                raise ValueError(f"dtype: float64 requested but device {self.name} has no fp64")
            opts.append("-DQCL_DOUBLE=1")
        if self.has_fp64:
            opts.append("-DQCL_ACC_DOUBLE=1")
        opts += [f"-DQCL_VW={self.vector_width(dt)}", f"-DQCL_NB={self.vectors_per_item}"]
        return tuple(opts)

    def acc_dtype(self, dtype) -> np.dtype:
        """Accumulator type of map sums in H^T: float64 when the device supports it."""
        return np.dtype(np.float64 if self.has_fp64 else real_dtype(dtype))

    def program(self, dtype, defines: tuple = ()):
        """The built qubic_cl program for this precision (cached), with the extra build
        options ``defines`` of a kernel variant (e.g. ``("-DQCL_MIXING=1",)``)."""
        opts = self.options(dtype) + tuple(defines)
        prg = self._programs.get(opts)
        if prg is None:
            cl = _cl()
            with warnings.catch_warnings():
                # PoCL notes when vectors wider than the target's registers change the ABI
                # of its builtins (hundreds of lines, harmless; e.g. an explicit
                # QUBIC_CL_VECTOR_WIDTH=16 on an AVX2 CPU): pyopencl's
                # "Non-empty compiler output" warning (two lines on stderr) is shown only
                # when the user asks for that output with PYOPENCL_COMPILER_OUTPUT
                if not os.environ.get("PYOPENCL_COMPILER_OUTPUT"):
                    warnings.simplefilter("ignore", cl.CompilerWarning)
                prg = cl.Program(self.context, kernel_source()).build(options=list(opts))
            self._programs[opts] = prg
        return prg

    def kernel(self, dtype, name: str, defines: tuple = ()):
        """A kernel of the program for this precision and variant ``defines`` (see
        ``program``; cached: one object per name)."""
        key = (self.options(dtype) + tuple(defines), name)
        k = self._programs.get(key)
        if k is None:
            k = self._programs[key] = _cl().Kernel(self.program(dtype, defines), name)
        return k

    def to_device(self, array, dtype=None):
        """Upload a host array (copied, C-contiguous) to a pyopencl Array."""
        import pyopencl.array as cla
        a = np.ascontiguousarray(array, dtype=dtype)
        return cla.to_device(self.queue, a)

    def empty(self, shape, dtype):
        import pyopencl.array as cla
        return cla.empty(self.queue, shape, np.dtype(dtype))

    def zeros(self, shape, dtype):
        import pyopencl.array as cla
        return cla.zeros(self.queue, shape, np.dtype(dtype))


@lru_cache(maxsize=1)
def kernel_source() -> str:
    """The concatenated OpenCL source shipped with the package."""
    pkg = resources.files("qubic_cl.kernels")
    return "\n".join(pkg.joinpath(name).read_text() for name in _KERNEL_FILES)


_DEVICE = None


def get_device() -> Device:
    """The process-wide Device (created on first use)."""
    global _DEVICE
    if _DEVICE is None:
        _env_widths(), _env_path()     # a bad setting is refused before OpenCL opens
        from .parallel import world
        world()                  # under MPI: PoCL's one thread per rank, before OpenCL opens
        cl = _cl()
        if os.environ.get("PYOPENCL_CTX"):
            ctx = cl.create_some_context(interactive=False)
        else:
            ctx = cl.Context([_choose_device()])
        _DEVICE = Device(ctx, cl.CommandQueue(ctx))
    return _DEVICE
