"""GMA static-constraint model: closed form, quadrature of the integral form, summation form."""
from __future__ import annotations

import numpy as np
import pytest

from gma import distribution as D
from gma import model as M
from gma import tensors as T
from gma.micro import synthetic_contacts

# Closed form vs exact quadrature: both are exact up to round-off of O(10) operations.
TOL_EXACT = 1e-10
# Summation form of 1e5 contacts drawn from the distributions vs the integral form:
# max |dS| / max |S| had mean 0.33 % and std 0.13 % over 20 seeds (max 0.65 %).
TOL_SAMPLED = 0.015
N_SAMPLED = 100_000


def random_feasible(rng, n):
    """n TIParams with (a20, a40) uniform in the feasible region, a20p uniform in [-1, 2],
    Kn log-uniform in [1e6, 1e10] Pa and Ks/Kn log-uniform in [1e-4, 1e2]."""
    out = []
    while len(out) < n:
        a20, a40 = rng.uniform([-10 / 7, -12 / 7], [20 / 7, 8 / 7])
        if D.ti_min(a20, a40) < 0:
            continue
        kn = 10 ** rng.uniform(6, 10)
        out.append(M.TIParams(kn, kn * 10 ** rng.uniform(-4, 2), a20, a40,
                              rng.uniform(-1.0, 2.0)))
    return out


def rel_err(a, b):
    return np.max(np.abs(a - b)) / np.max(np.abs(b))


BOUNDARY_FABRICS = [D.TI_CORNER, *D.TI_ARC_ENDS, (-0.5, 2.0), tuple(D.ti_boundary(40)[10]),
                    tuple(D.ti_boundary(40)[30])]


# ---------------------------------------------------------------- closed vs integral
def test_closed_form_equals_quadrature_at_200_random_points():
    for p in random_feasible(np.random.default_rng(0), 200):
        sc, sq = M.compliance(p, "closed"), M.compliance(p, "quadrature")
        assert rel_err(sc, sq) < TOL_EXACT, p
        # structure: TI with S66 = 2 (S11 - S12), fully symmetric
        assert T.ti_projection(sc, kind="compliance").defect < 1e-14
        assert np.array_equal(sc, sc.T)
        cc, cq = M.stiffness(p, "closed"), M.stiffness(p, "quadrature")
        assert rel_err(cc, cq) < TOL_EXACT, p


def test_fabric_tensor_eq_nij_trans():
    for a20p in np.linspace(-1, 2, 7):
        n_closed = M.fabric_tensor_ti(a20p, l2rho_c=3.0)
        # higher even terms of xi' do not enter N (orthogonal to degree <= 2)
        n_quad = M.fabric_tensor(D.Fabric.ti(a20p, 0.7, a60=-0.2), l2rho_c=3.0)
        assert np.allclose(n_closed, n_quad, atol=1e-14)
        assert np.isclose(np.trace(n_closed), 3.0)


def test_compliance_ignores_higher_terms():
    """S depends only on a20, a40 of xi and a'20 of xi' (integrand of degree 4 in n)."""
    p = M.TIParams(1e8, 2e7, 0.3, -0.4, 0.5)
    s = M.compliance_general(D.Fabric.ti(0.3, -0.4, a60=0.1, a80=-0.05),
                             D.Fabric.ti(0.5, 0.2), p.Kn, p.Ks)
    assert rel_err(s, M.compliance(p)) < TOL_EXACT


def test_quadrature_rule_is_exact():
    fab = D.Fabric(a={(2, 0): 0.1, (2, 1): 0.05, (4, 3): 0.01}, b={(4, 2): -0.02})
    fab_p = D.Fabric(a={(2, 2): 0.1}, b={(2, 1): 0.05})
    s_default = M.compliance_general(fab, fab_p, 1.0, 0.3)
    s_fine = M.compliance_general(fab, fab_p, 1.0, 0.3, n_theta=20, n_phi=41)
    assert rel_err(s_default, s_fine) < 1e-13


# ---------------------------------------------------------------- the printed formula
def printed_minus_integral_s44(p):
    """What the paper's printed S44 adds: it has 45 (5 - 20c - c^2) where the integral
    gives 45 a20 (5 - 20c - c^2) in the 1/Ks term."""
    a, c = p.a20, p.a20p
    return 225 * (a - 1) * (c * c + 20 * c - 5) / (7 * p.Ks * (c - 5) ** 2 * (2 * c + 5) ** 2)


@pytest.mark.parametrize("p", [M.TIParams(1.0, 0.1, -0.5, 2.0, 0.5),
                               M.TIParams(3e8, 1e7, 0.2, 0.3, 1.2),
                               M.TIParams(1.0, 1.0, 0.0, 0.0, 0.0)])
def test_paper_printed_formula_differs_in_s44_only(p):
    printed, derived = M.compliance_paper_printed(p), M.compliance(p)
    diff = printed - derived
    mask = np.ones((6, 6), bool)
    mask[3, 3] = mask[4, 4] = False
    assert np.max(np.abs(diff[mask])) <= 1e-14 * np.max(np.abs(derived))
    assert np.isclose(diff[3, 3], printed_minus_integral_s44(p), rtol=1e-12)
    assert diff[4, 4] == diff[3, 3]
    # and the quadrature of the integral form sides with the derived closed form
    assert rel_err(M.compliance(p, "quadrature"), derived) < TOL_EXACT


def test_paper_printed_s44_at_representative_points():
    # late compaction in the paper: a20 -> -0.5, a40 -> 2.0; with a'20 = 0.5, Ks = Kn/10
    p = M.TIParams(1.0, 0.1, -0.5, 2.0, 0.5)
    s_p, s_d = M.compliance_paper_printed(p)[3, 3], M.compliance(p)[3, 3]
    # exact rationals at this point: 9985/216 = 46.2269 (integral), 9235/216 = 42.7546 (printed)
    assert np.isclose(s_d, 9985 / 216, rtol=1e-14) and np.isclose(s_p, 9235 / 216, rtol=1e-14)
    assert np.isclose(s_p / s_d - 1, -750 / 9985, rtol=1e-12)     # -7.5 %
    # isotropy: printed S44 = 2.4/Kn + (27/7)/Ks breaks S44 = 2 (S11 - S12) = 2.4/Kn + 3.6/Ks
    iso = M.TIParams(1.0, 1.0)
    sp = M.compliance_paper_printed(iso)
    assert np.isclose(sp[3, 3], 2.4 + 27 / 7)
    assert np.isclose(2 * (sp[0, 0] - sp[0, 1]), 6.0)


# ---------------------------------------------------------------- analytic limits
@pytest.mark.parametrize("kn,ks", [(1.0, 1.0), (2e9, 3e8), (1e7, 5e7), (1.0, 1e-6)])
def test_isotropic_limit_matches_classical_static_result(kn, ks):
    """All a = 0: N = L/3 I and S = (9/L) <s n n>; classical static-hypothesis moduli
    K = L k_n / 9, G = 5 L k_n k_s / (6 (3 k_n + 2 k_s)), nu = (k_n - k_s) / (2 k_n + 3 k_s)."""
    K = kn / 9
    G = 5 * kn * ks / (6 * (3 * kn + 2 * ks))
    E = 9 * K * G / (3 * K + G)
    nu = (3 * K - 2 * G) / (2 * (3 * K + G))
    assert np.isclose(nu, (kn - ks) / (2 * kn + 3 * ks))
    expect = np.zeros((6, 6))
    expect[:3, :3] = -nu / E
    np.fill_diagonal(expect[:3, :3], 1 / E)
    expect[3, 3] = expect[4, 4] = expect[5, 5] = 1 / G
    p = M.TIParams(kn, ks)
    for method in M.METHODS:
        s = M.compliance(p, method)
        assert rel_err(s, expect) < TOL_EXACT
        assert np.isclose(s[3, 3], 2 * (s[0, 0] - s[0, 1]), rtol=1e-13)
        assert np.isclose(s[5, 5], s[3, 3], rtol=1e-13)
    assert np.isclose(M.compliance(p)[0, 0], 1.8 / kn + 1.2 / ks)


@pytest.mark.parametrize("method", M.METHODS)
def test_equal_stiffnesses_give_zero_coupling_exactly(method):
    for p in random_feasible(np.random.default_rng(5), 20):
        q = M.TIParams(p.Kn, p.Kn, p.a20, p.a40, p.a20p)
        s = M.compliance(q, method)
        assert s[0, 1] == 0.0 and s[0, 2] == 0.0 and s[1, 2] == 0.0
        c = M.stiffness(q, method)
        assert abs(c[0, 1]) < 1e-12 * c[0, 0] and abs(c[0, 2]) < 1e-12 * c[0, 0]


def test_round_trip():
    for p in random_feasible(np.random.default_rng(1), 50):
        s, c = M.compliance(p), M.stiffness(p)
        assert np.allclose(c @ s, np.eye(6), atol=1e-9)
        assert np.allclose(T.stiffness_to_compliance(c), s, rtol=1e-8, atol=1e-9 * np.abs(s).max())
        assert np.all(np.linalg.eigvalsh(c) > 0)


# ---------------------------------------------------------------- hard cases
def test_small_shear_stiffness_is_accurate():
    """Ks/Kn down to 1e-8 and Ks = 0: the stable inverse has no 1/Ks cancellation.

    C(Ks) is smooth in Ks, so C(2h) - 2 C(h) + C(0) = O(h^2); the plain inverse of S
    leaves an error ~ eps Kn/Ks there (1e-8 relative at h = 1e-8 Kn)."""
    base = M.TIParams(1e9, 0.0, -0.5, 2.0, 0.5)
    h = 1e-8 * base.Kn
    c0, c1, c2 = (M.stiffness(M.TIParams(base.Kn, k, -0.5, 2.0, 0.5)) for k in (0.0, h, 2 * h))
    scale = np.abs(c0).max()
    assert np.max(np.abs(c2 - 2 * c1 + c0)) < 1e-12 * scale
    assert np.all(np.isfinite(c1))
    naive = np.linalg.inv(M.compliance(M.TIParams(base.Kn, h, -0.5, 2.0, 0.5)))
    assert np.max(np.abs(naive - c1)) > 100 * np.max(np.abs(c2 - 2 * c1 + c0))
    # Ks = 0: rank one, C = v v^T / (v.S_n.v) with v = Voigt(Nhat) and S_n the 1/Kn part
    v = np.array([4.5, 4.5, 6.0, 0, 0, 0]) / 15      # Nhat of Eq. (Nij-trans) at a'20 = 0.5
    pt = M.parts(base)
    expect = np.outer(pt.v, pt.v) / (pt.v @ pt.H @ pt.v / base.Kn)
    assert np.allclose(c0, expect, rtol=1e-12, atol=1e-12 * scale)
    assert np.allclose(pt.v, v, atol=1e-15)
    with pytest.raises(ValueError):
        M.compliance(base)
    # quadrature route agrees at Ks/Kn = 1e-8
    cq = M.stiffness(M.TIParams(base.Kn, h, -0.5, 2.0, 0.5), "quadrature")
    assert rel_err(cq, c1) < TOL_EXACT


@pytest.mark.parametrize("a20p", [-1.0, 2.0, 0.0])
@pytest.mark.parametrize("fab", BOUNDARY_FABRICS)
def test_feasibility_boundaries_give_finite_results(a20p, fab):
    """N stays invertible on the closed feasible set (singular only at a'20 = 5, -5/2)."""
    p = M.TIParams(1e9, 1e8, fab[0], fab[1], a20p)
    assert p.feasible(tol=1e-12)
    assert np.all(np.linalg.eigvalsh(M.fabric_tensor_ti(a20p)) >= 0.2)
    s, c = M.compliance(p), M.stiffness(p)
    assert np.all(np.isfinite(s)) and np.all(np.isfinite(c))
    assert np.all(np.linalg.eigvalsh(s) > 0) and np.all(np.linalg.eigvalsh(c) > 0)
    assert rel_err(M.compliance(p, "quadrature"), s) < TOL_EXACT
    assert rel_err(M.stiffness(p, "quadrature"), c) < TOL_EXACT


def test_singular_fabric_rejected():
    for bad in (5.0, -2.5, 6.0):
        with pytest.raises(ValueError):
            M.TIParams(1.0, 1.0, 0.0, 0.0, bad)
    with pytest.raises(ValueError):
        M.TIParams(-1.0, 1.0)
    with pytest.raises(ValueError):
        M.compliance(M.TIParams(1.0, 1.0), method="bogus")


# ---------------------------------------------------------------- general coefficients
def test_general_fabric_rotated_ti():
    """xi with a20 about axis 1 written in spherical harmonics about axis 3:
    P2(n1) = -P2(cos th)/2 + P_2^2(cos th) cos(2 phi)/4 (Ferrers, no Condon-Shortley)."""
    a20, a20p = 0.6, -0.4
    fab = {(2, 0): -a20 / 2, (2, 2): a20 / 4}
    fab_p = {(2, 0): -a20p / 2, (2, 2): a20p / 4}
    s = M.compliance_general(fab, fab_p, 1e8, 3e7)
    rot = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])  # e3 -> e1
    s_ti = T.voigt_to_compliance(M.compliance(M.TIParams(1e8, 3e7, a20, 0.0, a20p)))
    expect = T.compliance_to_voigt(T.rotate_tensor4(s_ti, rot))
    assert rel_err(s, expect) < TOL_EXACT


def node_contacts(fab, fab_p, n_theta=9, n_phi=17):
    """A 'contact list' placed on an exact quadrature rule (V = 1): the summation form
    then equals the integral form with L = 1 and s_n = xi/xi' per contact."""
    nodes, w = D.sphere_quadrature(n_theta, n_phi)
    xp = D.xi_of_directions(nodes, fab_p)
    x = D.xi_of_directions(nodes, fab)
    branch = nodes * np.sqrt(w * xp)[:, None]
    return branch, x / xp


@pytest.mark.parametrize("seed", range(3))
def test_summation_form_equals_integral_form_on_exact_nodes(seed):
    rng = np.random.default_rng(seed)
    fab = {(k, m): 0.08 * rng.normal() for k in (2, 4) for m in range(-k, k + 1)}
    fab_p = {(2, m): 0.08 * rng.normal() for m in range(-2, 3)}
    kn, ks = 2.0, 0.7
    branch, ratio = node_contacts(fab, fab_p)
    s_sum = M.compliance_from_contacts(branch, ratio / kn, ratio / ks, 1.0)
    assert rel_err(s_sum, M.compliance_general(fab, fab_p, kn, ks)) < TOL_EXACT
    c_sum = M.stiffness_from_contacts(branch, ratio / kn, ratio / ks, 1.0)
    assert rel_err(c_sum, M.stiffness_general(fab, fab_p, kn, ks)) < TOL_EXACT
    c_inf = M.stiffness_from_contacts(branch, ratio / kn, np.inf, 1.0)
    assert rel_err(c_inf, M.stiffness_general(fab, fab_p, kn, 0.0)) < TOL_EXACT
    n_sum = M.fabric_tensor_from_contacts(branch, 1.0)
    assert np.allclose(n_sum, M.fabric_tensor(fab_p), atol=1e-14)
    # equal compliances per contact: no normal coupling, exactly
    s_eq = M.compliance_from_contacts(branch, ratio, ratio, 1.0)
    assert s_eq[0, 1] == 0.0 and s_eq[0, 2] == 0.0 and s_eq[1, 2] == 0.0


def test_summation_form_converges_to_integral_form_for_sampled_contacts():
    p = M.TIParams(2e8, 5e7, -0.3, 0.6, 0.8)
    contacts, vol = synthetic_contacts(p, N_SAMPLED, np.random.default_rng(42))
    s_n = 1.0 / contacts["kn"]
    s = M.compliance_from_contacts(contacts["branch"], s_n, s_n * p.Kn / p.Ks, vol)
    assert rel_err(s, M.compliance(p)) < TOL_SAMPLED
    c = M.stiffness_from_contacts(contacts["branch"], s_n, s_n * p.Kn / p.Ks, vol)
    assert rel_err(c, M.stiffness(p)) < 2 * TOL_SAMPLED
