"""gma.pma.compiled (the numba energy and gradient) against the numpy kernel, and the
minimiser's own L-BFGS against scipy's L-BFGS-B."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gma import geometry
from gma.conventions import strain_tensor
from gma.pma import compiled, driver, kernel
from gma.pma.minimize import FIRST_ORDER, NEEDS_HESSIAN, FireOptions, NewtonOptions, minimize
from gma.pma.system import System

E_, NU, R = 7e9, 0.3, 250e-6
LAW = kernel.Law.from_material(E_, NU, R)


def _sheared_packing(tiny_packing, strain=0.03, shear=0.01):
    """The tiny packing compressed and sheared affinely (overlaps everywhere, tilted walls)."""
    pk = tiny_packing
    A0 = np.diag(pk.box)
    c0 = 0.5 * np.asarray(pk.box, dtype=float)
    e = strain_tensor([0.0, 0.0, strain, shear, 0.0, 0.0])
    A, c, x = geometry.deform(A0, c0, pk.positions, e, "tilt")
    pts, nrm = geometry.walls(A, c)
    return x, pts, nrm, c


@pytest.mark.parametrize("polydisperse", [False, True])
def test_compiled_energy_and_gradient_equal_the_numpy_kernel(tiny_packing, polydisperse):
    x, pts, nrm, c = _sheared_packing(tiny_packing)
    radii = np.full(len(x), R)
    if polydisperse:
        radii = radii * np.random.default_rng(3).uniform(0.9, 1.1, len(x))
    law = kernel.Law(LAW.n_pp, 0.7 * LAW.n_pw)     # distinct wall constant: no mix-up passes
    pairs = kernel.candidate_pairs(x, radii, 0.4 * R)
    cc = kernel.find_contacts(x, radii, pairs, pts, nrm)
    assert cc.n_pp > 50 and cc.n_pw > 10
    epp, epw = kernel.energies(cc, law)
    g = kernel.gradient(cc, law)
    f, fw = kernel.contact_forces(cc, law)
    cpp, cpw, cg, f_sum, count = compiled.energy_gradient(x, radii, pairs[:, 0], pairs[:, 1],
                                                          pts, nrm, law.n_pp, law.n_pw)
    assert cpp == pytest.approx(epp, rel=1e-12)
    assert cpw == pytest.approx(epw, rel=1e-12)
    np.testing.assert_allclose(cg, g, rtol=0, atol=1e-12 * np.abs(g).max())
    assert count == cc.n_pp + cc.n_pw
    assert f_sum == pytest.approx(f.sum() + fw.sum(), rel=1e-12)


def _one_pass_sums(x, radii, i0, j0, shift, law_energy, law_force):
    """The pair sums as a single loop with a branch per candidate pair makes them, in plain
    Python floats (IEEE doubles, as the compiled kernels without fastmath): energy, gradient,
    force sum, contact count."""
    grad = np.zeros((len(x), 3))
    e = f_sum = 0.0
    count = 0
    for k in range(len(i0)):
        i, j = int(i0[k]), int(j0[k])
        l = [float(x[j, a] - x[i, a] + shift[k, a]) for a in range(3)]
        rs = float(radii[i] + radii[j])
        d2 = l[0] * l[0] + l[1] * l[1] + l[2] * l[2]
        if d2 >= rs * rs:
            continue
        d = float(np.sqrt(d2))
        g = rs - d
        e += law_energy(g)
        f = law_force(g)
        f_sum += f
        count += 1
        f = f / d
        for a in range(3):
            grad[i, a] += f * l[a]
            grad[j, a] -= f * l[a]
    return e, grad, f_sum, count


@pytest.mark.parametrize("cell", ["walls", "periodic"])
def test_two_pass_kernels_sum_as_one_pass_with_a_branch(tiny_packing, cell):
    """The compiled kernels find the contacts in one pass and apply the law in a second (no
    branch per candidate); their sums are those of one pass with a branch, bit for bit."""
    from gma import hertz
    from gma.pma import periodic
    x, pts, nrm, _ = _sheared_packing(tiny_packing, strain=0.05)
    radii = np.full(len(x), R) * np.random.default_rng(5).uniform(0.9, 1.1, len(x))
    if cell == "walls":
        pairs = kernel.candidate_pairs(x, radii, 0.4 * R)
        i0, j0, shift = pairs[:, 0], pairs[:, 1], np.zeros((len(pairs), 3))
        none = np.zeros((0, 3))
        epp, _, grad, f_sum, count = compiled.energy_gradient(x, radii, i0, j0, none, none,
                                                              LAW.n_pp, LAW.n_pw)
        got = (epp, grad, f_sum, count)
        ref = _one_pass_sums(x, radii, i0, j0, shift, lambda g: g * g * np.sqrt(g),
                             lambda g: LAW.n_pp * g * np.sqrt(g))
        ref = (0.4 * LAW.n_pp * ref[0],) + ref[1:]
    else:
        H = np.diag(tiny_packing.box) * 0.97
        pc = periodic.candidate_pairs(x, H, radii, 0.4 * R)
        i0, j0, shift = pc.i, pc.j, pc.n @ H.T
        got = periodic.energy_gradient_compiled(x, radii, pc, shift, LAW.n_pp)
        ref = _one_pass_sums(x, radii, i0, j0, shift, lambda g: hertz.energy(LAW.n_pp, g),
                             lambda g: hertz.force(LAW.n_pp, g))
    assert ref[3] > 100 and 0 < ref[3] < len(i0)           # contacts and candidates apart
    assert got[0] == ref[0] and got[2] == ref[2] and got[3] == ref[3]
    np.testing.assert_array_equal(got[1], ref[1])


@pytest.mark.parametrize("polydisperse", [False, True])
def test_cell_list_pairs_equal_the_k_d_tree_pairs(tiny_packing, polydisperse):
    """kernel.candidate_pairs (the compiled cell list) equals kernel.tree_pairs (scipy's
    cKDTree) pair for pair and in order, on the compressed tiny packing and on spheres spread
    over a long flat box (one cell across its thin side)."""
    x, _, _, _ = _sheared_packing(tiny_packing, strain=0.05)
    rng = np.random.default_rng(8)
    flat = rng.uniform(0, 1, (400, 3)) * np.array([60 * R, 40 * R, 2.5 * R])
    for y in (x, flat):
        radii = np.full(len(y), R) * (rng.uniform(0.8, 1.2, len(y)) if polydisperse else 1.0)
        ref = kernel.tree_pairs(y, radii, 0.4 * R)
        assert len(ref) > len(y) // 4
        np.testing.assert_array_equal(kernel.candidate_pairs(y, radii, 0.4 * R), ref)


def test_wall_lists_give_the_sums_over_every_particle_bit_for_bit(tiny_packing):
    """The wall candidates of a configuration, then every particle moved by up to skin / 2
    (the neighbour list's limit): the listed wall loop gives the full loop's energies,
    gradient, force sum and count exactly, and leaves out most particles."""
    x, pts, nrm, _ = _sheared_packing(tiny_packing, strain=0.05)
    radii = np.full(len(x), R)
    skin = 0.4 * R
    lists = compiled.wall_candidates(x, radii, pts, nrm, skin)
    rng = np.random.default_rng(11)
    step = rng.normal(size=x.shape)
    step *= (0.4999 * skin / np.linalg.norm(step, axis=1))[:, None]
    for y in (x, x + step, x - step):
        pairs = kernel.candidate_pairs(y, radii, skin)
        full = compiled.energy_gradient(y, radii, pairs[:, 0], pairs[:, 1], pts, nrm,
                                        LAW.n_pp, 0.7 * LAW.n_pw)
        listed = compiled.energy_gradient(y, radii, pairs[:, 0], pairs[:, 1], pts, nrm,
                                          LAW.n_pp, 0.7 * LAW.n_pw, lists)
        assert full[0] == listed[0] and full[1] == listed[1] and full[3] == listed[3]
        assert full[4] == listed[4] and full[1] > 0
        np.testing.assert_array_equal(full[2], listed[2])
    assert len(lists[1]) < 0.7 * len(pts) * len(x)


def test_compiled_rebuild_test_is_the_numpy_one():
    """NeighbourList with the compiled early-exit test rebuilds at the same moves as numpy's."""
    rng = np.random.default_rng(2)
    x = rng.uniform(0, 10 * R, (200, 3))
    radii = np.full(200, R)
    a = kernel.NeighbourList(0.4 * R)
    b = kernel.NeighbourList(0.4 * R, compiled.moved_beyond)
    for k in range(60):
        x = x + rng.normal(scale=0.02 * R, size=x.shape)
        a.get(x, radii)
        b.get(x, radii)
        assert a.builds == b.builds
        np.testing.assert_array_equal(a.pairs, b.pairs)
    assert a.builds > 3


def test_compiled_kernel_of_a_configuration_without_contacts():
    x = np.array([[0.0, 0.0, 0.0], [5 * R, 0.0, 0.0]])
    epp, epw, g, f_sum, count = compiled.energy_gradient(
        x, np.full(2, R), np.array([0]), np.array([1]), np.zeros((0, 3)), np.zeros((0, 3)),
        LAW.n_pp, LAW.n_pw)
    assert (epp, epw, f_sum, count) == (0.0, 0.0, 0.0, 0)
    assert not g.any()


def test_system_backends_give_the_same_relaxed_state(tiny_scene, tiny_packing):
    """A small increment (1e-3) from a jammed equilibrium (eps33 = 0.10) relaxed with either
    backend: the same minimum (energy to 1e-9, positions to 1e-6 R) and the residual the
    minimiser saw equals the one measured from the contacts.  (From far off, e.g. the
    unjammed packing straight to 0.10, round-off alone can pick a different minimum.)"""
    law = kernel.Law.from_scene(tiny_scene)
    A0, c0, _, _ = driver.compaction_die(tiny_scene.box0, 0.0)
    A1, c1, pts1, nrm1 = driver.compaction_die(tiny_scene.box0, 0.10)
    s = System(tiny_packing.radii, law, pts1, nrm1, c1, backend="numpy")
    r1 = driver.relax_increment(s, driver.map_to_die(A0, c0, tiny_packing.positions, A1, c1),
                                tiny_scene)
    assert r1.converged
    A, c, pts, nrm = driver.compaction_die(tiny_scene.box0, 0.101)
    x0 = driver.map_to_die(A1, c1, r1.x.reshape(-1, 3), A, c)
    out = {}
    for backend in System.BACKENDS:
        s = System(tiny_packing.radii, law, pts, nrm, c, backend=backend)
        r = driver.relax_increment(s, x0, tiny_scene)
        assert r.converged, (backend, r.message)
        m = s.measure(r.x, geometry.volume(A))
        assert r.residual == pytest.approx(m["residual"], rel=1e-9)
        out[backend] = r
    a, b = out["compiled"], out["numpy"]
    assert a.energy == pytest.approx(b.energy, rel=1e-9)
    assert np.abs(a.x - b.x).max() < 1e-6 * R


def test_system_rejects_an_unknown_backend():
    pts, nrm = geometry.walls(np.eye(3) * 1e-2, np.full(3, 5e-3))
    with pytest.raises(ValueError, match="backend 'fortran' is not one of"):
        System(np.full(2, R), LAW, pts, nrm, np.full(3, 5e-3), backend="fortran")


def _rosenbrock(n=40):
    def fun(x):
        a, b = x[:-1], x[1:]
        E = float(np.sum(100.0 * (b - a * a) ** 2 + (1 - a) ** 2))
        g = np.zeros_like(x)
        g[:-1] = -400.0 * a * (b - a * a) - 2.0 * (1 - a)
        g[1:] += 200.0 * (b - a * a)
        return E, g
    return fun


def _rosenbrock_hessian(x, dofs=None):
    """The exact (tridiagonal) Hessian of _rosenbrock: FIRE takes its time step from it."""
    import scipy.sparse as sp
    a, b = x[:-1], x[1:]
    diag = np.zeros_like(x)
    diag[:-1] = 1200.0 * a * a - 400.0 * b + 2.0
    diag[1:] += 200.0
    off = -400.0 * a
    return sp.diags([off, diag, off], [-1, 0, 1], format="csc")


def test_rosenbrock_hessian_is_the_gradient_s_derivative():
    fun = _rosenbrock()
    x = np.linspace(-0.7, 1.3, 40)
    H = _rosenbrock_hessian(x).toarray()
    h = 1e-6
    fd = np.array([(fun(x + h * e)[1] - fun(x - h * e)[1]) / (2 * h) for e in np.eye(40)])
    np.testing.assert_allclose(H, fd, rtol=1e-6, atol=1e-4)


@pytest.mark.parametrize("method", sorted(FIRST_ORDER))
def test_first_order_methods_find_the_rosenbrock_minimum(method):
    """Each first-order method alone (no Newton: max_iterations=0) reaches the minimum of a
    40-dimensional Rosenbrock valley, reports its evaluations and keeps to its budget."""
    fun = _rosenbrock()
    x0 = np.full(40, -0.5)
    # FIRE needs the curvature for its time step; the others ignore it
    hess = _rosenbrock_hessian if method in NEEDS_HESSIAN else None
    options = NewtonOptions(max_iterations=0, first_order_until=1e-8,
                            first_order_iterations=20000, block=1, first_order=method)
    res = minimize(fun, hess, x0, lambda x, g: float(np.abs(g).max()), 1e-8, options,
                   x_scale=1.0)
    assert res.converged, res.message
    np.testing.assert_allclose(res.x, 1.0, atol=1e-6)
    assert 0 < res.fallback_iterations <= 20000
    short = minimize(fun, hess, x0, lambda x, g: float(np.abs(g).max()), 1e-8,
                     replace(options, first_order_iterations=50), x_scale=1.0)
    # scipy's L-BFGS-B checks its budget between iterations, so it may end a line search past it
    assert not short.converged
    assert short.fallback_iterations <= 50 + (5 if method == "scipy-lbfgsb" else 0)
    assert short.energy < fun(x0)[0]


def test_minimize_rejects_an_unknown_first_order_method():
    with pytest.raises(ValueError, match="first_order 'newton-cg' is not one of"):
        NewtonOptions(first_order="newton-cg")


@pytest.mark.parametrize("cls, knobs, message", [
    (NewtonOptions, {"max_iterations": -1}, "max_iterations = -1 is negative"),
    (NewtonOptions, {"first_order_stall": -5}, "first_order_stall = -5 is negative"),
    (NewtonOptions, {"block": 0}, "block = 0, at least 1"),
    (NewtonOptions, {"lbfgs_memory": 0}, "lbfgs_memory = 0, at least 1"),
    (NewtonOptions, {"first_order_until": -1e-5}, "first_order_until = -1e-05"),
    (FireOptions, {"max_iterations": -1}, "max_iterations = -1 is negative"),
    (FireOptions, {"f_dec": 1.5}, "f_dec = 1.5"),
])
def test_options_reject_values_out_of_range(cls, knobs, message):
    with pytest.raises(ValueError, match=message):
        cls(**knobs)
