"""Sparse symmetric factorisations for the minimiser and the tangent: one place, two backends.

``factor_symmetric(A, need_indefinite=True) -> Factorization | None``

* 'cholmod' (CHOLMOD's supernodal Cholesky, through cvxopt): the fast path
  for the positive definite matrices Newton steps and tangents are made of.
  At the paper scale (22,000 dofs, 560,000 Hessian entries) one factorisation
  takes 0.3 s against SuperLU's 2.1 s (benchmarks/bench_pma.py prints both).
  A Cholesky that breaks down proves the matrix is not positive definite; it
  gives no inertia and nothing to solve with.
* 'superlu' (scipy's splu, symmetric minimum-degree ordering, diagonal pivots,
  so U's diagonal carries the signs of the inertia): used where the matrix is
  not positive definite and the caller still needs a solve or the count of
  negative pivots (``need_indefinite``), and wherever cvxopt is missing.

``Factorization``: ``solve(b)`` for (n,) or (n, k) right-hand sides,
``negative`` (negative pivots; 0 for a successful Cholesky; -1 unknown),
``min_pivot_ratio`` (smallest over largest pivot magnitude, the pivots of a
Cholesky being the squares of L's diagonal), ``backend``, ``nnz()`` (entries
of the factor, L and U for SuperLU; computed when asked).  ``None`` means not usable: exactly singular, or not positive
definite with ``need_indefinite=False``.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spl

try:  # cvxopt bundles SuiteSparse's CHOLMOD; without it SuperLU does everything
    from cvxopt import cholmod as _cholmod
    from cvxopt import matrix as _cvx_matrix
    from cvxopt import spmatrix as _cvx_spmatrix
    _cholmod.options["supernodal"] = 2      # supernodal LL^T: fast, and diag() works
    _cholmod.options["print"] = 0
    HAVE_CHOLMOD = True
except ImportError:      # pragma: no cover - the venv pins cvxopt
    HAVE_CHOLMOD = False

BACKENDS = ("cholmod", "superlu")


@dataclass
class Factorization:
    """A factorisation of a symmetric matrix (see the module docstring)."""

    solve: Callable[[np.ndarray], np.ndarray]
    negative: int
    min_pivot_ratio: float
    backend: str
    nnz: Callable[[], int]

    @property
    def positive_definite(self) -> bool:
        return self.negative == 0 and self.min_pivot_ratio > 1e-14


def default_backend() -> str:
    return "cholmod" if HAVE_CHOLMOD else "superlu"


def factor_symmetric(A, need_indefinite: bool = True, backend: str | None = None
                     ) -> Factorization | None:
    """Factor the symmetric sparse matrix A (see the module docstring)."""
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise ValueError(f"factor_symmetric: backend {backend!r}; use one of {BACKENDS}")
    if backend == "cholmod":
        if not HAVE_CHOLMOD:
            raise ValueError("factor_symmetric: backend 'cholmod' needs cvxopt (pip install "
                             "cvxopt, pinned in pyproject.toml)")
        f = _cholesky(A)
        if f is not None or not need_indefinite:
            return f
    return _superlu(A)


def _cholesky(A) -> Factorization | None:
    n = A.shape[0]
    if n == 0:
        return Factorization(lambda b: np.array(b, dtype=float), 0, np.inf, "cholmod", lambda: 0)
    L = sp.tril(A, format="coo")
    M = _cvx_spmatrix(_cvx_matrix(L.data.astype(float)), _cvx_matrix(L.row.astype(np.int64)),
                      _cvx_matrix(L.col.astype(np.int64)), size=(n, n))
    try:
        F = _cholmod.symbolic(M, uplo="L")
        _cholmod.numeric(M, F)
    except ArithmeticError:
        return None
    d = np.array(_cholmod.diag(F)).ravel()  # diag(L); the pivots are its squares
    piv = d * d
    pmax = float(np.max(piv, initial=0.0))
    ratio = float(np.min(piv, initial=np.inf) / pmax) if pmax > 0 else 0.0

    def solve(b):
        b = np.asarray(b, dtype=float)
        B = _cvx_matrix(np.array(b.reshape(n, -1), order="F"))
        _cholmod.solve(F, B)
        out = np.array(B)
        return out.ravel() if b.ndim == 1 else out

    return Factorization(solve, 0, ratio, "cholmod", lambda: len(_cholmod.getfactor(F).V))


def _superlu(A) -> Factorization | None:
    try:
        lu = spl.splu(sp.csc_matrix(A), permc_spec="MMD_AT_PLUS_A", diag_pivot_thresh=0.0,
                       options=dict(SymmetricMode=True))
    except RuntimeError:        # exactly singular: a zero mode without a shift
        return None
    piv = lu.U.diagonal()
    symmetric = bool(np.array_equal(lu.perm_r, lu.perm_c))
    negative = int(np.sum(piv < 0)) if symmetric else -1
    pmax = float(np.max(np.abs(piv), initial=0.0))
    ratio = float(np.min(np.abs(piv), initial=np.inf) / pmax) if pmax > 0 else 0.0
    nnz = int(lu.L.nnz + lu.U.nnz)
    return Factorization(lu.solve, negative, ratio, "superlu", lambda: nnz)
