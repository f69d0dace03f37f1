"""gma.pma.minimize and the hard cases of the engine: contact onset, rattlers,
an unjammed state, huge overlaps near relative density 0.99."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from gma import geometry, hertz
from gma.conventions import strain_tensor
from gma.pma import driver, kernel
from gma.pma import minimize as minimize_mod
from gma.pma.minimize import NewtonOptions, minimize
from gma.pma.system import System

E_, NU, R = 7e9, 0.3, 250e-6
LAW = kernel.Law.from_material(E_, NU, R)
TOL = 1e-9


def _box_system(lx, ly, lz, radii):
    A, c = np.diag([lx, ly, lz]), np.array([lx, ly, lz]) / 2
    pts, nrm = geometry.walls(A, c)
    return A, c, System(np.asarray(radii, float), LAW, pts, nrm, c)


def test_minimize_knows_no_physics_quadratic_and_nonconvex():
    """A separable quartic-with-negative-curvature start: Newton with the
    Levenberg shift lands on the minimum; the result object reports it."""
    target = np.linspace(-1, 1, 30)

    def fun(x):
        d = x - target
        return float(np.sum(d ** 4 - 0.5 * d ** 2)), 4 * d ** 3 - d

    def hess(x, dofs):
        d = (x - target)[dofs]
        return sp.diags(12 * d ** 2 - 1.0, format="csc")

    res = minimize(fun, hess, target + 0.05, lambda x, g: float(np.abs(g).max()), 1e-12,
                   NewtonOptions(block=1))
    assert res.converged and res.residual <= 1e-12
    np.testing.assert_allclose(np.abs(res.x - target), 0.5, rtol=1e-9)   # minima at |d| = 1/2
    assert res.max_shift > 0        # the start was in the negative curvature region
    assert res.iterations < 50


def test_contact_onset_two_spheres_between_walls_exact():
    """Two spheres start apart, each pressed by its wall only: they must come
    into contact (Hertz onset, stiffness 0 at first touch).  Equilibrium: the
    three overlaps are equal, g = (4R - L)/3, force n_H g^1.5 on the walls."""
    L = 4 * R - 3e-6
    A, c, s = _box_system(L, 4 * R, 4 * R, [R, R])
    x0 = np.array([[R - 2.5e-6, 2 * R, 2 * R], [L - R + 2.5e-6, 2 * R, 2 * R]])
    assert s.contacts(x0).n_pp == 0
    r = s.relax(x0, TOL)
    assert r.converged, r.message
    x = r.x.reshape(-1, 3)
    c_ = s.contacts(x)
    g = (4 * R - L) / 3
    n_h = hertz.hertz_constant(E_, NU, R)
    assert c_.n_pp == 1 and c_.n_pw == 2
    np.testing.assert_allclose(c_.g, g, rtol=1e-6)
    np.testing.assert_allclose(c_.h, g, rtol=1e-6)
    wf = kernel.wall_forces(c_, LAW)
    assert wf[1, 0] == pytest.approx(n_h * g ** 1.5, rel=1e-6)
    assert r.energy == pytest.approx(3 * 0.4 * n_h * g ** 2.5, rel=1e-6)


def test_a_single_contact_rattler_is_pushed_off_and_reported():
    A, c, s = _box_system(6 * R, 6 * R, 6 * R, [R])
    x0 = np.array([[R - 1e-5, 3 * R, 3 * R]])      # pressed into wall x-
    r = s.relax(x0, TOL)
    assert r.converged
    assert r.energy <= 1e-20
    assert s.rattlers(r.x).all()
    t = s.tangent(r.x.reshape(-1, 3), geometry.volume(A))
    assert t.flags == ["unjammed"] and not t.hessian.any()


def _jammed_tiny(tiny_scene, tiny_packing, eps=0.30, inc=0.03):
    law = kernel.Law.from_scene(tiny_scene)
    x = tiny_packing.positions.copy()
    Ap, cp, pts, nrm = driver.compaction_die(tiny_scene.box0, 0.0)
    s = System(tiny_packing.radii, law, pts, nrm, cp)
    for e in np.arange(inc, eps + 1e-9, inc):
        A, c, pts, nrm = driver.compaction_die(tiny_scene.box0, e)
        x = driver.map_to_die(Ap, cp, x, A, c)
        s.set_walls(pts, nrm, c)
        r = s.relax(x, TOL, NewtonOptions(first_order_until=1e-5))
        assert r.converged, (e, r.message)
        x = r.x.reshape(-1, 3)
        Ap, cp = A, c
    return s, x, A, c


@pytest.mark.slow
def test_rattlers_are_excluded_from_the_tangent(tiny_scene, tiny_packing):
    """A small sphere added in the largest void is a rattler: the relaxation
    converges with it, it is reported, and the tangent is that of the packing
    without it."""
    s, x, A, c = _jammed_tiny(tiny_scene, tiny_packing)
    V = geometry.volume(A)
    C0 = s.tangent(x, V).hessian
    # largest void: the sample point furthest from every centre and wall
    rng = np.random.default_rng(0)
    lo, hi = np.zeros(3), np.diag(A)
    pts = rng.uniform(lo + 0.1 * R, hi - 0.1 * R, size=(20000, 3))
    from scipy.spatial import cKDTree
    d, _ = cKDTree(x).query(pts)
    free = np.minimum(d - R, np.min(np.minimum(pts - lo, hi - pts), axis=1))
    p = pts[np.argmax(free)]
    r_small = 1.02 * float(free.max())       # touches something: a rattler in contact
    radii = np.append(s.radii, r_small)
    s2 = System(radii, s.law, s.wall_points, s.wall_normals, s.centre)
    x2 = np.vstack([x, p])
    res = s2.relax(x2, TOL)
    assert res.converged, res.message
    xr = res.x.reshape(-1, 3)
    rat = s2.rattlers(xr)
    assert rat[-1]
    t = s2.tangent(xr, V)
    assert t.n_rattlers == int(rat.sum()) and t.n_network == len(radii) - int(rat.sum())
    np.testing.assert_allclose(t.hessian, C0, rtol=0, atol=1e-6 * np.abs(C0).max())


def test_unjammed_state_gives_zero_stiffness_cleanly(tiny_scene, tiny_packing):
    """Below jamming (a slight compaction of the loose packing): some contacts,
    no load-bearing network: C = 0 with the 'unjammed' flag, no singular solve."""
    law = kernel.Law.from_scene(tiny_scene)
    Ap, cp, _, _ = driver.compaction_die(tiny_scene.box0, 0.0)
    A, c, pts, nrm = driver.compaction_die(tiny_scene.box0, 0.02)
    x = driver.map_to_die(Ap, cp, tiny_packing.positions, A, c)
    s = System(tiny_packing.radii, law, pts, nrm, c)
    r = s.relax(x, TOL, NewtonOptions(first_order_until=1e-5))
    assert r.converged
    xr = r.x.reshape(-1, 3)
    assert s.rattlers(xr).all()
    t = s.tangent(xr, geometry.volume(A))
    assert t.flags == ["unjammed"] and t.n_network == 0
    assert not t.hessian.any() and not t.affine.any()
    # the probes of an unjammed state cost nothing and flag nothing but their state (the
    # energy floor of gma.geometry.classify_state: 'unjammed', as YADE's)
    sc = tiny_scene.with_changes(probes={"set": "normal6"})
    rows = driver.relax_probes(s, A, c, xr, 2, sc)
    driver.flag_rearrangements(rows, r.energy, np.zeros(6), None,
                               floor_abs=driver.energy_floor(law, R))
    assert all(row["flag"] == "unjammed" for row in rows), [(r["probe"], r["sign"], r["flag"], r["energy"], r["q"]) for r in rows]


@pytest.mark.slow
def test_huge_overlaps_near_relative_density_099(tiny_scene, tiny_packing):
    """Compaction of tiny to relative density 0.99 (eps33 = 0.475): every
    increment converges, the overlaps are large but below the divergence
    limit, and the exact tangent still matches a central difference."""
    eps = 1 - tiny_scene.particles.rel_density / 0.99
    s, x, A, c = _jammed_tiny(tiny_scene, tiny_packing, eps=eps, inc=eps / 12)
    cc = s.contacts(x)
    gmax = max(cc.g.max(), cc.h.max()) / R
    assert 0.2 < gmax < driver.MAX_OVERLAP
    driver.check_state(s, x, "final")
    V = geometry.volume(A)
    t = s.tangent(x, V)
    assert "hessian_not_positive_definite" not in t.flags
    # Each normal strain alone costs energy.  (The normal block's smallest eigenvalue is not
    # asserted: it depends on which minimum the path reached, e.g. 1.2e7, 4.1e8, 6.0e8 and
    # -8.8e7 Pa against a largest of 1.7e9 Pa for the four minimiser and backend pairs, all
    # with a positive definite Hessian: a stable state under fixed walls can be near a
    # lateral instability at these overlaps.)
    assert np.all(np.diag(t.hessian)[:3] > 0)
    h = 1e-5
    E = []
    for sign in (1, -1):
        A2, c2, x2 = geometry.deform(A, c, x, strain_tensor([0, 0, sign * h, 0, 0, 0]), "tilt")
        p2, n2 = geometry.walls(A2, c2)
        s.set_walls(p2, n2, c2)
        E.append(s.relax(x2, TOL).energy)
    A0, c0, p0, n0 = driver.compaction_die(tiny_scene.box0, 0.0)
    E0 = sum(kernel.energies(cc, s.law))
    C33 = (E[0] + E[1] - 2 * E0) / (h * h * V)
    assert C33 == pytest.approx(t.hessian[2, 2], rel=1e-3)


def _newton_with_a_wrong_hessian(scale: float, max_crawl: int):
    """minimize() on an ill-conditioned quadratic (three L-BFGS iterations do not solve it) with
    the L-BFGS budget spent at once and a Hessian ``scale`` times the true one."""
    w = np.logspace(0, 6, 40)

    def fun(x):
        return float(w @ (x * x)), 2 * w * x

    def wrong_hess(x, dofs):
        return sp.diags(2.0 * scale * w[dofs], format="csc")

    options = NewtonOptions(max_crawl=max_crawl, block=1, first_order_until=1e-30,
                            first_order_iterations=3, max_iterations=200, extrapolate=False)
    return minimize(fun, wrong_hess, np.ones(40), lambda x, g: float(np.abs(g).max()), 1e-12,
                    options)


def test_crawling_newton_stops_once_the_first_order_budget_is_spent():
    """A Hessian 1000x too soft: every Newton step is cut to alpha ~ 1e-3 and the energy drops
    5 % a step.  With the L-BFGS budget spent, max_crawl such steps end the call, reported as
    not converged; with max_crawl out of reach it crawls on to max_iterations."""
    r = _newton_with_a_wrong_hessian(1e-3, max_crawl=10)
    assert not r.converged and "crawled" in r.message
    assert r.newton_iterations <= 12 + 3
    r_long = _newton_with_a_wrong_hessian(1e-3, max_crawl=10 ** 6)
    assert r_long.iterations == 200 and not r_long.converged


def test_stalled_newton_stops_once_the_first_order_budget_is_spent():
    """A Hessian 20x too stiff: every Newton step is a full one (no crawl) but removes only 5 %
    of the error.  With the L-BFGS budget spent, max_crawl steps that lower the residual less
    than tenfold end the call; with max_crawl out of reach it goes on to max_iterations."""
    r = _newton_with_a_wrong_hessian(20.0, max_crawl=10)
    assert not r.converged and "less than tenfold" in r.message
    assert r.newton_iterations <= 11 + 3
    assert all(h[3] == 1.0 for h in r.history)          # full steps: the crawl stop did not fire
    r_long = _newton_with_a_wrong_hessian(20.0, max_crawl=10 ** 6)
    assert r_long.iterations == 200 and not r_long.converged


def test_own_dot_product_is_numpys_to_round_off():
    """minimize's dot products are its own single-threaded loop (not BLAS): the same value as
    numpy's to round-off, at the paper scale's size and at the edges (empty, one entry, a
    strided view); so are the others set_dot_product offers."""
    from gma.pma import minimize as mz
    rng = np.random.default_rng(3)
    for n in (0, 1, 7, 22071):
        a, b = rng.normal(size=n), rng.normal(size=n)
        ref = float(np.dot(a, b))
        scale = float(np.abs(a) @ np.abs(b)) or 1.0
        for kind, dot in mz.DOT_PRODUCTS.items():
            assert abs(dot(a, b) - ref) <= 1e-13 * scale, (n, kind)
    a = rng.normal(size=(100, 3))
    own = mz.DOT_PRODUCTS["own"]
    assert own(a[:, 1], a[:, 2]) == pytest.approx(float(a[:, 1] @ a[:, 2]), rel=1e-13)


def test_set_dot_product_swaps_the_loops_dot_product_and_restores_it():
    """set_dot_product: another dot product for every later call (the A/B of
    benchmarks/bench_jamming_steps.py --dot-check), the previous kind returned to restore it;
    an unknown kind is refused.  On a quadratic every kind converges."""
    from gma.pma import minimize as mz
    d = np.linspace(1.0, 4.0, 40)

    def fun(x):
        return float(0.5 * np.sum(d * x * x)), d * x

    options = NewtonOptions(block=1, max_iterations=0, first_order_until=1e-10)
    for kind in mz.DOT_PRODUCTS:
        previous = mz.set_dot_product(kind)
        try:
            assert previous == "own"
            r = minimize(fun, None, np.ones(40), lambda x, g: float(np.abs(g).max()), 1e-10,
                         options, x_scale=1.0)
        finally:
            assert mz.set_dot_product(previous) == kind
        assert r.converged and r.fallback_iterations > 0, (kind, r.message)
    with pytest.raises(ValueError, match="'mkl' is not one of"):
        mz.set_dot_product("mkl")


def _tiny_path(tiny_scene, tiny_packing, eps_to, inc=0.005):
    """The tiny scene compacted with the driver's relaxation to eps_to: (system, positions,
    die A, c) of the last state."""
    sc = tiny_scene
    x = tiny_packing.positions.copy()
    Ap, cp, pts, nrm = driver.compaction_die(sc.box0, 0.0)
    s = System(tiny_packing.radii, kernel.Law.from_scene(sc), pts, nrm, cp)
    for e in np.arange(inc, eps_to + 1e-9, inc):
        A, c, pts, nrm = driver.compaction_die(sc.box0, e)
        x = driver.map_to_die(Ap, cp, x, A, c)
        s.set_walls(pts, nrm, c)
        x = driver.relax_increment(s, x, sc).x.reshape(-1, 3)
        Ap, cp = A, c
    return s, x, Ap, cp


@pytest.mark.parametrize("stall", [50, 200])
def test_stalled_lbfgs_hands_over_to_newton_just_above_jamming(tiny_scene, tiny_packing, stall):
    """first_order_stall: the first L-BFGS phase ends once the residual has not fallen tenfold
    in ``stall`` evaluations, and Newton takes over.  On the tiny scene's increment from
    eps33 0.04 to 0.045 (just above its jamming point, 0.035-0.04 on this path) it converges
    to the tolerance, with fewer L-BFGS evaluations than the reference (L-BFGS until
    first_order_until, then Newton), into a stable minimum: a positive definite network
    Hessian (exact tangent without flags).  Not necessarily the reference's: so close to
    jamming two minimisers can end in two minima (on one sample of the path both did here,
    on another they did not)."""
    sc = tiny_scene
    s, x, Ap, cp = _tiny_path(sc, tiny_packing, 0.04)
    A, c, pts, nrm = driver.compaction_die(sc.box0, 0.045)
    x = driver.map_to_die(Ap, cp, x, A, c)
    s.set_walls(pts, nrm, c)
    options = NewtonOptions(max_iterations=sc.pma.max_iterations,
                            first_order_until=sc.pma.first_order_until,
                            energy_floor=driver.unjammed_floor(s),
                            first_order_iterations=sc.pma.first_order_iterations)
    ref = s.relax(x, sc.pma.tolerance, options)
    new = s.relax(x, sc.pma.tolerance, replace(options, first_order_stall=stall))
    for r in (ref, new):
        assert r.converged and r.residual <= sc.pma.tolerance, r.message
        assert not r.below_floor
    assert new.fallback_iterations < ref.fallback_iterations
    assert new.newton_iterations > ref.newton_iterations      # Newton took over earlier
    t = s.tangent(new.x.reshape(-1, 3), geometry.volume(A))
    assert t.flags == [] and t.n_network > 0, t.flags


def test_stall_test_leaves_a_converging_lbfgs_alone():
    """A burst whose residual falls tenfold within every ``stall`` evaluations is not cut:
    on a well-conditioned quadratic the stalled and the plain call take the same path."""
    d = np.linspace(1.0, 4.0, 40)
    target = np.linspace(-1, 1, 40)

    def fun(x):
        e = x - target
        return float(0.5 * np.sum(d * e * e)), d * e

    def hess(x, dofs):
        return sp.diags(d[dofs], format="csc")

    def res(x, g):
        return float(np.abs(g).max())

    options = NewtonOptions(block=1, first_order_until=1e-10, first_order_iterations=500)
    a = minimize(fun, hess, np.zeros(40), res, 1e-12, options, x_scale=1.0)
    b = minimize(fun, hess, np.zeros(40), res, 1e-12, replace(options, first_order_stall=20),
                 x_scale=1.0)
    assert a.converged and b.converged
    assert a.fallback_iterations == b.fallback_iterations and a.factorizations == b.factorizations
    np.testing.assert_array_equal(a.x, b.x)


def test_block_jacobi_inverts_the_shifted_diagonal_blocks():
    rng = np.random.default_rng(3)
    n, b = 12, 3
    M = rng.normal(size=(n, n))
    H = M @ M.T
    H[:3, :] = H[:, :3] = 0.0                 # a block with no curvature (a rattler)
    got = minimize_mod.block_jacobi(sp.csr_matrix(H), b, rel_shift=0.1)
    blocks = [H[k:k + b, k:k + b] for k in range(0, n, b)]
    mean = np.mean([np.trace(B) / b for B in blocks if np.trace(B) > 0])
    for k, B in enumerate(blocks):
        np.testing.assert_allclose(got[k], np.linalg.inv(B + 0.1 * mean * np.eye(b)),
                                   rtol=1e-12, atol=1e-14)


def test_two_loop_with_identity_blocks_is_the_scalar_two_loop():
    """H0 = I blocks, scaled by s.y / y.y, is the plain recursion's H0: the same direction."""
    rng = np.random.default_rng(5)
    n, m = 30, 4
    S, Y = rng.normal(size=(m, n)), rng.normal(size=(m, n))
    Y = S + 0.1 * Y                             # positive curvature pairs
    rho = 1.0 / np.einsum("ij,ij->i", S, Y)
    g = rng.normal(size=n)
    order = np.array([2, 1, 0, 3])
    eye = np.repeat(np.eye(3)[None], n // 3, axis=0)
    np.testing.assert_allclose(minimize_mod._two_loop_h0(g, S, Y, rho, order, eye),
                               minimize_mod._two_loop(g, S, Y, rho, order, 3), rtol=1e-10)


def test_jacobi_lbfgs_takes_a_badly_scaled_quadratic_in_fewer_evaluations():
    """Block curvatures over six decades: the block-Jacobi H0 equilibrates them, the scalar
    H0 cannot; both reach the same minimum."""
    nb = 40
    rng = np.random.default_rng(7)
    blocks = []
    for k in range(nb):
        Q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        blocks.append(Q @ np.diag(10.0 ** rng.uniform(-3, 3, 3)) @ Q.T)
    H = sp.block_diag(blocks, format="csc")
    target = rng.normal(size=3 * nb)

    def fun(x):
        e = x - target
        return float(0.5 * e @ (H @ e)), H @ e

    def hess(x, dofs):
        return H[dofs][:, dofs]

    def res(x, g):
        return float(np.abs(g).max())

    options = NewtonOptions(first_order_until=1e-8, first_order_iterations=20000,
                            max_iterations=0)
    plain = minimize(fun, hess, np.zeros(3 * nb), res, 1e-8, options, x_scale=1.0,
                     hess_psd=hess)
    jacobi = minimize(fun, hess, np.zeros(3 * nb), res, 1e-8,
                      replace(options, first_order="lbfgs-jacobi"), x_scale=1.0, hess_psd=hess)
    assert jacobi.converged, jacobi.message
    np.testing.assert_allclose(jacobi.x, target, atol=1e-8 * 1e3)
    assert jacobi.fallback_iterations * 5 < plain.fallback_iterations, (
        jacobi.fallback_iterations, plain.fallback_iterations)
    # the whole factorised Hessian as H0: on a quadratic, Newton's step from the first one
    whole = minimize(fun, hess, np.zeros(3 * nb), res, 1e-8,
                     replace(options, first_order="lbfgs-hessian"), x_scale=1.0, hess_psd=hess)
    assert whole.converged and whole.fallback_iterations <= 40, whole.fallback_iterations


def _stagnating_newton(stagnation: int):
    """minimize() on an ill-conditioned quadratic (condition number 1e3) with a Hessian 20x too
    stiff (every Newton step a full one removing 5 % of the error), L-BFGS to a
    residual of 1e3 first and its budget left over."""
    w = np.logspace(0, 3, 40)

    def fun(x):
        return float(w @ (x * x)), 2 * w * x

    def wrong_hess(x, dofs):
        return sp.diags(40.0 * w[dofs], format="csc")

    options = NewtonOptions(block=1, first_order_until=1e3, first_order_iterations=5000,
                            max_iterations=200, extrapolate=False, stagnation=stagnation)
    return minimize(fun, wrong_hess, np.ones(40), lambda x, g: float(np.abs(g).max()), 1e-12,
                    options)


def test_stagnating_newton_hands_over_to_lbfgs():
    """Full Newton steps that do not lower the residual tenfold in `stagnation` steps give way to
    an L-BFGS burst (to a hundredth of the residual), which gets the call converged; without
    the hand-over Newton goes on to max_iterations."""
    stuck = _stagnating_newton(0)
    assert not stuck.converged and stuck.iterations == 200
    r = _stagnating_newton(5)
    assert r.converged and r.newton_iterations < 60
    first_phase = _stagnating_newton(10 ** 6).fallback_iterations     # the first burst only
    assert r.fallback_iterations > first_phase


def test_the_scenes_newton_stagnation_reaches_the_minimiser(tiny_scene):
    assert driver.newton_options(tiny_scene).stagnation == 5
    sc = tiny_scene.with_changes(pma={"newton_stagnation": 0})
    assert driver.newton_options(sc, 1e-5, None).stagnation == 0
