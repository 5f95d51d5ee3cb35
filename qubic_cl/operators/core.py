"""Minimal linear-operator algebra: shapes, transpose, scipy adapter."""
from __future__ import annotations

import numpy as np

__all__ = ["Operator"]


class Operator:
    """A linear operator y = H(x) with an exact transpose ``H.T``.

    Subclasses implement ``_apply(x)`` and ``_apply_transpose(y)`` on arrays of
    ``shapein`` / ``shapeout``; inputs are validated here before any kernel runs.
    """

    shapein: tuple
    shapeout: tuple
    dtype: np.dtype

    def __call__(self, x):
        return self._apply(self._check(x, self.shapein, "x"))

    def _check(self, x, shape, name):
        a = np.asarray(x)
        if a.shape != tuple(shape):
            raise ValueError(f"{name}: expected shape {tuple(shape)}, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{name}: contains NaN or inf")
        return a

    @property
    def T(self) -> Operator:
        return _Transpose(self)

    def aslinearoperator(self):
        """A ``scipy.sparse.linalg.LinearOperator`` on flattened vectors."""
        from scipy.sparse.linalg import LinearOperator
        nin, nout = int(np.prod(self.shapein)), int(np.prod(self.shapeout))
        return LinearOperator(
            (nout, nin), dtype=self.dtype,
            matvec=lambda v: self(np.reshape(v, self.shapein)).ravel(),
            rmatvec=lambda v: self.T(np.reshape(v, self.shapeout)).ravel())

    def __repr__(self):
        return f"{type(self).__name__}({self.shapein} -> {self.shapeout}, {self.dtype})"


class _Transpose(Operator):
    def __init__(self, op: Operator):
        self.op = op
        self.shapein, self.shapeout, self.dtype = op.shapeout, op.shapein, op.dtype

    def _apply(self, y):
        return self.op._apply_transpose(y)

    def _apply_transpose(self, x):
        return self.op._apply(x)

    @property
    def T(self):
        return self.op
