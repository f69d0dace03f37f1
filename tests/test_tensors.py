"""Voigt conventions and the orthogonal projection onto transverse isotropy."""
from __future__ import annotations

import numpy as np
import pytest

from gma import tensors as T
from gma.conventions import VOIGT_ORDER

# Round-off on O(1) entries after a few tensor contractions.
TOL = 1e-12


def random_full_sym(rng) -> np.ndarray:
    """(3,3,3,3) with minor and major symmetries, positive definite on symmetric tensors."""
    a = rng.normal(size=(6, 6))
    return T.voigt_to_stiffness(a @ a.T + 6 * np.eye(6))


def sym_tensor(rng) -> np.ndarray:
    a = rng.normal(size=(3, 3))
    return a + a.T


def to_stress_voigt(t):
    return np.array([t[i, j] for i, j in VOIGT_ORDER])


def to_strain_voigt(t):
    return np.array([t[i, j] * (1 if i == j else 2) for i, j in VOIGT_ORDER])


@pytest.mark.parametrize("seed", range(5))
def test_voigt_round_trips(seed):
    rng = np.random.default_rng(seed)
    c4 = random_full_sym(rng)
    assert np.allclose(T.voigt_to_stiffness(T.stiffness_to_voigt(c4)), c4, atol=TOL)
    assert np.allclose(T.voigt_to_compliance(T.compliance_to_voigt(c4)), c4, atol=TOL)
    cv = T.stiffness_to_voigt(c4)
    assert np.allclose(T.stiffness_to_voigt(T.voigt_to_stiffness(cv)), cv, atol=TOL)


@pytest.mark.parametrize("seed", range(5))
def test_voigt_acts_like_the_tensor(seed):
    """sigma_v = C_v eps_v (engineering shear), eps_v = S_v sigma_v, S_v = inv(C_v), energy."""
    rng = np.random.default_rng(seed)
    c4 = random_full_sym(rng)
    cv = T.stiffness_to_voigt(c4)
    eps = sym_tensor(rng)
    sig = np.einsum("ijkl,kl->ij", c4, eps)
    assert np.allclose(cv @ to_strain_voigt(eps), to_stress_voigt(sig), atol=TOL * 10)
    sv = T.stiffness_to_compliance(cv)
    assert np.allclose(sv @ to_stress_voigt(sig), to_strain_voigt(eps), atol=1e-10)
    # the 4th-order compliance from S_v inverts C on symmetric tensors
    s4 = T.voigt_to_compliance(sv)
    assert np.allclose(np.einsum("ijkl,kl->ij", s4, sig), eps, atol=1e-10)
    assert np.isclose(to_stress_voigt(sig) @ to_strain_voigt(eps), np.sum(sig * eps))
    assert np.allclose(T.compliance_to_stiffness(sv), cv, atol=1e-9)


def test_compliance_factors():
    s4 = np.zeros((3, 3, 3, 3))
    s4[1, 2, 1, 2] = s4[2, 1, 1, 2] = s4[1, 2, 2, 1] = s4[2, 1, 2, 1] = 1.0
    s4[0, 0, 1, 2] = s4[0, 0, 2, 1] = s4[1, 2, 0, 0] = s4[2, 1, 0, 0] = 1.0
    sv = T.compliance_to_voigt(s4)
    assert sv[3, 3] == 4.0 and sv[0, 3] == 2.0 and sv[3, 0] == 2.0


def test_minor_symmetrisation_in_voigt():
    rng = np.random.default_rng(9)
    raw = rng.normal(size=(3, 3, 3, 3))
    assert np.allclose(T.stiffness_to_voigt(raw), T.stiffness_to_voigt(T.symmetrize_minor(raw)))
    full = T.symmetrize_full(raw)
    assert np.allclose(full, full.transpose(1, 0, 2, 3))
    assert np.allclose(full, full.transpose(2, 3, 0, 1))


def test_ti_helpers():
    c = T.ti_stiffness(10.0, 7.0, 2.0, 4.0, 3.0)
    assert c[5, 5] == 3.0 and c[1, 1] == 10.0 and c[4, 4] == 2.0 and c[1, 2] == 3.0
    s = T.stiffness_to_compliance(c)
    assert np.isclose(s[5, 5], 2 * (s[0, 0] - s[0, 1]))
    rebuilt = T.ti_compliance(s[0, 0], s[2, 2], s[3, 3], s[0, 1], s[0, 2])
    assert np.allclose(rebuilt, s, atol=1e-14)


def rotation_average(cv, n_angles=12):
    """Average of C rotated about axis 3 over equally spaced angles: exact for the degree-4
    trigonometric dependence of a rotated 4th-order tensor when n_angles > 8."""
    c4 = T.voigt_to_stiffness(cv)
    acc = np.zeros_like(c4)
    for k in range(n_angles):
        acc += T.rotate_tensor4(c4, T.rotation_about_axis3(2 * np.pi * k / n_angles))
    return T.stiffness_to_voigt(acc / n_angles)


@pytest.mark.parametrize("seed", range(10))
def test_projection_is_orthogonal(seed):
    rng = np.random.default_rng(seed)
    c = rng.normal(size=(6, 6))          # any matrix, even without major symmetry
    p = T.ti_project_matrix(c)
    # idempotent
    assert np.allclose(T.ti_project_matrix(p), p, atol=TOL)
    assert T.ti_projection(p).defect < TOL
    # residual orthogonal to the TI subspace in the 4th-order Frobenius inner product
    for basis in T.ti_basis():
        assert abs(T.tensor_inner(c - p, basis)) < TOL * 10
    # Pythagoras and the stated defect
    assert np.isclose(T.tensor_norm(c) ** 2, T.tensor_norm(p) ** 2 + T.tensor_norm(c - p) ** 2)
    d = T.ti_projection(c).defect
    assert np.isclose(d, T.tensor_norm(c - p) / T.tensor_norm(c))


@pytest.mark.parametrize("seed", range(5))
def test_projection_equals_average_over_rotations(seed):
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(6, 6))
    c = a + a.T
    assert np.allclose(rotation_average(c), T.ti_project_matrix(c), atol=TOL)


def test_projection_keeps_ti_and_reports_c66():
    c = T.ti_stiffness(10.0, 7.0, 2.0, 4.0, 3.0)
    k = T.ti_projection(c)
    assert (k.C11, k.C33, k.C44, k.C12, k.C13, k.C66) == (10.0, 7.0, 2.0, 4.0, 3.0, 3.0)
    assert k.defect == 0.0
    assert T.ti_projection(np.zeros((6, 6))).defect == 0.0


def test_compliance_projection_matches_tensor_projection():
    rng = np.random.default_rng(3)
    a = rng.normal(size=(6, 6))
    s = a @ a.T
    p = T.ti_project_matrix(s, kind="compliance")
    # same projection done on the 4th-order tensor
    s4 = T.voigt_to_compliance(s)
    p4 = T.voigt_to_stiffness(T.ti_project_matrix(T.stiffness_to_voigt(s4)))
    assert np.allclose(T.voigt_to_compliance(p), p4, atol=TOL)
    assert np.isclose(p[5, 5], 2 * (p[0, 0] - p[0, 1]))
    ti_s = T.stiffness_to_compliance(T.ti_stiffness(10.0, 7.0, 2.0, 4.0, 3.0))
    assert T.ti_projection(ti_s, kind="compliance").defect < TOL
    with pytest.raises(ValueError):
        T.ti_projection(s, kind="bogus")


def test_stiffness_names_its_components_and_projects_onto_ti():
    from gma.conventions import ORTHO9, VOIGT_INDEX
    from gma.tensors import Stiffness, ti_projection

    rng = np.random.default_rng(5)
    a = rng.normal(size=(6, 6))
    C = Stiffness(a @ a.T)
    for k in ORTHO9:
        assert C[k] == float(C.voigt[VOIGT_INDEX[k]])
    assert list(C.components()) == list(ORTHO9)
    again = Stiffness.from_components(C.components())
    assert all(again[k] == C[k] for k in ORTHO9)
    assert again.voigt[0, 3] == 0.0 and np.allclose(again.voigt, again.voigt.T)
    assert C.ti() == ti_projection(C.voigt)
    assert C.symmetry_defect == ti_projection(C.voigt).defect > 0
    assert np.allclose(T.stiffness_to_voigt(C.tensor()), C.voigt)
    with pytest.raises(ValueError):
        Stiffness(np.zeros((3, 3)))
