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
