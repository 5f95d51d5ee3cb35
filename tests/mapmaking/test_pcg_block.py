"""Block PCG (Ji & Li 2017): each system solved to its tolerance, in no more iterations
than independent PCGs, robust to dependent and zero right-hand sides, and a resumed run
reaches the uninterrupted answer bit for bit."""
import numpy as np
import pytest

from qubic_cl.io import InputFileError
from qubic_cl.mapmaking.pcg import checkpoint_iteration
from qubic_cl.mapmaking.pcg_batch import pcg_batch
from qubic_cl.mapmaking.pcg_block import orth, pcg_block

N = 300


def _system(n=N, seed=0):
    """SPD, spectrum log-spaced over 1..1e4 under random diagonal scales of e^±1.5, so the
    Jacobi-preconditioned matrix has a condition number ~1e4."""
    rng = np.random.default_rng(seed)
    U, _ = np.linalg.qr(rng.normal(size=(n, n)))
    d = np.exp(rng.uniform(-1.5, 1.5, n))
    A = d[:, None] * ((U * np.logspace(0, 4, n)) @ U.T) * d[None, :]
    A = 0.5 * (A + A.T)
    Minv = 1.0 / np.diag(A)
    return A, (lambda r: Minv * r)


def _batched(A, calls=None):
    def apply(X):
        if calls is not None:
            calls.append(len(X))
        return X @ A.T
    return apply


def _check(A, B, res, tol):
    cond = np.linalg.cond(A)
    for b, r in zip(B, res):
        bn = np.linalg.norm(b)
        if bn == 0:
            assert r.converged and r.niter == 0 and not r.history and np.all(r.x == 0)
            continue
        assert r.converged and r.niter == len(r.history) >= 1
        assert [h["iteration"] for h in r.history] == list(range(1, r.niter + 1))
        true = np.linalg.norm(b - A @ r.x) / bn
        last = r.history[-1]["residual"]
        assert last < tol
        assert abs(last - true) < 1e-3 * tol          # recursive = true residual
        xs = np.linalg.solve(A, b)
        assert np.linalg.norm(r.x - xs) <= cond * tol * np.linalg.norm(xs)


def test_solutions_and_fewer_iterations_than_batch():
    A, M = _system()
    B = np.random.default_rng(1).normal(size=(8, N))
    B[3] *= 1e-6                         # another scale: same relative tolerance
    tol = 1e-8
    calls = []
    res = pcg_block(_batched(A, calls), B, M, tol=tol, maxiter=2000)
    _check(A, B, res, tol)
    assert len(calls) == max(r.niter for r in res)          # one A_batch per iteration
    assert max(calls) <= 8 and calls == sorted(calls, reverse=True)
    indep = pcg_batch(_batched(A), B, M, tol=tol, maxiter=2000)
    assert all(r.converged for r in indep)
    for blk, ind in zip(res, indep):
        assert blk.niter <= ind.niter, ([r.niter for r in res], [r.niter for r in indep])
    # ... and far fewer A applications in all
    assert sum(calls) < sum(r.niter for r in indep)


def test_dependent_and_zero_rhs():
    A, M = _system(seed=4)
    rng = np.random.default_rng(5)
    B = rng.normal(size=(6, N))
    B[1] = B[0]                          # duplicated
    B[2] = -3e-4 * B[0]                  # dependent, another scale
    B[4] = 0.0                           # zero
    B[5] = B[0] - 2 * B[3]               # a combination
    calls = []
    res = pcg_block(_batched(A, calls), B, M, tol=1e-9, maxiter=2000)
    _check(A, B, res, 1e-9)
    assert calls[0] == 2                 # span of the 5 non-zero rhs: 2 directions
    assert np.allclose(res[1].x, res[0].x, rtol=0, atol=1e-12 * np.abs(res[0].x).max())
    assert res[4].niter == 0 and np.all(res[4].x == 0)
    # all zero: nothing to do
    zero = pcg_block(_batched(A), np.zeros((2, N)), M)
    assert all(r.converged and r.niter == 0 and np.all(r.x == 0) for r in zero)


def test_maxiter_and_multidimensional_vectors():
    A, M = _system(seed=6)
    B = np.random.default_rng(7).normal(size=(3, N))
    flat = pcg_block(_batched(A), B, M, tol=1e-12, maxiter=5)
    assert all(not r.converged and r.niter == 5 for r in flat)
    # (k, 3, 100) vectors: the inner products run over all elements
    res = pcg_block(lambda X: (X.reshape(len(X), N) @ A.T).reshape(X.shape),
                    B.reshape(3, 3, 100), lambda r: M(r.ravel()).reshape(r.shape),
                    tol=1e-12, maxiter=5)
    for a, b in zip(flat, res):
        assert b.x.shape == (3, 100) and np.array_equal(a.x.ravel(), b.x.ravel())


def test_resume_is_bit_identical(tmp_path):
    A, M = _system(seed=2)
    B = np.random.default_rng(3).normal(size=(4, N))
    B[2] = B[1]
    full = pcg_block(_batched(A), B, M, tol=1e-10, maxiter=1000)
    assert all(r.converged for r in full)
    ckpt = tmp_path / "block.npz"
    part = pcg_block(_batched(A), B, M, tol=1e-10, maxiter=7, checkpoint=ckpt,
                     checkpoint_every=2)
    assert all(r.niter == 7 and not r.converged for r in part) and ckpt.is_file()
    assert checkpoint_iteration(ckpt) == 7        # and written where maxiter stops it
    resumed = pcg_block(_batched(A), B, M, tol=1e-10, maxiter=1000, checkpoint=ckpt,
                        checkpoint_every=3)
    for a, b in zip(full, resumed):
        assert b.resumed_from == 7 and b.converged
        assert np.array_equal(a.x, b.x) and a.niter == b.niter
        assert [h["residual"] for h in a.history] == [h["residual"] for h in b.history]
    again = pcg_block(_batched(A), B, M, tol=1e-10, maxiter=1000, checkpoint=ckpt)
    assert all(np.array_equal(a.x, b.x) and a.niter == b.niter for a, b in zip(full, again))
    with pytest.raises(ValueError, match="another problem"):
        pcg_block(_batched(A), B * 2, M, tol=1e-10, checkpoint=ckpt)
    other = tmp_path / "batch.npz"
    pcg_batch(_batched(A), B, M, tol=1e-10, maxiter=3, checkpoint=other)
    assert checkpoint_iteration(other) == 3
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    assert checkpoint_iteration(tmp_path / "junk.npz") is None
    assert checkpoint_iteration(tmp_path / "absent.npz") is None
    with pytest.raises(InputFileError, match="not a PCG checkpoint"):
        pcg_block(_batched(A), B, M, tol=1e-10, checkpoint=other)


def test_orth_drops_dependent_directions():
    rng = np.random.default_rng(8)
    W = rng.normal(size=(4, 50))
    W[2] = 1e8 * W[0] - W[1]
    W[3] = 0.0
    P = orth(W)
    assert P.shape == (2, 50) and P.flags.c_contiguous
    assert np.allclose(P @ P.T, np.eye(2), atol=1e-14)
    assert np.allclose(W - (W @ P.T) @ P, 0, atol=1e-6)


@pytest.mark.parametrize("eps, rank", [(1.0, 3), (1e-3, 3), (1e-9, 3), (1e-12, 2)])
def test_orth_rank_threshold(eps, rank):
    """Well conditioned (Gram passes) or nearly dependent (Householder): orthonormal rows
    spanning W, a direction dropped only below 1e-10 of the largest singular value."""
    rng = np.random.default_rng(9)
    W = rng.normal(size=(3, 400))
    W[2] = W[0] + eps * W[2] / np.linalg.norm(W[2]) * np.linalg.norm(W[0])
    W *= np.array([1e-5, 1.0, 1e6])[:, None]              # the scale of a row is no matter
    P = orth(W)
    assert P.shape == (rank, 400) and P.flags.c_contiguous
    assert np.abs(P @ P.T - np.eye(rank)).max() < 1e-14
    Wn = W / np.linalg.norm(W, axis=1)[:, None]
    assert np.abs(Wn - (Wn @ P.T) @ P).max() < (1e-14 if rank == 3 else 1e-11)


def test_bad_input():
    A, M = _system(n=20)
    B = np.ones((2, 20))
    for tol in (0, -1e-3, float("nan")):
        with pytest.raises(ValueError, match="tol"):
            pcg_block(_batched(A), B, M, tol=tol)
    for maxiter in (0, 2.5, "10"):
        with pytest.raises(ValueError, match="maxiter"):
            pcg_block(_batched(A), B, M, maxiter=maxiter)
    with pytest.raises(ValueError, match="checkpoint_every"):
        pcg_block(_batched(A), B, M, checkpoint_every=0)
    with pytest.raises(ValueError, match="B: expected"):
        pcg_block(_batched(A), np.ones(20), M)
    with pytest.raises(ValueError, match="B: "):
        pcg_block(_batched(A), np.full((2, 20), np.nan), M)
