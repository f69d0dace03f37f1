"""gma.pma.compiled_lbfgs: the compiled L-BFGS burst gives the Python burst's iterates bit for
bit, through neighbour-list rebuilds, in walls and in a periodic cell."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from gma import geometry
from gma.pma import compiled, driver, kernel, minimize, surrogate
from gma.pma.minimize import NewtonOptions
from gma.pma.system import System

pytestmark = pytest.mark.skipif(not compiled.AVAILABLE, reason="needs numba (pinned)")


def _walled(tiny_scene, tiny_packing, strain, skin=None):
    A0, c0, _, _ = driver.compaction_die(tiny_scene.box0, 0.0)
    A, c, pts, nrm = driver.compaction_die(tiny_scene.box0, strain)
    x = driver.map_to_die(A0, c0, tiny_packing.positions, A, c)
    make = lambda: System(tiny_packing.radii, kernel.Law.from_scene(tiny_scene), pts, nrm, c,
                          skin=skin)
    return x, make


def _periodic(tiny_scene, tiny_packing, squeeze):
    from gma.pma.periodic import PeriodicSystem
    H = np.diag(tiny_packing.box) * squeeze
    x = tiny_packing.positions * squeeze
    n_h = kernel.Law.from_scene(tiny_scene).n_pp
    return x, lambda: PeriodicSystem(tiny_packing.radii, n_h, H)


def _both(make, x, options, tol=1e-9):
    """The relaxation with the Python burst and with the compiled one, each on a fresh system:
    [(result, system)] in that order."""
    out = []
    for on in (False, True):
        previous = minimize.set_compiled_burst(on)
        try:
            s = make()
            r = s.relax(x, tol, options)
        finally:
            minimize.set_compiled_burst(previous)
        out.append((r, s))
    return out


def _builds(s):
    return s.nlist.builds if hasattr(s, "nlist") else s.builds


def _assert_same(py, co):
    (r0, s0), (r1, s1) = py, co
    assert np.array_equal(r0.x, r1.x)
    assert np.array_equal(r0.grad, r1.grad)
    assert r0.energy == r1.energy and r0.residual == r1.residual
    assert (r0.evaluations, r0.fallback_iterations, r0.iterations, r0.newton_iterations) == \
        (r1.evaluations, r1.fallback_iterations, r1.iterations, r1.newton_iterations)
    assert r0.below_floor == r1.below_floor and r0.message == r1.message
    assert s0.evaluations == s1.evaluations
    assert _builds(s0) == _builds(s1) and _builds(s0) > 1     # rebuilds were crossed
    # the systems' caches are left alike: the residual of the end point is the same number
    assert s0.residual(r0.x, r0.grad) == s1.residual(r1.x, r1.grad)


@pytest.mark.parametrize("strain", [0.02, 0.12])
def test_walled_lbfgs_then_newton_is_the_same_with_the_compiled_burst(tiny_scene, tiny_packing,
                                                                      strain):
    """An unjammed and a jammed increment of tiny (L-BFGS to 1e-5, then Newton), with a small
    skin so that the neighbour list is rebuilt inside line searches."""
    x, make = _walled(tiny_scene, tiny_packing, strain, skin=0.05 * tiny_scene.particles.radius)
    s = make()
    floor = driver.unjammed_floor(s)
    options = NewtonOptions(max_iterations=50, first_order_until=1e-5,
                            first_order_iterations=20000, energy_floor=floor)
    py, co = _both(make, x, options)
    assert py[0].fallback_iterations > 100
    _assert_same(py, co)


def test_the_stall_stop_and_a_short_budget_end_the_compiled_burst_where_python_does(
        tiny_scene, tiny_packing):
    x, make = _walled(tiny_scene, tiny_packing, 0.12, skin=0.05 * tiny_scene.particles.radius)
    base = NewtonOptions(max_iterations=0, first_order_until=1e-12, first_order_iterations=20000)
    for extra in ({"first_order_stall": 50}, {"first_order_iterations": 137}):
        _assert_same(*_both(make, x, replace(base, **extra)))


def test_periodic_relaxation_is_the_same_with_the_compiled_burst(tiny_scene, tiny_packing):
    x, make = _periodic(tiny_scene, tiny_packing, 0.92)
    s = make()
    floor = geometry.unjammed_energy_floor(s.n, s.n_h, s.radius)
    options = NewtonOptions(max_iterations=50, first_order_until=1e-5,
                            first_order_iterations=20000, energy_floor=floor)
    py, co = _both(make, x, options)
    assert py[0].fallback_iterations > 100
    _assert_same(py, co)


def test_systems_without_the_compiled_hertz_energy_keep_the_python_burst(tiny_scene,
                                                                         tiny_packing):
    x, make = _walled(tiny_scene, tiny_packing, 0.12)
    s = make()
    assert s.compiled_energy() is not None
    assert surrogate.HarmonicSystem(s, 0.0).compiled_energy() is None
    numpy_system = System(s.radii, s.law, s.wall_points, s.wall_normals, s.centre,
                          backend="numpy")
    assert numpy_system.compiled_energy() is None
    previous = minimize.set_dot_product("einsum")
    try:
        assert minimize._compiled_energy(s.fun) is None
    finally:
        minimize.set_dot_product(previous)
    assert minimize._compiled_energy(s.fun) is not None


@pytest.mark.parametrize("memory", [3, 25])
def test_the_scenes_lbfgs_memory_reaches_both_bursts_alike(tiny_scene, tiny_packing, memory):
    sc = tiny_scene.with_changes(pma={"lbfgs_memory": memory})
    options = driver.newton_options(sc, 1e-5, None)
    assert options.lbfgs_memory == memory
    x, make = _walled(tiny_scene, tiny_packing, 0.12, skin=0.05 * tiny_scene.particles.radius)
    _assert_same(*_both(make, x, replace(options, max_iterations=0, first_order_until=1e-12,
                                         first_order_iterations=3000)))


def test_the_compiled_residual_and_step_cap_are_numpys_to_the_bit():
    """The compiled loop sums a row of three as numpy's einsum does; a numpy that summed
    otherwise would part the two bursts, and this says so first."""
    from gma.pma import compiled_lbfgs
    rng = np.random.default_rng(7)
    for _ in range(20):
        g = rng.standard_normal((2000, 3)) * 10.0 ** rng.uniform(-8, 2, (2000, 1))
        for mean in (0.3, 1e-12):
            floor = geometry.force_scale(1e5, 1e-4)
            assert compiled_lbfgs._residual(g, mean, 1, floor) == \
                geometry.residual(g, 1e5, 1e-4, np.array([mean]))
        assert compiled_lbfgs._residual(g, 0.0, 0, floor) == geometry.residual(g, 1e5, 1e-4)
        p = g.ravel()
        for max_step in (1e-9, 1e-3, 1e3):
            assert compiled_lbfgs._cap(p, max_step, 3) == minimize._cap(p, max_step, 3)
