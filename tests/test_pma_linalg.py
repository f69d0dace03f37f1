"""gma.pma.linalg: both factorisation backends solve alike and tell what they know of the inertia."""
import numpy as np
import pytest
import scipy.sparse as sp

from gma.pma import linalg


def spd(n, seed=0, shift=1.0):
    A = sp.random(n, n, density=0.05, random_state=seed)
    return (A @ A.T + shift * sp.eye(n)).tocsc()


@pytest.mark.parametrize("backend", linalg.BACKENDS)
def test_solves_spd_with_one_and_many_right_hand_sides(backend):
    A = spd(300)
    rng = np.random.default_rng(1)
    b = rng.normal(size=300)
    B = rng.normal(size=(300, 6))
    f = linalg.factor_symmetric(A, backend=backend)
    assert f.backend == backend and f.positive_definite and f.negative == 0
    assert np.allclose(A @ f.solve(b), b, rtol=0, atol=1e-10)
    X = f.solve(B)
    assert X.shape == (300, 6) and np.allclose(A @ X, B, rtol=0, atol=1e-10)
    assert f.nnz() >= 300


def test_backends_agree_on_the_pivot_ratio_and_the_solution():
    A = spd(200, seed=3, shift=1e-3)
    b = np.ones(200)
    ch = linalg.factor_symmetric(A, backend="cholmod")
    lu = linalg.factor_symmetric(A, backend="superlu")
    assert np.allclose(ch.solve(b), lu.solve(b), rtol=1e-9)
    # the ratio depends on the ordering, but both bound the condition number from below
    w = np.linalg.eigvalsh(A.toarray())
    assert ch.min_pivot_ratio >= 0.5 * w[0] / w[-1]
    assert lu.min_pivot_ratio >= 0.5 * w[0] / w[-1]


def test_indefinite_matrix_gives_inertia_or_nothing_as_asked():
    d = np.array([3.0, -1.0, 2.0, -4.0, 5.0])
    A = sp.diags(d).tocsc()
    assert linalg.factor_symmetric(A, need_indefinite=False, backend="cholmod") is None
    f = linalg.factor_symmetric(A, backend="cholmod")       # falls back to SuperLU
    assert f.backend == "superlu" and f.negative == 2 and not f.positive_definite
    assert np.allclose(f.solve(np.ones(5)), 1.0 / d)


def test_singular_matrix_is_none_and_empty_matrix_solves():
    A = sp.diags([1.0, 0.0, 2.0]).tocsc()
    assert linalg.factor_symmetric(A) is None
    f = linalg.factor_symmetric(sp.csc_matrix((0, 0)))
    assert f.positive_definite and f.solve(np.zeros(0)).shape == (0,)


def test_unknown_backend_is_named():
    with pytest.raises(ValueError, match="backend 'mumps'"):
        linalg.factor_symmetric(spd(10), backend="mumps")


def _grid_laplacian(m: int):
    """The periodic 3D grid Laplacian of m^3 nodes, each node a block of three dofs, shifted
    to positive definite, and the node positions."""
    idx = np.arange(m ** 3).reshape(m, m, m)
    r = np.concatenate([idx.ravel()] * 3)
    c = np.concatenate([np.roll(idx, -1, axis=a).ravel() for a in range(3)])
    n = m ** 3
    adj = sp.coo_matrix((np.ones(len(r)), (r, c)), shape=(n, n))
    adj = adj + adj.T
    L = sp.diags(np.asarray(adj.sum(axis=1)).ravel() + 0.1) - adj
    A = sp.kron(L, np.eye(3), format="csc")
    pts = np.stack(np.unravel_index(np.arange(n), (m, m, m)), axis=1).astype(float)
    return A, pts


def test_nested_dissection_orders_whole_blocks_separators_last():
    A, pts = _grid_laplacian(10)
    perm = linalg.nested_dissection(A, pts, leaf=8)
    assert sorted(perm.tolist()) == list(range(A.shape[0]))
    blocks = perm.reshape(-1, 3)
    assert np.array_equal(blocks % 3, np.tile(np.arange(3), (len(pts), 1)))
    # the last blocks are the first separator: the plane of the first half touching the second
    # (x = 4 at the median cut, x = 0 across the periodic face)
    order = blocks[:, 0] // 3
    last = pts[order[-200:], 0]
    assert set(np.unique(last).tolist()) <= {0.0, 4.0}
    with pytest.raises(ValueError, match="blocks of 3"):
        linalg.nested_dissection(A[:-1, :-1], pts)


def test_an_ordered_factorisation_solves_as_the_amd_one():
    pytest.importorskip("cvxopt")
    from cvxopt import cholmod
    A, pts = _grid_laplacian(8)
    b = np.random.default_rng(3).standard_normal(A.shape[0])
    x_amd = linalg.factor_symmetric(A).solve(b)
    cholmod.options["nmethods"] = 1      # the given order only, not AMD's if it fills less
    try:
        f = linalg.factor_symmetric(A, order=linalg.nested_dissection(A, pts))
    finally:
        del cholmod.options["nmethods"]
    x_nd = f.solve(b)
    assert np.allclose(A @ x_nd, b, rtol=0, atol=1e-10 * np.abs(b).max())
    assert np.allclose(x_nd, x_amd, rtol=1e-10, atol=1e-12)
