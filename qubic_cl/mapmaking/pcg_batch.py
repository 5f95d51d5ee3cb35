"""Preconditioned conjugate gradient for k systems A xᵢ = bᵢ with the same A, solved
together (e.g. noise realisations of one Monte-Carlo).

Each system follows exactly the iteration of :func:`~qubic_cl.mapmaking.pcg.pcg` with
its own α, β, δ, residual and stopping test; one batched application of A per
iteration serves every system not yet converged, and a converged system stops changing.
With an ``A_batch`` whose columns equal single applications of A bit for bit (the
batched OpenCL operator), the k solutions are the k single-PCG solutions bit for bit.

Checkpoints: with ``checkpoint=path`` the state of every system (x, r, d, δ, iteration,
converged, histories) and a fingerprint of B are written atomically every
``checkpoint_every`` iterations and at the end; the same call resumes from them, bit for
bit.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..io import InputFileError, save_npz
from .heartbeat import resumed_at
from .pcg import PCGResult, load_checkpoint, pack_histories, rhs_fingerprint, unpack_histories

__all__ = ["pcg_batch"]

_STATE = ("x", "r", "d", "delta", "iteration", "converged", "fingerprint", "h_iter",
          "h_res", "h_time", "h_len")
_RESTART = "delete it to restart the PCG from the beginning"


def _load(path: Path, B: np.ndarray, deflation: str) -> dict:
    state = load_checkpoint(path, _STATE)
    if str(state["fingerprint"]) != rhs_fingerprint(B):
        raise ValueError(f"checkpoint: {path} belongs to another problem (its right-hand "
                         "sides differ); delete it or choose another path")
    if str(state["deflation"]) != deflation:
        raise ValueError(f"checkpoint: {path} was made with another deflation space; "
                         "delete it or choose another path")
    k = B.shape[0]
    for name in ("x", "r", "d"):
        if state[name].shape != B.shape:
            raise InputFileError(f"checkpoint: {path} is damaged ('{name}' has shape "
                                 f"{state[name].shape}, expected {B.shape}); {_RESTART}")
    for name in ("delta", "iteration", "converged", "h_len"):
        if state[name].shape != (k,):
            raise InputFileError(f"checkpoint: {path} is damaged ('{name}' has shape "
                                 f"{state[name].shape}, expected ({k},)); {_RESTART}")
    return state


def pcg_batch(A_batch, B, M=None, tol: float = 1e-8, maxiter: int = 300,
              checkpoint=None, checkpoint_every: int = 10, progress=None,
              deflation=None, krylov=None) -> list:
    """Solve A xᵢ = bᵢ, i = 0..k-1, together.

    Parameters
    ----------
    A_batch : callable X (m, ...) -> (m, ...), A applied to each of m stacked vectors
        (m ≤ k: only the systems not yet converged are passed).
    B : (k, ...) right-hand sides, float64. M : callable r -> M r of ONE vector (applied
        to each system), None for the identity.
    tol, maxiter, checkpoint, checkpoint_every, progress, deflation : as :func:`pcg`
        (``progress`` advances once per batched iteration; one deflation space serves
        every system); krylov : as :func:`pcg`, recording the first system's solve.

    Returns the list of k :class:`PCGResult`, each as :func:`pcg` would return it.
    """
    if not tol > 0:
        raise ValueError(f"tol: must be > 0 (got {tol})")
    if not (isinstance(maxiter, (int, np.integer)) and maxiter >= 1):
        raise ValueError(f"maxiter: must be an integer >= 1 (got {maxiter})")
    B = np.asarray(B, np.float64)
    if B.ndim < 2 or B.shape[0] < 1:
        raise ValueError(f"B: expected (k, ...) right-hand sides (got shape {B.shape})")
    k = B.shape[0]
    M = M if M is not None else (lambda r: r)
    bnorm = np.array([np.linalg.norm(b) for b in B])
    ckpt = Path(checkpoint) if checkpoint else None
    dfp = deflation.fingerprint if deflation is not None else ""
    histories = [[] for _ in range(k)]
    start = np.zeros(k, int)
    t_offset = 0.0
    if ckpt is not None and ckpt.is_file():
        s = _load(ckpt, B, dfp)
        X, R, D = s["x"].copy(), s["r"].copy(), s["d"].copy()
        delta, iters = s["delta"].astype(float), s["iteration"].astype(int)
        done = s["converged"].astype(bool)
        histories, t_offset = unpack_histories(s)
        start = iters.copy()
        if krylov is not None:          # the Lanczos sequence must start at iteration 0
            krylov.resumed, krylov = True, None
    else:
        X, R = np.zeros_like(B), B.copy()
        D = np.zeros_like(B)
        delta = np.zeros(k)
        iters = np.zeros(k, int)
        done = bnorm == 0                      # as pcg: x = 0 solves these
        if deflation is not None:
            for i in np.flatnonzero(~done):
                X[i], R[i] = deflation.start(X[i], R[i])
        for i in np.flatnonzero(~done):
            done[i] = np.linalg.norm(R[i]) / bnorm[i] < tol
        for i in np.flatnonzero(~done):
            D[i] = M(R[i])
            delta[i] = float(np.vdot(R[i], D[i]))
            if krylov is not None and i == 0:
                krylov.direction(D[i], delta[i])
            if deflation is not None:
                D[i] = deflation.project(D[i])

    def save():
        if ckpt is None:
            return
        save_npz(ckpt, x=X, r=R, d=D, delta=delta, iteration=iters, converged=done,
                 deflation=np.array(dfp), fingerprint=np.array(rhs_fingerprint(B)),
                 **pack_histories(histories))

    t0 = time.perf_counter() - t_offset
    nbatch = 0
    resumed_at(progress, int(iters.max()) if len(iters) else 0)
    while True:
        active = np.flatnonzero(~done & (iters < maxiter))
        if active.size == 0:
            break
        Q = A_batch(D[active])
        now = time.perf_counter() - t0
        for q, i in zip(Q, active):
            alpha = delta[i] / float(np.vdot(D[i], q))
            X[i] += alpha * D[i]
            R[i] -= alpha * q
            if deflation is not None:      # as pcg: the rounding drift of Wᵀ r
                X[i], R[i] = deflation.start(X[i], R[i])
            iters[i] += 1
            err = float(np.linalg.norm(R[i]) / bnorm[i])
            histories[i].append(dict(iteration=int(iters[i]), residual=err, time=now))
            if err < tol:
                done[i] = True
                if krylov is not None and i == 0:
                    krylov.coefficients(alpha, None)
                continue
            s = M(R[i])
            delta_new = float(np.vdot(R[i], s))
            if krylov is not None and i == 0:
                krylov.coefficients(alpha, delta_new / delta[i])
                krylov.direction(s, delta_new)
            if deflation is not None:
                s = deflation.project(s)
            D[i] = s + (delta_new / delta[i]) * D[i]
            delta[i] = delta_new
        nbatch += 1
        if progress is not None:
            progress.update(1)
            worst = max(h[-1]["residual"] for h in histories if h)
            progress.set_postfix(active=int(active.size), residual=f"{worst:.2e}")
        if ckpt is not None and nbatch % checkpoint_every == 0:
            save()
    save()
    return [PCGResult(X[i], bool(done[i]), int(iters[i]), histories[i], int(start[i]))
            for i in range(k)]
