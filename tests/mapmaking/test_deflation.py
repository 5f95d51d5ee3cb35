"""Deflated PCG with recycled Ritz vectors: the Lanczos relations of the PCG, correctness
for any deflation space, fewer iterations with Ritz vectors, batched = single bit for bit,
checkpoints, files."""
import numpy as np
import pytest

from qubic_cl.io import InputFileError, save_npz
from qubic_cl.mapmaking.deflation import Deflation, KrylovRecorder
from qubic_cl.mapmaking.pcg import pcg
from qubic_cl.mapmaking.pcg_batch import pcg_batch

N = 300


@pytest.fixture(scope="module")
def system():
    """A badly scaled SPD matrix with 10 small eigenvalues, and its Jacobi preconditioner."""
    rng = np.random.default_rng(11)
    Q, _ = np.linalg.qr(rng.normal(size=(N, N)))
    lam = np.concatenate([np.geomspace(1e-3, 5e-2, 10), rng.uniform(0.5, 2.0, N - 10)])
    D = np.diag(rng.uniform(1.0, 10.0, N))
    A = D @ (Q * lam) @ Q.T @ D
    A = 0.5 * (A + A.T)
    minv = 1.0 / np.diag(A)
    return A, minv


def ops(A, minv, shape=(N,)):
    """A (single and batched: column for column the same arithmetic, as the OpenCL
    batched operator) and the Jacobi M, on vectors of ``shape``."""
    def apply_batch(X):
        return np.stack([A @ x.reshape(-1) for x in X]).reshape((len(X),) + shape)

    def apply(x):
        return apply_batch(x[None])[0]

    def precond(r):
        return (minv * r.reshape(-1)).reshape(shape)
    return apply, apply_batch, precond


def test_ritz_values_are_eigenvalues_of_MA(system):
    """The tridiagonal T built from the PCG's α, β has the extreme eigenvalues of M A: the
    smallest Ritz pairs converge to the true eigenpairs of the generalised problem."""
    A, minv = system
    apply, _, precond = ops(A, minv)
    rec = KrylovRecorder(150)
    pcg(apply, np.random.default_rng(0).normal(size=N), precond, tol=1e-12, maxiter=500,
        krylov=rec)
    theta, W = rec.ritz(5)
    lam = np.sort(np.linalg.eigvals(minv[:, None] * A).real)[:5]
    np.testing.assert_allclose(theta, lam, rtol=1e-8)
    for t, w in zip(theta, W):      # M A w = θ w
        assert np.linalg.norm(minv * (A @ w) - t * w) < 1e-6 * np.linalg.norm(w)


def test_deflated_solution_for_any_space(system):
    """Deflation changes the path, not the answer: random (non-eigen) vectors give the
    solution of A x = b to the tolerance."""
    A, minv = system
    apply, apply_batch, precond = ops(A, minv)
    rng = np.random.default_rng(1)
    b = rng.normal(size=N)
    defl = Deflation(rng.normal(size=(7, N)), apply_batch)
    res = pcg(apply, b, precond, tol=1e-10, maxiter=1000, deflation=defl)
    assert res.converged
    x = np.linalg.solve(A, b)
    assert np.linalg.norm(res.x - x) < 1e-8 * np.linalg.norm(x)
    assert np.linalg.norm(A @ res.x - b) < 1e-9 * np.linalg.norm(b)


def test_ritz_deflation_cuts_iterations(system):
    """Ritz vectors of a first solve deflate the small eigenvalues for a new right-hand
    side: far fewer iterations to the same tolerance, the same solution."""
    A, minv = system
    apply, apply_batch, precond = ops(A, minv)
    rng = np.random.default_rng(2)
    rec = KrylovRecorder(100)
    pcg(apply, rng.normal(size=N), precond, tol=1e-10, maxiter=1000, krylov=rec)
    _, W = rec.ritz(10)
    defl = Deflation(W, apply_batch)
    b = rng.normal(size=N)
    plain = pcg(apply, b, precond, tol=1e-10, maxiter=1000)
    deflated = pcg(apply, b, precond, tol=1e-10, maxiter=1000, deflation=defl)
    assert deflated.converged and plain.converged
    assert deflated.niter < 0.6 * plain.niter, (plain.niter, deflated.niter)
    assert np.linalg.norm(deflated.x - plain.x) < 1e-8 * np.linalg.norm(plain.x)


def test_rank_deficient_space_is_reduced(system):
    """Repeated and zero vectors are dropped from W (Wᵀ A W would be singular)."""
    A, minv = system
    _, apply_batch, _ = ops(A, minv)
    w = np.random.default_rng(3).normal(size=(2, N))
    defl = Deflation(np.concatenate([w, w, 2 * w[:1], np.zeros((1, N))]), apply_batch)
    assert defl.k == 2
    with pytest.raises(ValueError, match="W: expected"):
        Deflation(np.zeros(N), apply_batch)
    with pytest.raises(ValueError, match="finite"):
        Deflation(np.full((1, N), np.nan), apply_batch)


def test_batch_equals_single_bit_for_bit(system):
    """pcg_batch with a deflation space gives each system's deflated pcg bit for bit."""
    A, minv = system
    shape = (3, N // 3)
    apply, apply_batch, precond = ops(A, minv, shape)
    rng = np.random.default_rng(4)
    defl = Deflation(rng.normal(size=(5,) + shape), apply_batch)
    B = rng.normal(size=(3,) + shape)
    B[2] *= 1e-3
    batch = pcg_batch(apply_batch, B, precond, tol=1e-9, maxiter=400, deflation=defl)
    for b, rb in zip(B, batch):
        single = pcg(apply, b, precond, tol=1e-9, maxiter=400, deflation=defl)
        assert rb.niter == single.niter
        np.testing.assert_array_equal(rb.x, single.x)


def test_checkpoint_records_the_deflation(system, tmp_path):
    """A resumed deflated solve equals the uninterrupted one bit for bit; resuming with
    another deflation space (or none) is refused; an older checkpoint without the record
    counts as made without deflation."""
    A, minv = system
    apply, apply_batch, precond = ops(A, minv)
    rng = np.random.default_rng(5)
    b = rng.normal(size=N)
    defl = Deflation(rng.normal(size=(4, N)), apply_batch)
    full = pcg(apply, b, precond, tol=1e-10, maxiter=1000, deflation=defl)
    ck = tmp_path / "state.npz"
    part = pcg(apply, b, precond, tol=1e-10, maxiter=7, deflation=defl, checkpoint=ck,
               checkpoint_every=3)
    assert part.niter == 7
    with pytest.raises(ValueError, match="another deflation"):
        pcg(apply, b, precond, tol=1e-10, maxiter=1000, checkpoint=ck)
    other = Deflation(rng.normal(size=(4, N)), apply_batch)
    with pytest.raises(ValueError, match="another deflation"):
        pcg(apply, b, precond, tol=1e-10, maxiter=1000, deflation=other, checkpoint=ck)
    resumed = pcg(apply, b, precond, tol=1e-10, maxiter=1000, deflation=defl,
                  checkpoint=ck)
    assert resumed.resumed_from == 7 and resumed.niter == full.niter
    np.testing.assert_array_equal(resumed.x, full.x)
    # batched checkpoints too
    ckb = tmp_path / "batch.npz"
    pcg_batch(apply_batch, b[None], precond, tol=1e-10, maxiter=5, deflation=defl,
              checkpoint=ckb)
    with pytest.raises(ValueError, match="another deflation"):
        pcg_batch(apply_batch, b[None], precond, tol=1e-10, maxiter=50, checkpoint=ckb)
    # an old checkpoint (no 'deflation' array) resumes a solve without deflation
    old = tmp_path / "old.npz"
    pcg(apply, b, precond, tol=1e-10, maxiter=4, checkpoint=old)
    with np.load(old) as f:
        arrays = {k: f[k] for k in f.files if k != "deflation"}
    save_npz(old, **arrays)
    plain = pcg(apply, b, precond, tol=1e-10, maxiter=1000)
    again = pcg(apply, b, precond, tol=1e-10, maxiter=1000, checkpoint=old)
    np.testing.assert_array_equal(again.x, plain.x)


def test_save_load(system, tmp_path):
    A, minv = system
    _, apply_batch, _ = ops(A, minv)
    defl = Deflation(np.random.default_rng(6).normal(size=(3, N)), apply_batch)
    path = tmp_path / "deflation.npz"
    defl.save(path)
    back = Deflation.load(path, shape=(N,))
    assert back.fingerprint == defl.fingerprint
    np.testing.assert_array_equal(back.E, defl.E)
    with pytest.raises(InputFileError, match="deflation vectors of shape"):
        Deflation.load(path, shape=(N + 1,))
    save_npz(path, W=np.ones((1, N)))
    with pytest.raises(InputFileError, match="not a deflation space"):
        Deflation.load(path)
    path.write_bytes(b"garbage")
    with pytest.raises(InputFileError):
        Deflation.load(path)


def test_recorder_validation():
    with pytest.raises(ValueError, match="size"):
        KrylovRecorder(1)
    rec = KrylovRecorder(4)
    with pytest.raises(ValueError, match="fewer than 2"):
        rec.ritz(1)
    rec.direction(np.ones(3), 1.0)
    rec.coefficients(1.0, 0.5)
    rec.direction(np.ones(3), 0.5)
    rec.coefficients(1.0, None)
    with pytest.raises(ValueError, match="nvec"):
        rec.ritz(3)


def test_batch_records_its_first_system(system):
    """pcg_batch's Krylov record of system 0 is the one pcg makes of it; a resumed solve
    records nothing (its first iterations are missing)."""
    A, minv = system
    apply, apply_batch, precond = ops(A, minv)
    B = np.random.default_rng(7).normal(size=(2, N))
    r1, r2 = KrylovRecorder(40), KrylovRecorder(40)
    pcg(apply, B[0], precond, tol=1e-9, maxiter=300, krylov=r1)
    pcg_batch(apply_batch, B, precond, tol=1e-9, maxiter=300, krylov=r2)
    np.testing.assert_array_equal(r1.tridiagonal(), r2.tridiagonal())
    np.testing.assert_array_equal(np.stack(r1.vectors), np.stack(r2.vectors))


def test_resumed_solve_records_nothing(system, tmp_path):
    A, minv = system
    apply, apply_batch, precond = ops(A, minv)
    b = np.random.default_rng(8).normal(size=N)
    ck = tmp_path / "c.npz"
    pcg(apply, b, precond, tol=1e-9, maxiter=5, checkpoint=ck)
    rec = KrylovRecorder(40)
    pcg(apply, b, precond, tol=1e-9, maxiter=300, checkpoint=ck, krylov=rec)
    assert rec.resumed and not rec.vectors
    from qubic_cl.mapmaking.deflation import Recycler
    assert Recycler(4).build(rec, apply_batch) is None


def test_recycler_builds_saves_and_loads(system, tmp_path):
    """The recycler builds the space from a recorded solve, writes it, and a new recycler
    on the same file loads the same space (the resumed Monte-Carlo)."""
    from qubic_cl.mapmaking.deflation import Recycler
    A, minv = system
    apply, apply_batch, precond = ops(A, minv)
    path = tmp_path / "deflation.npz"
    rc = Recycler(8, path, harvest=60, chunk=3)
    assert rc.get((N,)) is None
    rec = rc.recorder()
    pcg(apply, np.random.default_rng(9).normal(size=N), precond, tol=1e-9, maxiter=300,
        krylov=rec)
    space = rc.build(rec, apply_batch)
    assert space.k == 8 and path.is_file()
    again = Recycler(8, path).get((N,))
    assert again.fingerprint == space.fingerprint
    with pytest.raises(InputFileError):
        Recycler(8, path).get((N + 3,))
    with pytest.raises(ValueError, match="harvest"):
        Recycler(8, harvest=4)
