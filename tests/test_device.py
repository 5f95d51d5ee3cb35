"""The OpenCL device layer: selection, program cache, missing platform."""
import os
import subprocess
import sys

import numpy as np
import pytest

from qubic_cl.device import get_device, kernel_source, real_dtype


def test_program_cache_and_precision():
    dev = get_device()
    assert dev.program(np.float32) is dev.program(np.float32)
    assert dev.kernel(np.float32, "project_forward") is dev.kernel(np.float32, "project_forward")
    if dev.has_fp64:
        assert dev.program(np.float64) is not dev.program(np.float32)
        assert "-DQCL_DOUBLE=1" in dev.options(np.float64)
    with pytest.raises(ValueError, match="dtype"):
        real_dtype(np.float16)


def test_kernels_ship_with_package():
    src = kernel_source()
    assert "project_forward" in src and "qcl_vec2pix_ring" in src


def _run(code, **env):
    e = dict(os.environ, **env)
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=e)


def test_pyopencl_ctx_is_honoured():
    r = _run("from qubic_cl.device import get_device; print(get_device().name)",
             PYOPENCL_CTX="0:0")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip()


def test_no_platform_message(tmp_path):
    r = _run("from qubic_cl.cli import main; raise SystemExit(main(['devices']))",
             OCL_ICD_VENDORS=str(tmp_path), OPENCL_VENDOR_PATH=str(tmp_path))
    assert r.returncode == 2
    assert "no OpenCL platform" in r.stderr and "pocl-opencl-icd" in r.stderr


def test_bad_vector_width_is_refused():
    """A bad QUBIC_CL_VECTOR_WIDTH: one line naming the variable and the accepted values,
    exit status 2, before OpenCL opens."""
    r = _run("from qubic_cl.cli import main; raise SystemExit(main(['devices']))",
             QUBIC_CL_VECTOR_WIDTH="12")
    assert r.returncode == 2
    assert "QUBIC_CL_VECTOR_WIDTH='12'" in r.stderr and "1, 2, 4, 8, 16" in r.stderr
    assert "Traceback" not in r.stderr
