"""xi and xi': normalisation, Legendre conventions, exact positivity, parametrisations."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.special import gamma, lpmv

from gma import distribution as D

TOL = 1e-12


def random_fabric(rng, kmax=6, scale=0.3):
    a = {(k, m): scale * rng.normal() for k in range(2, kmax + 1, 2) for m in range(0, k + 1)}
    b = {(k, m): scale * rng.normal() for k in range(2, kmax + 1, 2) for m in range(1, k + 1)}
    return D.Fabric(a=a, b=b)


def monomial_integral(a, b, c):
    """int x^a y^b z^c dOmega over the unit sphere (classical Gamma-function formula)."""
    if a % 2 or b % 2 or c % 2:
        return 0.0
    return 2 * gamma((a + 1) / 2) * gamma((b + 1) / 2) * gamma((c + 1) / 2) / gamma(
        (a + b + c + 3) / 2)


def test_quadrature_exact_for_monomials():
    deg = 8
    for a in range(deg + 1):
        for b in range(deg + 1 - a):
            for c in range(deg + 1 - a - b):
                got = D.sphere_integral(lambda n: n[:, 0] ** a * n[:, 1] ** b * n[:, 2] ** c, deg)
                assert abs(got - monomial_integral(a, b, c)) < TOL, (a, b, c)


@pytest.mark.parametrize("seed", range(5))
def test_xi_normalised_for_any_coefficients(seed):
    fab = random_fabric(np.random.default_rng(seed))
    nodes, w = D.quadrature_for_degree(fab.kmax)
    assert abs(np.sum(w * D.xi_of_directions(nodes, fab)) - 1.0) < TOL
    # centrosymmetric: even k only
    assert np.allclose(D.xi_of_directions(nodes, fab), D.xi_of_directions(-nodes, fab))


def test_xi_angles_and_directions_agree():
    fab = random_fabric(np.random.default_rng(7), kmax=4)
    th = np.linspace(0.01, np.pi - 0.01, 7)[:, None]
    ph = np.linspace(-3.0, 3.0, 5)[None, :]
    n = np.stack(np.broadcast_arrays(np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph),
                                     np.cos(th)), axis=-1)
    assert np.allclose(D.xi(th, ph, fab), D.xi_of_directions(n, fab))
    assert np.allclose(D.xi_prime(th, ph, fab), D.xi(th, ph, fab))
    iso = D.xi(th, ph, None)
    assert np.allclose(iso, 1 / (4 * np.pi))


def test_associated_legendre_convention():
    """Ferrers' functions without Condon-Shortley phase; norm 2 (k+m)!/((2k+1)(k-m)!)."""
    x, wx = np.polynomial.legendre.leggauss(30)
    for k in range(0, 9):
        for m in range(0, k + 1):
            p = D.assoc_legendre(k, m, x)
            assert np.allclose(p, (-1) ** m * lpmv(m, k, x), atol=1e-9)
            norm = 2 * math.factorial(k + m) / ((2 * k + 1) * math.factorial(k - m))
            assert np.isclose(np.sum(wx * p * p), norm, rtol=1e-12)
    assert np.isclose(D.assoc_legendre(2, 1, 0.5), 3 * 0.5 * math.sqrt(0.75))


def test_fabric_validation_and_coercion():
    with pytest.raises(ValueError):
        D.Fabric(a={(3, 0): 1.0})
    with pytest.raises(ValueError):
        D.Fabric(b={(2, 0): 1.0})
    f = D.as_fabric({(2, 0): 0.1, (2, 1): 0.2, (2, -1): 0.3})
    assert f.a == {(2, 0): 0.1, (2, 1): 0.2} and f.b == {(2, 1): 0.3}
    assert not f.is_ti and D.Fabric.ti(0.1, 0.2, a60=0.3).is_ti
    assert D.Fabric.ti(0.1, 0.2, a60=0.3).a[(6, 0)] == 0.3


# ---------------------------------------------------------------- positivity
def grid_min(a20, a40, n=200001):
    x = np.linspace(-1.0, 1.0, n)
    p2 = 0.5 * (3 * x**2 - 1)
    p4 = (35 * x**4 - 30 * x**2 + 3) / 8
    return np.min(1 + a20 * p2 + a40 * p4)


def test_ti_min_is_exact():
    rng = np.random.default_rng(0)
    a = rng.uniform([-3, -3], [4, 3], size=(300, 2))
    x = np.linspace(-1.0, 1.0, 40001)[:, None]
    f = 1 + a[:, 0] * 0.5 * (3 * x**2 - 1) + a[:, 1] * (35 * x**4 - 30 * x**2 + 3) / 8
    g = f.min(axis=0)
    exact = D.ti_min(a[:, 0], a[:, 1])
    # a grid can only overestimate the minimum, by at most max|f''| h^2 / 8 < 1e-6 here
    assert np.all(exact <= g + 1e-12)
    assert np.all(g - exact < 1e-6)


def test_ti_min_p_and_bounds():
    assert D.ti_min_p(-1.0) == 0.0 and D.ti_min_p(2.0) == 0.0
    assert D.ti_min_p(-1.001) < 0 and D.ti_min_p(2.001) < 0
    assert D.A20P_BOUNDS == (-1.0, 2.0)
    for a in np.linspace(-1.5, 2.5, 41):
        assert np.isclose(D.ti_min_p(a), grid_min(a, 0.0, 20001), atol=1e-6)


def test_boundary_curve():
    pts = D.ti_boundary(400)
    mins = D.ti_min(pts[:, 0], pts[:, 1])
    assert np.max(np.abs(mins)) < 1e-12
    for a20, a40 in pts[::7]:
        assert D.ti_min(1.01 * a20, 1.01 * a40) < 0        # just outside: infeasible
        assert D.ti_min(0.99 * a20, 0.99 * a40) > 0        # just inside: feasible
    for point in (D.TI_CORNER, *D.TI_ARC_ENDS):
        assert abs(D.ti_min(*point)) < TOL
    # the paper's late-compaction values (-0.5, 2.0) are feasible, close to the arc
    assert 0 < D.ti_min(-0.5, 2.0) < 0.06


def test_margin_gradient_matches_finite_differences():
    rng = np.random.default_rng(1)
    h = 1e-6
    for a20, a40 in rng.uniform([-1, -1], [2, 1], size=(50, 2)):
        m, g = D.ti_positivity_margin(a20, a40)
        fd = np.array([(D.ti_min(a20 + h, a40) - D.ti_min(a20 - h, a40)) / (2 * h),
                       (D.ti_min(a20, a40 + h) - D.ti_min(a20, a40 - h)) / (2 * h)])
        # away from the tie of poles and equator the margin is differentiable
        if abs((1 - a20 / 2 + 3 * a40 / 8) - (1 + a20 + a40)) > 1e-3:
            assert np.allclose(g, fd, atol=1e-6)
        assert np.isclose(m, D.ti_min(a20, a40))


def test_free_parametrisations():
    rng = np.random.default_rng(2)
    for z in np.concatenate([rng.normal(size=(200, 2)) * 3, rng.normal(size=(20, 2)) * 1e3]):
        a = D.ti_fabric_from_free(z)
        # tanh(t) rounds to 1 for t > 19: then the point is on the boundary up to round-off
        assert D.ti_min(*a) >= -TOL
        ar = D.ti_fabric_from_free(z, kind="radial")
        assert D.ti_min(*ar) >= -TOL
    for z in rng.normal(size=(100, 2)):
        a = D.ti_fabric_from_free(z)
        assert np.allclose(D.ti_free_from_fabric(*a), z, atol=1e-10)
    assert D.ti_fabric_from_free([0.0, 0.0]) == (0.0, 0.0)
    # identity to first order at 0, identity inside for "radial", onto the boundary outside
    assert np.allclose(D.ti_fabric_from_free([1e-6, -2e-6]), [1e-6, -2e-6], rtol=1e-9)
    assert D.ti_fabric_from_free([0.3, 0.2], kind="radial") == (0.3, 0.2)
    assert abs(D.ti_min(*D.ti_fabric_from_free([-5.0, 20.0], kind="radial"))) < TOL
    for z in np.linspace(-30, 30, 61):
        a = D.a20p_from_free(z)
        assert -1.0 <= a <= 2.0
        if abs(z) < 15:
            assert -1.0 < a < 2.0 and np.isclose(D.free_from_a20p(a), z)
    assert D.a20p_from_free(10.0, kind="radial") == 2.0
    assert D.a20p_from_free(-10.0, kind="radial") == -1.0
    with pytest.raises(ValueError):
        D.ti_free_from_fabric(*D.TI_CORNER)


def test_feasible():
    assert D.is_feasible(0.0, 0.0, 0.0)
    assert D.is_feasible(-0.5, 2.0, 2.0)
    assert not D.is_feasible(-0.5, 2.0, 2.1)
    assert not D.is_feasible(3.0, 0.0, 0.0)


# ---------------------------------------------------------------- sampling
def test_sampling_recovers_coefficients():
    rng = np.random.default_rng(11)
    fab = D.Fabric(a={(2, 0): 0.4, (4, 0): -0.3, (2, 1): 0.15, (2, 2): 0.05},
                   b={(2, 1): -0.1, (4, 3): 0.01})
    n = D.sample_directions(fab, 60000, rng)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    est, err = D.estimate_fabric(n, kmax=4, ti=False)
    for key in [(2, 0), (4, 0), (2, 1), (2, 2), (4, 3), (4, 1)]:
        assert abs(est.a[key] - fab.a.get(key, 0.0)) < 5 * err[key], key
    for key in [(2, 1), (4, 3), (2, 2)]:
        assert abs(est.b[key] - fab.b.get(key, 0.0)) < 5 * err[(key[0], -key[1])], key


def test_sampling_refuses_negative_density():
    with pytest.raises(ValueError):
        D.sample_directions(D.Fabric.ti(3.0, 0.0), 10, np.random.default_rng(0))
