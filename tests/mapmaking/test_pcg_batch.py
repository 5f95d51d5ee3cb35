"""Batched PCG: k systems with one A give the k single-PCG answers bit for bit, each
stops on its own test, and a resumed batch reaches the uninterrupted answer bit for bit."""
import numpy as np
import pytest

from qubic_cl.mapmaking.pcg import pcg
from qubic_cl.mapmaking.pcg_batch import pcg_batch


def _system(n=60, seed=0):
    rng = np.random.default_rng(seed)
    Q = rng.normal(size=(n, n))
    A = Q @ Q.T + n * np.diag(rng.uniform(0.1, 10, n))      # SPD, condition ~100
    Minv = 1.0 / np.diag(A)
    return A, (lambda r: Minv * r)


def _batched(A, calls=None):
    def apply(X):
        if calls is not None:
            calls.append(len(X))
        return np.array([A @ x for x in X])
    return apply


def test_equal_to_single_runs_bit_for_bit():
    A, M = _system()
    rng = np.random.default_rng(1)
    B = rng.normal(size=(5, 60))
    B[3] *= 1e-6                         # another scale: same relative tolerance
    B[4] = A @ rng.normal(size=60)
    calls = []
    res = pcg_batch(_batched(A, calls), B, M, tol=1e-10, maxiter=500)
    for b, r in zip(B, res):
        single = pcg(lambda x: A @ x, b, M, tol=1e-10, maxiter=500)
        assert r.converged and single.converged
        assert r.niter == single.niter
        assert np.array_equal(r.x, single.x)
        assert [h["residual"] for h in r.history] == [h["residual"] for h in single.history]
    # one application per iteration, and converged systems drop out of the batch
    assert len(calls) == max(r.niter for r in res)
    assert calls[0] == 5 and calls == sorted(calls, reverse=True)


def test_zero_rhs_and_maxiter():
    A, M = _system()
    B = np.zeros((2, 60))
    B[1] = 1.0
    res = pcg_batch(_batched(A), B, M, tol=1e-12, maxiter=3)
    assert res[0].converged and res[0].niter == 0 and np.all(res[0].x == 0)
    assert not res[1].converged and res[1].niter == 3


def test_resume_is_bit_identical(tmp_path):
    A, M = _system(seed=2)
    B = np.random.default_rng(3).normal(size=(3, 60))
    full = pcg_batch(_batched(A), B, M, tol=1e-11, maxiter=400)
    ckpt = tmp_path / "batch.npz"
    part = pcg_batch(_batched(A), B, M, tol=1e-11, maxiter=7, checkpoint=ckpt,
                     checkpoint_every=2)
    assert all(r.niter == 7 for r in part) and ckpt.is_file()
    resumed = pcg_batch(_batched(A), B, M, tol=1e-11, maxiter=400, checkpoint=ckpt)
    for a, b in zip(full, resumed):
        assert b.resumed_from == 7
        assert np.array_equal(a.x, b.x) and a.niter == b.niter
    with pytest.raises(ValueError, match="another problem"):
        pcg_batch(_batched(A), B * 2, M, tol=1e-11, checkpoint=ckpt)


def test_bad_input():
    A, M = _system()
    with pytest.raises(ValueError, match="tol"):
        pcg_batch(_batched(A), np.ones((2, 60)), M, tol=0)
    with pytest.raises(ValueError, match="B: expected"):
        pcg_batch(_batched(A), np.ones(60), M)
