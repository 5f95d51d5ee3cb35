#!/usr/bin/env bash
# The OpenCL kernels on a GPU device, in under 5 minutes: kernel parity with the NumPy
# twin, adjointness and determinism (single and batched), the parity of the GPU path
# (one sample per work-item, work-groups of the device's size) with the vector widths,
# then the operator benchmark with Hᵀ 'auto' (each row times the deterministic and the
# atomic Hᵀ and keeps the faster: the rows show both), and the batch benchmark. On PoCL
# the same checks of the GPU path run with QUBIC_CL_KERNEL_PATH=gpu. Run from the
# repository root on a GPU machine with the vendor's OpenCL ICD (NVIDIA:
# libnvidia-opencl; docs/devices.md):
#
#     bash benchmarks/gpu_check.sh            # picks the first GPU (qubic_cl's default)
#     PYOPENCL_CTX=0:0 bash benchmarks/gpu_check.sh
#     QUBIC_CL_KERNEL_PATH=gpu bash benchmarks/gpu_check.sh   # the GPU path on a CPU
#
# Prints the device, the test summary and the two benchmark tables; exits non-zero if a
# test fails. Nothing is written in the repository.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-.venv/bin/python}
[ -x "$PY" ] || PY=python3
echo "== device"
"$PY" -m qubic_cl.cli devices
echo "== kernel parity, adjointness, determinism (single and batched)"
timeout 180 "$PY" -m pytest -q -p no:cacheprovider tests/operators/test_acquisition.py \
    tests/operators/test_healpix_kernel.py tests/operators/test_invn.py \
    tests/operators/test_batch.py tests/operators/test_bolometer.py \
    tests/operators/test_widths.py tests/operators/test_mixing.py \
    tests/mapmaking/test_preconditioner.py
echo "== operator benchmark (1 000 samples), H^T auto: each row times both modes"
timeout 80 "$PY" benchmarks/operator.py --quick --transpose auto
echo "== batched operator benchmark"
timeout 40 "$PY" benchmarks/batch.py --nsamp 1000
