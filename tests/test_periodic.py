"""gma.pma.periodic: Hertz spheres in a periodic cell of any shape.

Derivatives against finite differences in a sheared cell, minimum image
across every face, edge and corner, wrapping, the exact tangent of a perfect
FCC crystal against its closed form, and the tangent of relaxed random
packings against finite differences of the relaxed energy (which is the
definition of the modulus returned: d2 E* / de2 / V, module docstring).
"""
import itertools

import numpy as np
import pytest

from gma import geometry, hertz
from gma.conventions import strain_tensor
from gma.pma import kernel
from gma.pma import periodic as P
from gma.pma.minimize import NewtonOptions
from gma.tensors import VOIGT_WEIGHTS, tensor_norm

E_, NU, R = 7e9, 0.3, 250e-6
N_H = hertz.hertz_constant(E_, NU, R)
# A strongly sheared cell (every off-diagonal entry non-zero), in units of R.
SHEAR = np.array([[1.0, 0.35, -0.25], [0.0, 0.95, 0.3], [0.1, 0.0, 1.05]])
# Relative tolerance of central finite differences of the energy and gradient
# (truncation O(step^2) of a smooth function, the step 1e-6 .. 1e-5 of the
# smallest overlap): looser than round-off, far tighter than any derivative mistake.
FD_RTOL = 1e-5


def rel(a, b) -> float:
    """Relative difference of two (6, 6) stiffness matrices in the tensor norm."""
    return tensor_norm(np.asarray(a) - np.asarray(b)) / tensor_norm(b)


def _sheared_cell(n, phi):
    """The SHEAR cell scaled to hold n spheres of radius R at packing fraction phi."""
    H = SHEAR.copy()
    return H * (n * 4 / 3 * np.pi * R ** 3 / phi / abs(np.linalg.det(H))) ** (1 / 3)


def _random_overlapping(seed=0, n=30, phi=0.75):
    """Random centres in the sheared cell, overlapping, no pair within 2e-3 R of touching
    (finite differences need smooth contacts), some contacts through images."""
    H = _sheared_cell(n, phi)
    for s in range(seed, seed + 200):
        rng = np.random.default_rng(s)
        x = rng.uniform(0, 1, (n, 3)) @ H.T
        p = P.candidate_pairs(x, H, np.full(n, R), 0.5 * R)
        gap = np.abs(2 * R - np.linalg.norm(x[p.j] - x[p.i] + p.n @ H.T, axis=1))
        if gap.min() > 2e-3 * R:
            return H, x
    raise AssertionError("no configuration without near contacts")


def _packing(n=200, phi=0.66, seed=1, H=None):
    """A relaxed random packing (residual 1e-12) in the sheared cell, or in H."""
    if H is None:
        H = _sheared_cell(n, phi)
    rng = np.random.default_rng(seed)
    x = rng.uniform(0, 1, (n, 3)) @ H.T
    s = P.PeriodicSystem(np.full(n, R), N_H, H)
    r = s.relax(x, 1e-12, NewtonOptions(max_iterations=200, first_order_until=1e-3))
    assert r.converged, r.message
    return s, r.x.reshape(n, 3)


@pytest.fixture(scope="module")
def packing():
    return _packing()


def _relaxed_energy(s, x, e, tol=1e-12):
    """E*(e): the packing x of system s after the cell strain e (tensor components), relaxed
    at that cell.  Returns (energy, the strained system, its relaxed positions)."""
    s2 = P.PeriodicSystem(s.radii, s.n_h, s.H)
    x2 = s2.deform(x, strain_tensor(e))
    r = s2.relax(x2, tol, NewtonOptions(max_iterations=100))
    assert r.converged, r.message
    return r.energy, s2, r.x.reshape(-1, 3)


def _fd_tangent_from_energies(s, x, h, tol=1e-12):
    """C (6, 6) Pa from central second differences of the relaxed energy over the 21
    probes of gma.conventions' full21 set (singles and pairs), divided by the volume."""
    E0 = P.energy(P.find_contacts(x, s.H, s.radii), s.n_h)
    q = {}
    for k in range(6):
        e = np.zeros(6)
        e[k] = h
        q[k, k] = (_relaxed_energy(s, x, e, tol)[0] + _relaxed_energy(s, x, -e, tol)[0]
                   - 2 * E0) / h ** 2
    K = np.diag([q[k, k] for k in range(6)])
    for k, m in itertools.combinations(range(6), 2):
        e = np.zeros(6)
        e[k] = e[m] = h
        both = (_relaxed_energy(s, x, e, tol)[0] + _relaxed_energy(s, x, -e, tol)[0]
                - 2 * E0) / h ** 2
        K[k, m] = K[m, k] = 0.5 * (both - q[k, k] - q[m, m])
    return P.to_voigt(K, s.volume)


# --------------------------------------------------------------------------
# derivatives against finite differences, sheared cell

def test_energy_gradient_hessian_match_finite_differences_in_a_sheared_cell():
    H, x = _random_overlapping()
    radii = np.full(len(x), R)
    c = P.find_contacts(x, H, radii)
    assert len(c) > 20 and np.any(c.n != 0, axis=1).sum() >= 5     # contacts through images
    E0, g = P.energy_gradient(x, H, radii, N_H)
    assert E0 == pytest.approx(float(np.sum(0.4 * N_H * c.g ** 2.5)), rel=1e-12)
    step = 1e-9
    fd = np.zeros(x.size)
    for k in range(x.size):
        dx = np.zeros(x.size)
        dx[k] = step
        fd[k] = (P.energy_gradient((x.ravel() + dx).reshape(-1, 3), H, radii, N_H)[0]
                 - P.energy_gradient((x.ravel() - dx).reshape(-1, 3), H, radii, N_H)[0]
                 ) / (2 * step)
    np.testing.assert_allclose(g.ravel(), fd, rtol=FD_RTOL, atol=FD_RTOL * np.abs(g).max())
    # translation invariance: the forces sum to zero
    assert np.abs(g.sum(axis=0)).max() < 1e-12 * np.abs(g).max()
    Hs = P.hessian(c, N_H).toarray()
    np.testing.assert_allclose(Hs, Hs.T, atol=1e-12 * np.abs(Hs).max())
    step = 1e-10
    fdh = np.zeros_like(Hs)
    for k in range(x.size):
        dx = np.zeros(x.size)
        dx[k] = step
        fdh[:, k] = (P.energy_gradient((x.ravel() + dx).reshape(-1, 3), H, radii, N_H)[1].ravel()
                     - P.energy_gradient((x.ravel() - dx).reshape(-1, 3), H, radii, N_H)[1].ravel()
                     ) / (2 * step)
    np.testing.assert_allclose(Hs, fdh, rtol=FD_RTOL, atol=FD_RTOL * np.abs(Hs).max())
    # the three translations are zero modes
    for a in range(3):
        t = np.zeros((len(x), 3))
        t[:, a] = 1.0
        assert np.abs(Hs @ t.ravel()).max() < 1e-12 * np.abs(Hs).max()


def test_hessian_restricted_to_free_spheres_holds_the_others():
    H, x = _random_overlapping()
    c = P.find_contacts(x, H, np.full(len(x), R))
    free = np.zeros(len(x), bool)
    free[::3] = True
    Hf = P.hessian(c, N_H, free=free).toarray()
    Hs = P.hessian(c, N_H).toarray()
    idx = (3 * np.nonzero(free)[0][:, None] + np.arange(3)).ravel()
    np.testing.assert_allclose(Hf, Hs[np.ix_(idx, idx)], atol=1e-12 * np.abs(Hs).max())


def _phi(H, y, e):
    """Phi(y, e) = E(F y, F H) and its gradient with respect to y (F^T grad_x)."""
    F = np.eye(3) - strain_tensor(e)
    E, g = P.energy_gradient(y @ F.T, F @ H, np.full(len(y), R), N_H)
    return E, g @ F


def test_strain_derivatives_and_stress_match_finite_differences_in_a_sheared_cell():
    H, y = _random_overlapping(seed=7)
    c = P.find_contacts(y, H, np.full(len(y), R))
    sd = P.strain_derivatives(c, N_H)
    # large enough that round-off of E (1e-16 E / step^2) is well below the tolerance
    step = 1e-5
    phi_e = np.zeros(6)
    phi_ee = np.zeros((6, 6))
    xi = np.zeros((y.size, 6))
    E0 = _phi(H, y, np.zeros(6))[0]
    for k in range(6):
        ek = np.zeros(6)
        ek[k] = step
        (Ep, gp), (Em, gm) = _phi(H, y, ek), _phi(H, y, -ek)
        phi_e[k] = (Ep - Em) / (2 * step)
        phi_ee[k, k] = (Ep + Em - 2 * E0) / step ** 2
        xi[:, k] = (gp - gm).ravel() / (2 * step)
        for m in range(k):
            em = np.zeros(6)
            em[m] = step
            phi_ee[k, m] = phi_ee[m, k] = (_phi(H, y, ek + em)[0] + _phi(H, y, -ek - em)[0]
                                           - _phi(H, y, ek - em)[0] - _phi(H, y, -ek + em)[0]
                                           ) / (4 * step ** 2)
    tol = 1e-4
    np.testing.assert_allclose(sd.phi_e, phi_e, rtol=tol, atol=tol * np.abs(phi_e).max())
    np.testing.assert_allclose(sd.xi.reshape(-1, 6), xi, rtol=tol, atol=tol * np.abs(xi).max())
    np.testing.assert_allclose(sd.phi_ee, phi_ee, rtol=tol, atol=tol * np.abs(phi_ee).max())
    # the virial stress (compression positive) is Phi_e / (w V) ...
    V = P.cell_volume(H)
    sig = P.stress(c, N_H, V)
    np.testing.assert_allclose(P.stress_voigt(sig), sd.phi_e / VOIGT_WEIGHTS / V, rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(sig) > 0)           # repulsive contacts: compression
    # ... and the strain gradient at F = I is Phi_e; at F != I its finite difference
    np.testing.assert_allclose(P.strain_gradient(c, N_H, np.eye(3)), sd.phi_e, rtol=1e-12)
    e1 = np.array([2e-3, -1e-3, 5e-4, 1e-3, -2e-3, 1.5e-3])
    F1 = np.eye(3) - strain_tensor(e1)
    c1 = P.find_contacts(y @ F1.T, F1 @ H, np.full(len(y), R))
    g1 = P.strain_gradient(c1, N_H, F1)
    fd1 = np.zeros(6)
    for k in range(6):
        ek = np.zeros(6)
        ek[k] = step
        fd1[k] = (_phi(H, y, e1 + ek)[0] - _phi(H, y, e1 - ek)[0]) / (2 * step)
    np.testing.assert_allclose(g1, fd1, rtol=tol, atol=tol * np.abs(fd1).max())


def test_xi_has_no_translational_component():
    H, y = _random_overlapping(seed=3)
    sd = P.strain_derivatives(P.find_contacts(y, H, np.full(len(y), R)), N_H)
    assert np.abs(sd.xi.sum(axis=0)).max() < 1e-12 * np.abs(sd.xi).max()


def test_agrees_with_the_walled_kernel_where_nothing_wraps():
    """A cluster in the middle of a large cell: the same numbers as gma.pma.kernel (walls
    far away), an independent implementation of the same pair terms."""
    rng = np.random.default_rng(4)
    L = 30 * R
    H = np.diag([L, 1.1 * L, 0.9 * L])
    x = np.array([L / 2, 0.55 * L, 0.45 * L]) + rng.uniform(-2.2 * R, 2.2 * R, (20, 3))
    radii = np.full(len(x), R)
    c = P.find_contacts(x, H, radii)
    assert len(c) > 10 and not np.any(c.n)
    A, cen = np.diag([L, 1.1 * L, 0.9 * L]), np.diag(H) / 2
    pts, nrm = geometry.walls(A, cen)
    law = kernel.Law(N_H, N_H)
    kc = kernel.find_contacts(x, radii, kernel.candidate_pairs(x, radii, 0.1 * R), pts, nrm)
    assert kc.n_pw == 0 and kc.n_pp == len(c)
    assert P.energy(c, N_H) == pytest.approx(sum(kernel.energies(kc, law)), rel=1e-12)
    np.testing.assert_allclose(P.gradient(c, N_H), kernel.gradient(kc, law), rtol=1e-10,
                               atol=1e-12 * np.abs(P.gradient(c, N_H)).max())
    Hp, Hk = P.hessian(c, N_H).toarray(), kernel.hessian(kc, law).toarray()
    np.testing.assert_allclose(Hp, Hk, atol=1e-10 * np.abs(Hk).max())
    sp_, sk = P.strain_derivatives(c, N_H), kernel.strain_derivatives(kc, law, x, cen, pts, nrm)
    np.testing.assert_allclose(sp_.phi_e, sk.phi_e, rtol=1e-10)
    np.testing.assert_allclose(sp_.phi_ee, sk.phi_ee, rtol=1e-10,
                               atol=1e-12 * np.abs(sk.phi_ee).max())
    np.testing.assert_allclose(sp_.xi, sk.xi, atol=1e-10 * np.abs(sk.xi).max())


def test_compiled_energy_gradient_matches_numpy():
    if not P.COMPILED:
        pytest.skip("numba not installed")
    H, x = _random_overlapping(seed=5)
    radii = np.full(len(x), R)
    pairs = P.candidate_pairs(x, H, radii, 0.3 * R)
    e, g, f_sum, count = P.energy_gradient_compiled(x, radii, pairs, pairs.n @ H.T, N_H)
    E0, g0 = P.energy_gradient(x, H, radii, N_H)
    c = P.find_contacts(x, H, radii)
    assert e == pytest.approx(E0, rel=1e-12) and count == len(c)
    assert f_sum == pytest.approx(float(np.sum(P.contact_forces(c, N_H))), rel=1e-12)
    np.testing.assert_allclose(g, g0, atol=1e-12 * np.abs(g0).max())
    for backend in ("numpy", "compiled"):
        s = P.PeriodicSystem(radii, N_H, H, backend=backend)
        Es, gs = s.fun(x.ravel())
        assert Es == pytest.approx(E0, rel=1e-12)
        np.testing.assert_allclose(gs, g0.ravel(), atol=1e-12 * np.abs(g0).max())


# --------------------------------------------------------------------------
# minimum image and wrapping

def _brute_energy(x, H, radii, reach=2):
    """Energy summed over every image n in {-reach..reach}^3 of every pair (and of each
    sphere with its own images), no minimum-image convention."""
    E = 0.0
    ns = np.array(list(itertools.product(range(-reach, reach + 1), repeat=3)))
    shifts = ns @ H.T
    for i in range(len(x)):
        for j in range(i, len(x)):
            d = np.linalg.norm(x[j] - x[i] + shifts, axis=1)
            if i == j:
                d = d[np.any(ns != 0, axis=1)]
                E += 0.5 * float(np.sum(hertz.energy(N_H, 2 * R - d)))
            else:
                E += float(np.sum(hertz.energy(N_H, radii[i] + radii[j] - d)))
    return E


@pytest.mark.parametrize("kind", ["face", "edge", "corner"])
def test_minimum_image_across_every_face_edge_and_corner(kind):
    """Two spheres touching only through the image n: every n with 1 (faces, 6), 2 (edges,
    12) or 3 (corners, 8) non-zero components, in the sheared cell."""
    H = SHEAR * 5 * R
    order = {"face": 1, "edge": 2, "corner": 3}[kind]
    shifts = [np.array(n) for n in itertools.product((-1, 0, 1), repeat=3)
              if np.count_nonzero(n) == order]
    assert len(shifts) == {1: 6, 2: 12, 3: 8}[order]
    radii = np.full(2, R)
    g = 1e-3 * R
    for n in shifts:
        t = (2 * R - g) / np.linalg.norm(H @ n)            # fractional step along n
        s0 = np.where(n > 0, 1 - t / 2, np.where(n < 0, t / 2, 0.4))
        s1 = s0 + n * t                                      # outside the cell along n ...
        x = np.array([s0, s1 - np.floor(s1)]) @ H.T          # ... wrapped back in
        assert np.all((P.to_fractional(x, H) >= 0) & (P.to_fractional(x, H) < 1))
        assert np.linalg.norm(x[1] - x[0]) > 2 * R           # touching only through the image
        c = P.find_contacts(x, H, radii)
        assert len(c) == 1, n
        assert c.g[0] == pytest.approx(g, rel=1e-9)
        np.testing.assert_allclose(c.l[0], H @ n * t, rtol=1e-9, atol=1e-12 * R)
        E, grad = P.energy_gradient(x, H, radii, N_H)
        assert E == pytest.approx(float(hertz.energy(N_H, g)), rel=1e-9)
        assert E == pytest.approx(_brute_energy(x, H, radii), rel=1e-12)
        # the force pushes sphere 1 away from sphere 0 along the image vector
        u = H @ n / np.linalg.norm(H @ n)
        np.testing.assert_allclose(-grad[1], float(hertz.force(N_H, g)) * u, rtol=1e-8)
        np.testing.assert_allclose(grad[0], -grad[1], rtol=1e-12)


def test_energy_equals_the_sum_over_all_images():
    H, x = _random_overlapping(seed=11, n=40)
    radii = np.full(len(x), R)
    assert P.energy_gradient(x, H, radii, N_H)[0] == pytest.approx(
        _brute_energy(x, H, radii), rel=1e-12)


def test_a_cell_too_small_for_minimum_image_is_refused():
    H = np.eye(3) * 3.9 * R          # half its width is below 2 R
    with pytest.raises(ValueError, match="minimum image"):
        P.candidate_pairs(np.zeros((2, 3)), H, np.full(2, R))
    with pytest.raises(ValueError, match="too small"):
        P.PeriodicSystem(np.full(2, R), N_H, H)


def test_a_sphere_moved_through_a_face_changes_nothing(packing):
    s, x = packing
    radii = s.radii
    base = P.tangent(x, s.H, radii, N_H)
    E0, g0 = P.energy_gradient(x, s.H, radii, N_H)
    # the gradient of the relaxed packing is round-off: compare forces on the force scale
    fscale = float(np.mean(P.contact_forces(P.find_contacts(x, s.H, radii), N_H)))
    H0 = P.hessian(P.find_contacts(x, s.H, radii), N_H).toarray()
    # 1. a whole cell vector, through each face, and everything wrapped into the cell
    variants = []
    for a in range(3):
        y = x.copy()
        y[a * 7] += s.H[:, a] * (1 if a != 1 else -1)
        variants.append(y)
    variants.append(P.wrap(x, s.H))
    for y in variants:
        E, g = P.energy_gradient(y, s.H, radii, N_H)
        assert E == pytest.approx(E0, rel=1e-13)
        np.testing.assert_allclose(g, g0, atol=1e-10 * fscale)
        Hy = P.hessian(P.find_contacts(y, s.H, radii), N_H).toarray()
        np.testing.assert_allclose(Hy, H0, atol=1e-9 * np.abs(H0).max())
        t = P.tangent(y, s.H, radii, N_H)
        assert rel(t.C, base.C) < 1e-9
    # 2. a sphere near a face pushed continuously through it: the neighbour list built
    #    before the move (unwrapped shifts) and a fresh search of the wrapped positions
    #    give the same energy and forces
    frac = P.to_fractional(x, s.H)
    frac -= np.floor(frac)                          # (x itself need not lie in the cell)
    p = int(np.argmin(frac[:, 0]))                  # the sphere nearest a face s_1 = integer
    sysn = P.PeriodicSystem(radii, N_H, s.H)
    sysn.fun(x.ravel())
    builds = sysn.builds
    y = x.copy()
    y[p] -= s.H[:, 0] * (frac[p, 0] + 1e-4)         # just through the face
    assert np.linalg.norm(y[p] - x[p]) < 0.5 * sysn.skin
    E1, g1 = sysn.fun(y.ravel())
    assert sysn.builds == builds                    # no rebuild: the list's shifts did it
    Ew, gw = P.energy_gradient(P.wrap(y, s.H), s.H, radii, N_H)
    assert E1 == pytest.approx(Ew, rel=1e-12)
    np.testing.assert_allclose(g1, gw.ravel(), atol=1e-10 * fscale)
    assert np.abs(gw).max() > 1e-3 * fscale         # the move did load the sphere


def test_deform_keeps_fractional_coordinates_and_maps_pair_vectors():
    H, x = _random_overlapping(seed=2)
    de = strain_tensor([1e-2, -5e-3, 2e-3, 4e-3, -3e-3, 6e-3])
    H2, x2 = P.deform(H, x, de)
    F = np.eye(3) - de
    np.testing.assert_allclose(P.to_fractional(x2, H2), P.to_fractional(x, H), atol=1e-12)
    radii = np.full(len(x), R)
    c = P.find_contacts(x, H, radii, P.candidate_pairs(x, H, radii, 0.3 * R))
    pairs = P.Pairs(c.i, c.j, c.n)
    l2 = x2[pairs.j] - x2[pairs.i] + pairs.n @ H2.T
    np.testing.assert_allclose(l2, c.l @ F.T, atol=1e-12 * R)
    assert P.cell_volume(H2) == pytest.approx(P.cell_volume(H) * np.linalg.det(F), rel=1e-12)


# --------------------------------------------------------------------------
# the exact tangent: FCC crystal

def _fcc_cubic(m, d):
    """m^3 conventional cubic cells (4 m^3 spheres) of nearest-neighbour distance d."""
    from gma.jamming_periodic import fcc
    return fcc(m, d)


def _fcc_rhombohedral(m, d):
    """m^3 primitive cells (m^3 spheres) of FCC: a sheared (non-orthogonal) cell."""
    a = np.sqrt(2) * d
    prim = 0.5 * a * np.array([[0, 1, 1], [1, 0, 1], [1, 1, 0]]).T   # columns a1, a2, a3
    s = np.array(list(itertools.product(range(m), repeat=3))) / m
    H = m * prim
    return s @ H.T, H


def fcc_closed_form(d):
    """The exact tangent (6, 6) Pa of FCC Hertz spheres of radius R at nearest-neighbour
    distance d < 2 R, the non-affine part being zero (every sphere is a centre of
    inversion, so Xi sums to zero on each).  Per sphere 6 contacts along the six
    <110>/sqrt2 directions u, with f = n_H g^1.5, k = 3/2 n_H g^0.5, g = 2 R - d; the Born
    sum C = (1 / V) sum k d^2 u u u u - f d (sym(delta u u) - u u u u) over the contacts,
    V = N d^3 / sqrt 2, with sum_6 u1^4 = 1, sum_6 u1^2 u2^2 = 1/2, sum_6 u1^2 = 2:
    C11 = sqrt2 (k/d - f/d^2), C12 = (k/d + f/d^2) / sqrt2, C44 = (k/d - f/d^2) / sqrt2,
    cubic (C11 = C22 = C33, C12 = C13 = C23, C44 = C55 = C66, the rest 0); the stress is
    2 sqrt2 f / d^2 I (compression).  The Cauchy relation C12 = C44 holds only at f = 0."""
    g = 2 * R - d
    f, k = float(hertz.force(N_H, g)), float(hertz.stiffness(N_H, g))
    c11 = np.sqrt(2) * (k / d - f / d ** 2)
    c12 = (k / d + f / d ** 2) / np.sqrt(2)
    c44 = (k / d - f / d ** 2) / np.sqrt(2)
    C = np.zeros((6, 6))
    C[:3, :3] = c12
    C[[0, 1, 2], [0, 1, 2]] = c11
    C[[3, 4, 5], [3, 4, 5]] = c44
    return C, 2 * np.sqrt(2) * f / d ** 2


@pytest.mark.parametrize("lattice", ["cubic", "rhombohedral"])
@pytest.mark.parametrize("compression", [1e-4, 3e-3])
def test_fcc_tangent_equals_its_closed_form(lattice, compression):
    d = 2 * R * (1 - compression)                 # every nearest-neighbour contact loaded
    x, H = _fcc_cubic(2, d) if lattice == "cubic" else _fcc_rhombohedral(3, d)
    t = P.tangent(x, H, np.full(len(x), R), N_H)
    assert t.converged and t.flags == [], t.flags
    assert t.n_contacts == 6 * len(x) and t.n_rattlers == 0
    C, p = fcc_closed_form(d)
    assert rel(t.C, C) < 1e-10
    np.testing.assert_allclose(t.sigma, p * np.eye(3), rtol=1e-10, atol=1e-10 * p)
    # the non-affine part vanishes: Xi is zero on every sphere
    sd = P.strain_derivatives(P.find_contacts(x, H, np.full(len(x), R)), N_H)
    assert np.abs(sd.xi).max() < 1e-10 * float(hertz.stiffness(N_H, 2 * R - d)) * d
    assert tensor_norm(t.nonaffine) < 1e-12 * tensor_norm(C)
    # the prestress terms are resolved: without them (f = 0 in the closed form) C is off
    # by ~ f / (k d) = 2/3 of the compression, eight decades above the agreement
    k = float(hertz.stiffness(N_H, 2 * R - d))
    C_no_f = np.zeros((6, 6))
    C_no_f[:3, :3] = k / d / np.sqrt(2)
    C_no_f[[0, 1, 2], [0, 1, 2]] = np.sqrt(2) * k / d
    C_no_f[[3, 4, 5], [3, 4, 5]] = k / d / np.sqrt(2)
    assert rel(C_no_f, C) > 0.3 * compression


def test_fcc_tangent_against_finite_differences_of_the_relaxed_energy():
    d = 2 * R * (1 - 2e-3)
    x, H = _fcc_rhombohedral(3, d)
    s = P.PeriodicSystem(np.full(len(x), R), N_H, H)
    C, _ = fcc_closed_form(d)
    t = s.tangent(x)
    # h = 1e-6 is 5e-4 of the contact strain 2e-3: truncation ~ (h / 2e-3)^2 ~ 3e-7, and
    # round-off of the energies ~ 1e-16 E / (C V h^2) ~ 1e-16 / (h / 2e-3)^2 ~ 4e-10
    Cfd = _fd_tangent_from_energies(s, x, 1e-6, tol=1e-10)
    assert rel(Cfd, C) < 1e-5
    assert rel(t.C, C) < 1e-10


# --------------------------------------------------------------------------
# the exact tangent: random packings

def test_random_packing_tangent_report(packing):
    s, x = packing
    t = s.tangent(x)
    assert t.converged and t.flags == [], t.flags
    assert t.equilibrium_residual < 1e-11 and t.solve_residual < 1e-10
    assert t.asymmetry < 1e-10                       # Xi^T H^-1 Xi is symmetric
    np.testing.assert_allclose(t.C, t.C.T, atol=1e-12 * np.abs(t.C).max())
    # a packing: the non-affine relaxation matters (a fifth to a half of the affine part)
    assert 0.1 < tensor_norm(t.nonaffine) / tensor_norm(t.affine) < 0.9
    assert t.response.shape == (len(x), 3, 6) and not t.response[t.pinned].any()
    # ... and a pseudo-inverse (dense; matscipy drops the three lowest eigenvectors) agrees
    # with holding one sphere
    c = P.find_contacts(x, s.H, s.radii)
    rat = P.rattlers(c)
    cn = c.select(~(rat[c.i] | rat[c.j]))
    Hd = P.hessian(cn, N_H, free=~rat).toarray()
    Xi = P.strain_derivatives(cn, N_H).xi[~rat].reshape(-1, 6)
    w, v = np.linalg.eigh(Hd)
    assert np.all(np.abs(w[:3]) < 1e-9 * w[-1]) and w[3] > 1e-9 * w[-1]
    Kna = (Xi.T @ v[:, 3:]) @ np.diag(1 / w[3:]) @ (v[:, 3:].T @ Xi)
    assert rel(P.to_voigt(Kna, s.volume), t.nonaffine) < 1e-8


@pytest.mark.slow
def test_random_packing_tangent_against_finite_differences_of_the_relaxed_energy(packing):
    """C against central second differences of the relaxed energy over the 21 probes (each
    strained cell relaxed to a residual of 1e-12), divided by V, at h = 3e-6.

    Error budget, measured on this packing (200 spheres, no rattlers, 707 contacts, mean
    overlap 0.7 % of the diameter, the smallest 0.05 %): round-off of the energies (1e-16 E
    against an energy change 1/2 C V h^2) gives 1.5e-4 (1e-7 / h)^2 (1.5e-4 at h = 1e-7,
    1.7e-6 at 1e-6), the truncation of the differences 2.3e-6 (h / 1e-5)^2 (the least
    loaded contacts, whose Hertz stiffness varies fastest); what the relaxation leaves,
    ~ residual^2 E = 1e-24 E, is negligible.  At h = 3e-6 that is ~4e-7.  The tolerance
    1e-4 leaves a factor 250 for other platforms and packings and is still far below the
    prestress (geometric) terms the tangent must get right, f / (k d) ~ sigma / C ~ 5e-3
    (checked below), and the non-affine part (half the affine one).
    """
    s, x = packing
    t = s.tangent(x)
    err = rel(_fd_tangent_from_energies(s, x, 3e-6), t.C)
    assert err < 1e-4, err
    c = P.find_contacts(x, s.H, s.radii)
    f = P.contact_forces(c, N_H)
    assert np.median(f / (hertz.stiffness(N_H, c.g) * c.d)) > 20 * 1e-4
    assert np.trace(t.sigma) / 3 / tensor_norm(t.C) > 20 * 1e-4


@pytest.mark.slow
def test_isotropic_compression_keeps_the_tangent_symmetric():
    """Isotropic compression of a random packing, relaxed at every step: at each energy
    minimum the matrix of derivatives d/de_l of the first derivatives dE*/de_k of the
    relaxed energy (central differences of the exact strain gradient over the relaxed
    strained states, h = 1e-6) is symmetric, C_kl = C_lk, and equals the tangent.  The
    tangent of the Cauchy stress of the same states is not symmetric: it carries the stress
    terms of cauchy_stress_tangent, which the test resolves."""
    n, phi = 200, 0.64
    L = (n * 4 / 3 * np.pi * R ** 3 / phi) ** (1 / 3)
    s, x = _packing(n, phi, seed=3, H=np.eye(3) * L)
    h = 1e-6
    for step in range(3):
        x = s.deform(x, 4e-3 * np.eye(3))
        r = s.relax(x, 1e-12, NewtonOptions(max_iterations=200, first_order_until=1e-3))
        assert r.converged, r.message
        x = r.x.reshape(n, 3)
        t = s.tangent(x)
        assert t.converged, t.flags
        K = np.zeros((6, 6))
        T = np.zeros((6, 6))
        for m in range(6):
            e = np.zeros(6)
            e[m] = h
            cols = []
            for sign in (1, -1):
                _, s2, x2 = _relaxed_energy(s, x, sign * e)
                c2 = s2.contacts(x2)
                cols.append((P.strain_gradient(c2, N_H, np.eye(3) - strain_tensor(sign * e)),
                             P.stress_voigt(P.stress(c2, N_H, s2.volume))))
            K[:, m] = (cols[0][0] - cols[1][0]) / (2 * h)
            T[:, m] = (cols[0][1] - cols[1][1]) / (2 * h) / VOIGT_WEIGHTS[m]
        Cfd = P.to_voigt(K, s.volume)
        # measured 4e-6 .. 4e-8 (truncation O(h^2), round-off 1e-16 / h)
        assert rel(Cfd, Cfd.T) < 1e-4
        assert rel(Cfd, t.C) < 1e-4
        Ct = P.cauchy_stress_tangent(t.C, t.sigma)
        assert rel(T, Ct) < 1e-4
        assert rel(T, T.T) > 1e-3 and rel(T, t.C) > 1e-2     # the stress terms, resolved


def test_unjammed_and_unrelaxed_states_are_flagged():
    rng = np.random.default_rng(0)
    H = np.eye(3) * 40 * R
    x = rng.uniform(0, 1, (20, 3)) @ H.T
    t = P.tangent(x, H, np.full(20, R), N_H)
    if t.n_contacts:
        pytest.skip("random dilute configuration happens to touch")
    assert t.flags == ["unjammed"] and t.converged and not t.C.any()
    Hc, xc = _random_overlapping()
    t = P.tangent(xc, Hc, np.full(len(xc), R), N_H)
    assert "not_equilibrium" in t.flags and not t.converged


def test_rattlers_match_contact_statistics(packing):
    s, x = packing
    rec = s.measure(x)["contacts"]
    st = geometry.contact_statistics(rec["id1"], rec["id2"], len(x))
    assert st["n_rattlers"] == int(P.rattlers(s.contacts(x)).sum())
    m = s.measure(x)
    assert m["residual"] < 1e-11 and m["n_contacts"] == len(rec["id1"])
    np.testing.assert_allclose(m["sigma"], s.tangent(x).sigma, rtol=1e-12)


@pytest.mark.parametrize("shape", ["cube", "sheared", "two_cells_a_side", "polydisperse"])
def test_cell_list_pairs_equal_the_k_d_tree_pairs(shape):
    """The compiled cell list (candidate_pairs) gives the k-d trees' list over the 27 images
    (tree_pairs), in the same order, with the same image shifts: unwrapped positions in cubic,
    sheared and narrow cells (two cells of the cutoff a side, where both neighbour cells across
    a face are the same cell and only the image tells them apart), mono- and polydisperse."""
    rng = np.random.default_rng({"cube": 1, "sheared": 2, "two_cells_a_side": 3,
                                 "polydisperse": 4}[shape])
    n = 40 if shape == "two_cells_a_side" else 700
    radii = np.full(n, R) * (rng.uniform(0.8, 1.2, n) if shape == "polydisperse" else 1.0)
    skin = 0.4 * R
    side = 2.5 * (2 * radii.max() + skin) if shape == "two_cells_a_side" else \
        (np.sum(4 / 3 * np.pi * radii ** 3) / 0.6) ** (1 / 3)
    H = np.diag([side, 1.05 * side, 0.95 * side])
    if shape == "sheared":
        H[0, 1], H[1, 2], H[0, 2] = 0.25 * side, -0.1 * side, 0.05 * side
    x = rng.uniform(-0.5, 1.5, (n, 3)) @ H.T          # unwrapped: shifts carry the images
    ref = P.tree_pairs(x, H, radii, skin)
    got = P.candidate_pairs(x, H, radii, skin)
    assert len(ref) > n // 4
    np.testing.assert_array_equal(got.i, ref.i)
    np.testing.assert_array_equal(got.j, ref.j)
    np.testing.assert_array_equal(got.n, ref.n)
    w = np.floor(P.to_fractional(x, H)).astype(np.int64)
    assert np.any(got.n != w[got.i] - w[got.j])         # some pairs meet across a face
