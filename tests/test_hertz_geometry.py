"""Hertz law against independent routes; box geometry and contact statistics."""
from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad

from gma import geometry, hertz
from gma.conventions import PROBE_SETS, strain_tensor

E, NU, R = 7e9, 0.30, 250e-6


def test_hertz_constant_equals_effective_modulus_route():
    # Independent route: n = 4/3 E* sqrt(R*), E* = E / (2 (1 - nu^2)), R* = R / 2.
    e_star = E / (2 * (1 - NU**2))
    assert hertz.hertz_constant(E, NU, R) == pytest.approx(4 / 3 * e_star * np.sqrt(R / 2), rel=1e-15)
    # YADE's Box walls: R* = R/2 with the wall's own (same) material: the same constant.
    assert hertz.wall_constant(E, NU, R, "box") == hertz.hertz_constant(E, NU, R)
    with pytest.raises(ValueError, match="wall_law"):
        hertz.wall_constant(E, NU, R, "facet")


def test_energy_is_integral_of_force_and_stiffness_its_derivative():
    n = hertz.hertz_constant(E, NU, R)
    for g in (1e-9, 1e-6, 2.5e-5, 1e-4):
        integral, _ = quad(lambda x: hertz.force(n, x), 0, g, epsabs=0, epsrel=1e-13)
        assert hertz.energy(n, g) == pytest.approx(integral, rel=1e-11)
        h = g * 1e-5
        fd = (hertz.force(n, g + h) - hertz.force(n, g - h)) / (2 * h)
        assert hertz.stiffness(n, g) == pytest.approx(fd, rel=1e-8)
    assert hertz.force(n, -1e-6) == 0 and hertz.energy(n, -1e-6) == 0


def test_walls_of_axis_aligned_and_tilted_box():
    A, c = geometry.compaction_box((1.0, 2.0, 3.0), 0.25)
    pts, nrm = geometry.walls(A, c)
    assert c[2] == pytest.approx(1.125) and pts[4][2] == pytest.approx(0.0)
    assert pts[5][2] == pytest.approx(2.25)
    np.testing.assert_allclose(nrm[0], [1, 0, 0]); np.testing.assert_allclose(nrm[5], [0, 0, -1])
    # Tilt by a shear: inner normals are orthogonal to the two edges of their face,
    # and every box corner lies on the inner side of every wall.
    de = strain_tensor([0, 0, 0, 0.01, 0, 0])
    A2, c2, _ = geometry.deform(A, c, np.zeros((0, 3)), de)
    pts2, nrm2 = geometry.walls(A2, c2)
    for a in range(3):
        for b in range(3):
            if a != b:
                assert abs(nrm2[2 * a] @ A2[:, b]) < 1e-14
    corners = np.array([c2 + A2 @ (np.array(s) / 2) for s in np.ndindex(2, 2, 2)]) - A2.sum(1) / 2
    for p, n in zip(pts2, nrm2):
        assert np.all((corners - p) @ n >= -1e-12)
    assert geometry.volume(A2) == pytest.approx(geometry.volume(A) * np.linalg.det(np.eye(3) - de))


def test_axisymmetric_paths_of_the_lateral_ratio():
    box0 = (1.0, 2.0, 3.0)
    for e in (0.0, 0.1, 0.3):
        A0, c0 = geometry.compaction_box(box0, e)
        A, c = geometry.compaction_box(box0, e, 0.0)
        np.testing.assert_array_equal(A, A0)           # r = 0 is the die, bit for bit
        np.testing.assert_array_equal(c, c0)
        np.testing.assert_array_equal(np.diag(A)[:2], box0[:2])
        Ai, ci = geometry.compaction_box(box0, e, 1.0)  # isotropic: every edge by 1 - e
        np.testing.assert_allclose(np.diag(Ai), np.array(box0) * (1 - e), rtol=1e-15)
        np.testing.assert_allclose(ci, np.diag(Ai) / 2, rtol=1e-15)   # lower corner at 0
        Ah, _ = geometry.compaction_box(box0, e, -0.5)  # isochoric to first order
        v = geometry.volume(Ah) / np.prod(box0)
        assert v == pytest.approx((1 + e / 2) ** 2 * (1 - e), rel=1e-14)
        assert abs(v - 1) <= e ** 2        # no first-order volume change
        # the nominal strains of the box are (r e, r e, e)
        Ar, _ = geometry.compaction_box(box0, e, 0.5)
        np.testing.assert_allclose(1 - np.diag(Ar) / np.array(box0), [0.5 * e, 0.5 * e, e],
                                   atol=1e-15)


def test_slide_mode_keeps_walls_for_pure_shear_and_matches_tilt_for_normal():
    A, c = geometry.compaction_box((1.0, 1.0, 1.0), 0.1)
    x = np.random.default_rng(0).random((5, 3))
    for name, unit in PROBE_SETS["paper9"]:
        de = 1e-3 * strain_tensor(unit)
        At, _, xt = geometry.deform(A, c, x, de, "tilt")
        As, _, xs = geometry.deform(A, c, x, de, "slide")
        np.testing.assert_array_equal(xt, xs)          # particles: affine in both modes
        if name in ("23", "13", "12"):
            np.testing.assert_array_equal(As, A)
        else:
            np.testing.assert_allclose(As, At, rtol=0, atol=1e-15)


def test_wall_stress_axis_aligned():
    A, c = geometry.compaction_box((2.0, 3.0, 4.0), 0.0)
    # 10 N pushing out on each x wall, 5 N on each z wall
    f = np.array([[-10, 0, 0], [10, 0, 0], [0, 0, -5], [0, 0, 5]], float)
    x = np.array([[0, 1, 1], [2, 1, 1], [1, 1, 0], [1, 1, 4]], float)
    s = geometry.wall_stress(f, x, geometry.volume(A))
    assert s[0, 0] == pytest.approx(10 / (3 * 4)) and s[2, 2] == pytest.approx(5 / (2 * 3))
    assert s[1, 1] == 0 and s[0, 2] == 0
    # origin independence for balanced forces
    s2 = geometry.wall_stress(f, x + 7.0, geometry.volume(A))
    np.testing.assert_allclose(s, s2, atol=1e-14)


def test_contact_statistics_rattlers_iterative():
    # 0..3 are a tetrahedron, each also touching a wall; 4 hangs on 3 and a wall
    # (2 contacts: rattler); 5 touches nothing (rattler).  Removing 4 leaves 3
    # with 4 contacts, so the removal stops there.
    id1 = np.array([0, 0, 0, 1, 1, 2, 3, 3, 4, 0, 1, 2])
    id2 = np.array([1, 2, 3, 2, 3, 3, 4, -1, -2, -3, -4, -5])
    st = geometry.contact_statistics(id1, id2, 6)
    assert st["n_contacts"] == 7 and st["n_wall_contacts"] == 5
    assert st["n_rattlers"] == 2
    assert st["coordination"] == pytest.approx((2 * 6 + 4) / 4)


def test_residual_scale_works_without_contacts():
    n = hertz.hertz_constant(E, NU, R)
    floor = n * (1e-3 * R) ** 1.5
    assert geometry.force_scale(n, R) == floor
    assert geometry.residual(np.array([[floor, 0, 0]]), n, R) == pytest.approx(1.0)
    big = np.full(3, 1e3 * floor)
    assert geometry.residual(np.array([[floor, 0, 0]]), n, R, big) == pytest.approx(1e-3)
