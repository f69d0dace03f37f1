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


ORDERINGS = ("amd", "nested-dissection")


def nested_dissection(A, points, block: int = 3, leaf: int = 8) -> np.ndarray:
    """A fill-reducing elimination order of the dofs of the symmetric sparse A whose dofs come
    in blocks of ``block``, block b at points[b] (3,): the blocks are halved by the median of
    their widest coordinate, the blocks of the first half coupled to the second become the
    separator, ordered after both halves, recursively down to ``leaf`` blocks.

    Why: CHOLMOD as cvxopt bundles it orders by AMD alone (no METIS). On the Hessian of the
    paper's packing in a periodic cell this order halves the factorisation, and between walls
    it leaves a fifth less fill (benchmarks/bench_ordering.py). CHOLMOD still compares it with
    AMD and keeps the one with less fill: on regular grids and at 1,000 spheres that is AMD."""
    A = sp.csr_matrix(A)
    nb = A.shape[0] // block
    points = np.asarray(points, dtype=float)
    if A.shape[0] != nb * block or len(points) != nb:
        raise ValueError(f"nested_dissection: {A.shape[0]} dofs are not blocks of {block} at "
                         f"the {len(points)} points given")
    coo = A.tocoo()
    graph = sp.csr_matrix((np.ones(coo.nnz), (coo.row // block, coo.col // block)),
                          shape=(nb, nb))
    order: list[np.ndarray] = []

    def split(idx):
        if len(idx) <= leaf:
            order.append(idx)
            return
        p = points[idx]
        axis = int(np.argmax(p.max(axis=0) - p.min(axis=0)))
        idx = idx[np.argsort(p[:, axis], kind="stable")]
        first, second = idx[:len(idx) // 2], idx[len(idx) // 2:]
        touches = np.asarray(graph[first][:, second].sum(axis=1)).ravel() != 0
        split(first[~touches])
        split(second)
        order.append(first[touches])

    split(np.arange(nb))
    blocks = np.concatenate(order)
    return (block * blocks[:, None] + np.arange(block)).ravel()


def elimination_order(ordering: str, A, points, block: int = 3):
    """The order ``ordering`` (ORDERINGS) asks of factor_symmetric for A whose dof blocks sit at
    points: nested_dissection's, or None for AMD (CHOLMOD's own) and for an empty A."""
    if ordering not in ORDERINGS:
        raise ValueError(f"ordering {ordering!r} is not one of {list(ORDERINGS)}")
    if ordering == "amd" or A.shape[0] == 0:
        return None
    return nested_dissection(A, points, block=block)


def factor_symmetric(A, need_indefinite: bool = True, backend: str | None = None,
                     order=None) -> Factorization | None:
    """Factor the symmetric sparse matrix A (see the module docstring).  ``order``: an
    elimination order of its dofs (e.g. :func:`nested_dissection`'s) for the Cholesky, which
    CHOLMOD keeps where it fills less than AMD; None: AMD."""
    backend = default_backend() if backend is None else backend
    if backend not in BACKENDS:
        raise ValueError(f"factor_symmetric: backend {backend!r}; use one of {BACKENDS}")
    if backend == "cholmod":
        if not HAVE_CHOLMOD:
            raise ValueError("factor_symmetric: backend 'cholmod' needs cvxopt (pip install "
                             "cvxopt, pinned in pyproject.toml)")
        f = _cholesky(A, None if order is None or A.shape[0] == 0 else order)
        if f is not None or not need_indefinite:
            return f
    return _superlu(A)


def _cholesky(A, perm=None) -> Factorization | None:
    n = A.shape[0]
    if n == 0:
        return Factorization(lambda b: np.array(b, dtype=float), 0, np.inf, "cholmod", lambda: 0)
    L = sp.tril(A, format="coo")
    M = _cvx_spmatrix(_cvx_matrix(L.data.astype(float)), _cvx_matrix(L.row.astype(np.int64)),
                      _cvx_matrix(L.col.astype(np.int64)), size=(n, n))
    try:
        F = (_cholmod.symbolic(M, uplo="L") if perm is None
             else _cholmod.symbolic(M, uplo="L", p=_cvx_matrix(np.asarray(perm, np.int64))))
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
