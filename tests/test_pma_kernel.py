"""gma.pma.kernel: exact Hertz values and finite-difference consistency of
gradient, Hessian and the strain derivatives (mixed block Xi and Phi_ee)."""
import numpy as np
import pytest

from gma import geometry, hertz
from gma.conventions import strain_tensor
from gma.pma import kernel
from gma.pma.system import System, evaluate_state

E_, NU, R = 7e9, 0.3, 250e-6
LAW = kernel.Law.from_material(E_, NU, R)
# Relative tolerance of central finite differences (truncation O(step^2) of a
# smooth function, step ~1e-6 of the overlaps): looser than roundoff, far
# tighter than any derivative mistake.
FD_RTOL = 1e-5


def _cluster(seed=0, n=12, box=(3.2, 3.0, 3.4), overlap=0.02):
    """A compressed random cluster in a box (all sizes in units of R), with overlaps."""
    rng = np.random.default_rng(seed)
    lx, ly, lz = (b * R * 1.0 for b in box)
    A, c = np.diag([lx, ly, lz]), np.array([lx, ly, lz]) / 2
    x = rng.uniform(0.8 * R, 1, size=(n, 3)) * 0 + rng.uniform([0.9 * R] * 3,
                                                              [lx - 0.9 * R, ly - 0.9 * R, lz - 0.9 * R],
                                                              size=(n, 3))
    return A, c, x


def _system(A, c, x, shear_mode="tilt"):
    pts, nrm = geometry.walls(A, c)
    return System(np.full(len(x), R), LAW, pts, nrm, c)


def test_two_sphere_force_and_energy_exact():
    g = 3e-6
    n_h = hertz.hertz_constant(E_, NU, R)
    x = np.array([[0, 0, 0], [2 * R - g, 0, 0]], dtype=float)
    c = kernel.find_contacts(x, np.full(2, R), np.array([[0, 1]]), np.zeros((0, 3)), np.zeros((0, 3)))
    epp, epw = kernel.energies(c, LAW)
    assert epp == pytest.approx(0.4 * n_h * g ** 2.5, rel=1e-12)
    assert epw == 0
    grad = kernel.gradient(c, LAW)
    # force on sphere 1 (+x) is n_H g^1.5 pushing it away from sphere 0
    assert -grad[1, 0] == pytest.approx(n_h * g ** 1.5, rel=1e-12)
    assert grad[0, 0] == pytest.approx(n_h * g ** 1.5, rel=1e-12)
    assert np.abs(grad[:, 1:]).max() == 0


def test_sphere_wall_force_and_energy_exact_on_a_tilted_wall():
    g = 5e-6
    n_h = hertz.wall_constant(E_, NU, R, "box")
    nrm = np.array([[1.0, 2.0, 2.0]]) / 3.0
    p = np.array([[1e-3, -2e-3, 4e-4]])
    x = p + (R - g) * nrm + np.cross(nrm, [0, 0, 1]) * 1e-4   # slide along the plane
    c = kernel.find_contacts(x, np.array([R]), np.zeros((0, 2), int), p, nrm)
    assert c.n_pw == 1 and c.h[0] == pytest.approx(g, rel=1e-9)
    epp, epw = kernel.energies(c, LAW)
    assert epw == pytest.approx(0.4 * n_h * c.h[0] ** 2.5, rel=1e-12)
    grad = kernel.gradient(c, LAW)
    np.testing.assert_allclose(-grad[0], n_h * c.h[0] ** 1.5 * nrm[0], rtol=1e-12)
    wf = kernel.wall_forces(c, LAW)
    np.testing.assert_allclose(wf[0], -n_h * c.h[0] ** 1.5 * nrm[0], rtol=1e-12)


def test_no_contact_no_energy():
    x = np.array([[0, 0, 0], [2 * R + 1e-9, 0, 0]], dtype=float)
    c = kernel.find_contacts(x, np.full(2, R), np.array([[0, 1]]), np.zeros((0, 3)), np.zeros((0, 3)))
    assert c.n_pp == 0
    assert kernel.energies(c, LAW) == (0.0, 0.0)


def _packed(seed=3, n=14):
    """A jammed little packing with many pp and pw contacts (relaxed once is not needed)."""
    rng = np.random.default_rng(seed)
    side = 3.3 * R
    A, c = np.diag([side, side * 1.05, side * 0.95]), np.array([side, side * 1.05, side * 0.95]) / 2
    x = rng.uniform(0.85 * R, 1.0, size=(n, 3)) * 0
    x = c + rng.uniform(-1, 1, size=(n, 3)) * (np.diag(A) / 2 - 0.85 * R)
    return A, c, x


def test_gradient_matches_finite_differences():
    A, c, x = _packed()
    s = _system(A, c, x)
    E0, g = s.fun(x.ravel())
    assert s.contacts(x).n_pp > 10 and s.contacts(x).n_pw > 5
    step = 1e-9
    fd = np.zeros(x.size)
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = step
        fd[k] = (s.fun(x.ravel() + e)[0] - s.fun(x.ravel() - e)[0]) / (2 * step)
    np.testing.assert_allclose(g, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(g).max())


def test_hessian_matches_finite_differences_of_the_gradient():
    A, c, x = _packed()
    s = _system(A, c, x)
    H = s.hess(x.ravel(), np.ones(x.size, bool)).toarray()
    np.testing.assert_allclose(H, H.T, atol=1e-12 * np.abs(H).max())
    step = 1e-10
    fd = np.zeros_like(H)
    for k in range(x.size):
        e = np.zeros(x.size)
        e[k] = step
        fd[:, k] = (s.fun(x.ravel() + e)[1] - s.fun(x.ravel() - e)[1]) / (2 * step)
    np.testing.assert_allclose(H, fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(H).max())


def test_hessian_restricted_to_free_particles_holds_the_others():
    A, c, x = _packed()
    s = _system(A, c, x)
    free = np.zeros(len(x), bool)
    free[::2] = True
    Hf = s.hess(x.ravel(), np.repeat(free, 3)).toarray()
    H = s.hess(x.ravel(), np.ones(x.size, bool)).toarray()
    idx = np.repeat(np.nonzero(free)[0] * 3, 3) + np.tile(np.arange(3), free.sum())
    np.testing.assert_allclose(Hf, H[np.ix_(idx, idx)], atol=1e-12 * np.abs(H).max())


def _phi(s, A, c, y, e, shear_mode):
    """Phi(y, e): energy after deforming box and particles by the strain increment e."""
    A2, c2, x2 = geometry.deform(A, c, y, strain_tensor(e), shear_mode)
    pts, nrm = geometry.walls(A2, c2)
    cc = kernel.find_contacts(x2, s.radii, kernel.candidate_pairs(x2, s.radii, R), pts, nrm)
    return sum(kernel.energies(cc, LAW)), kernel.gradient(cc, LAW)


@pytest.mark.parametrize("shear_mode", ["tilt", "slide"])
def test_strain_derivatives_match_finite_differences(shear_mode):
    A, c, x = _packed()
    s = _system(A, c, x)
    cc = s.contacts(x)
    sd = kernel.strain_derivatives(cc, LAW, x, c, s.wall_points, s.wall_normals, shear_mode)
    # large enough that roundoff of E (1e-16 E / step^2) is below the 1e-4 tolerance
    step = 1e-5
    phi_e = np.zeros(6)
    phi_ee = np.zeros((6, 6))
    xi = np.zeros((x.size, 6))
    E0 = _phi(s, A, c, x, np.zeros(6), shear_mode)[0]
    for k in range(6):
        ek = np.zeros(6)
        ek[k] = step
        Ep, gp = _phi(s, A, c, x, ek, shear_mode)
        Em, gm = _phi(s, A, c, x, -ek, shear_mode)
        phi_e[k] = (Ep - Em) / (2 * step)
        phi_ee[k, k] = (Ep + Em - 2 * E0) / step ** 2
        # gradient w.r.t. y of Phi: F^T grad_x
        F = np.eye(3) - strain_tensor(ek)
        xi[:, k] = ((gp @ F).ravel() - (gm @ (2 * np.eye(3) - F)).ravel()) / (2 * step)
        for l in range(k):
            el = np.zeros(6)
            el[l] = step
            Epp = _phi(s, A, c, x, ek + el, shear_mode)[0]
            Emm = _phi(s, A, c, x, -ek - el, shear_mode)[0]
            Epm = _phi(s, A, c, x, ek - el, shear_mode)[0]
            Emp = _phi(s, A, c, x, -ek + el, shear_mode)[0]
            phi_ee[k, l] = phi_ee[l, k] = (Epp + Emm - Epm - Emp) / (4 * step ** 2)
    tol = 1e-4
    np.testing.assert_allclose(sd.phi_e, phi_e, rtol=tol, atol=tol * np.abs(phi_e).max())
    np.testing.assert_allclose(sd.xi.reshape(-1, 6), xi, rtol=tol, atol=tol * np.abs(xi).max())
    np.testing.assert_allclose(sd.phi_ee, phi_ee, rtol=tol, atol=tol * np.abs(phi_ee).max())


def test_wall_strain_terms_tilted_box_finite_differences():
    """The Taylor coefficients of the mapped wall distance on a sheared (tilted) box."""
    A = np.array([[1.0, 0.2, 0.1], [0.05, 1.1, -0.15], [0.0, 0.1, 0.9]]) * 1e-3
    cen = np.array([0.5, 0.6, 0.45]) * 1e-3
    pts, nrm = geometry.walls(A, cen)
    y = cen + np.array([1e-4, -2e-4, 5e-5])
    for mode in ("tilt", "slide"):
        a1, a2, b1, b2 = kernel._wall_strain_terms(pts, nrm, cen, mode)

        def dist(e):
            A2, c2, x2 = geometry.deform(A, cen, y[None], strain_tensor(e), mode)
            p2, n2 = geometry.walls(A2, c2)
            return kernel.wall_distances(x2, p2, n2)[0]

        h = 1e-4
        for k in range(6):
            ek = np.zeros(6); ek[k] = h
            d1 = (dist(ek) - dist(-ek)) / (2 * h)
            np.testing.assert_allclose(d1, np.einsum("wa,wa->w", a1[:, :, k], (y - cen)[None]) - b1[:, k],
                                       atol=1e-8 * 1e-3)
            for l in range(6):
                el = np.zeros(6); el[l] = h
                d2 = (dist(ek + el) - dist(ek - el) - dist(-ek + el) + dist(-ek - el)) / (4 * h * h)
                want = np.einsum("wa,wa->w", a2[:, :, k, l], (y - cen)[None]) - b2[:, k, l]
                np.testing.assert_allclose(d2, want, rtol=1e-6, atol=1e-10)


def test_rattlers_match_contact_statistics():
    A, c, x = _packed(seed=5, n=18)
    s = _system(A, c, x)
    cc = s.contacts(x)
    rat = kernel.rattlers(cc)
    rec = s.measure(x, geometry.volume(A))["contacts"]
    st = geometry.contact_statistics(rec["id1"], rec["id2"], len(x))
    assert st["n_rattlers"] == int(rat.sum())
    assert st["n_contacts"] == cc.n_pp and st["n_wall_contacts"] == cc.n_pw


def test_neighbour_list_rebuilds_after_half_skin():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 10 * R, size=(200, 3))
    nl = kernel.NeighbourList(0.4 * R)
    radii = np.full(200, R)
    p1 = nl.get(x, radii)
    assert nl.builds == 1
    nl.get(x + 0.1 * R, radii)
    assert nl.builds == 1
    x2 = x.copy(); x2[3] += 0.21 * R
    nl.get(x2, radii)
    assert nl.builds == 2


def test_evaluate_state_stress_equals_energy_derivative_at_equilibrium():
    """At equilibrium, the wall stress equals Phi_e / V (virtual work); checks the
    wall forces, contact points and the stress convention at once."""
    A, c, x = _packed(seed=3, n=14)
    s = _system(A, c, x)
    r = s.relax(x, tol=1e-11)
    assert r.converged
    xr = r.x.reshape(-1, 3)
    V = geometry.volume(A)
    m = evaluate_state(xr, s.radii, s.wall_points, s.wall_normals, LAW, volume=V)
    sd = kernel.strain_derivatives(s.contacts(xr), LAW, xr, c, s.wall_points, s.wall_normals)
    sig = m["sigma"]
    voigt = np.array([sig[0, 0], sig[1, 1], sig[2, 2], 2 * sig[1, 2], 2 * sig[0, 2], 2 * sig[0, 1]])
    np.testing.assert_allclose(sd.phi_e / V, voigt, rtol=1e-7, atol=1e-7 * np.abs(voigt).max())
    assert m["energy"] > 0 and sig[2, 2] > 0
