"""gma.pma.surrogate: the harmonic surrogate of unjammed steps (pma.unjammed_surrogate)."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from gma import geometry
from gma.pma import compiled, driver, kernel, surrogate
from gma.pma.system import System

from record_compare import compare_records


def _compressed(tiny_scene, tiny_packing, strain):
    """The tiny packing mapped affinely into the die at eps33 = strain: (x, System)."""
    A0, c0, _, _ = driver.compaction_die(tiny_scene.box0, 0.0)
    A, c, pts, nrm = driver.compaction_die(tiny_scene.box0, strain)
    x = driver.map_to_die(A0, c0, tiny_packing.positions, A, c)
    return x, System(tiny_packing.radii, kernel.Law.from_scene(tiny_scene), pts, nrm, c)


def test_harmonic_kernel_is_the_gradient_of_its_energy_and_returns_the_hertz_energy(
        tiny_scene, tiny_packing):
    x, s = _compressed(tiny_scene, tiny_packing, 0.06)
    h = surrogate.HarmonicSystem(s, -np.inf)
    pairs = kernel.candidate_pairs(x, s.radii, s.skin)
    E_h, E_hertz, g, f_sum, count = compiled.harmonic_energy_gradient(
        x, s.radii, pairs[:, 0], pairs[:, 1], s.wall_points, s.wall_normals, s.law.n_pp,
        s.law.n_pw, h.k_pp, h.k_pw)
    c = s.contacts(x)
    assert E_hertz == pytest.approx(sum(kernel.energies(c, s.law)), rel=1e-12)
    assert count == c.n_pp + c.n_pw and c.n_pw > 0
    assert E_h == pytest.approx(0.5 * h.k_pp * np.sum(c.g ** 2) + 0.5 * h.k_pw * np.sum(c.h ** 2),
                                rel=1e-12)
    assert f_sum == pytest.approx(h.k_pp * c.g.sum() + h.k_pw * c.h.sum(), rel=1e-12)
    rng = np.random.default_rng(1)
    dx = 1e-6 * s.radius           # E_h is quadratic in each contact: no truncation error
    for k in rng.choice(x.size, 12, replace=False):
        e = np.zeros(x.size)
        e[k] = dx
        plus = h.fun(x.ravel() + e)[0]
        minus = h.fun(x.ravel() - e)[0]
        assert (plus - minus) / (2 * dx) == pytest.approx(g.ravel()[k], rel=1e-5,
                                                            abs=1e-9 * np.abs(g).max())


def test_an_unjammed_step_ends_below_the_floor_on_the_surrogate(tiny_scene, tiny_packing):
    """Tiny's step to eps33 = 0.03 is unjammed (the kept record): from the packing mapped
    there the surrogate stops at a Hertz configuration below the floor, which the driver
    classifies unjammed."""
    x, s = _compressed(tiny_scene, tiny_packing, 0.03)
    floor = driver.unjammed_floor(s)
    assert not driver.below_floor(s, x)            # the affine map made overlaps
    r, spent = surrogate.relax_unjammed(s, x, 20000, floor)
    assert r is not None and r.below_floor and 0 < spent <= 20000
    assert r.energy < floor and r.energy == pytest.approx(surrogate.hertz_energy(s, r.x))
    m = s.measure(r.x.reshape(-1, 3), 1.0)
    assert driver.classify(s, m, tiny_scene) == geometry.STATE_UNJAMMED


def test_a_jammed_step_falls_back_to_the_hertz_relaxation_from_the_same_start(tiny_scene,
                                                                             tiny_packing):
    """At eps33 = 0.06 the packing jams: the surrogate gives up (its energy converges above
    zero or its budget runs out) and relax_from returns exactly relax_increment's result from
    the same start, with the surrogate's evaluations counted."""
    x, s = _compressed(tiny_scene, tiny_packing, 0.06)
    sc = tiny_scene.with_changes(pma={"unjammed_surrogate": 3000})
    r, spent = surrogate.relax_unjammed(s, x, 3000, driver.unjammed_floor(s))
    assert r is None and 0 < spent <= 3000
    _, s_ref = _compressed(tiny_scene, tiny_packing, 0.06)
    ref = driver.relax_increment(s_ref, x, sc)
    got = driver.relax_from(s, x, sc, start_unjammed=True)
    np.testing.assert_array_equal(got.x, ref.x)
    assert got.converged and got.fallback_iterations == ref.fallback_iterations + spent
    off = driver.relax_from(s_ref, x, tiny_scene, start_unjammed=True)   # knob off
    assert off.fallback_iterations == ref.fallback_iterations


def test_the_periodic_surrogate_stops_below_the_floor_and_measures_the_cells_energy(
        tiny_scene, tiny_packing):
    """In a periodic cell of tiny's spheres at a density short of jamming, the surrogate ends
    below the floor; hertz_energy is the cell system's own energy."""
    from gma.pma.periodic import PeriodicSystem
    H = np.diag(tiny_packing.box) * 0.97
    x = tiny_packing.positions * 0.97
    s = PeriodicSystem(tiny_packing.radii, kernel.Law.from_scene(tiny_scene).n_pp, H)
    assert surrogate.hertz_energy(s, x) == pytest.approx(s.fun(x.ravel())[0], rel=1e-12)
    floor = geometry.unjammed_energy_floor(s.n, s.n_h, s.radius)
    assert surrogate.hertz_energy(s, x) > floor
    r, spent = surrogate.relax_unjammed(s, x, 20000, floor)
    assert r is not None and r.energy < floor and 0 < spent <= 20000
    assert r.energy == pytest.approx(surrogate.hertz_energy(s, r.x), rel=1e-9)


def test_hertz_energy_leaves_the_system_as_it_was(tiny_scene, tiny_packing):
    x, s = _compressed(tiny_scene, tiny_packing, 0.06)
    s.fun(x.ravel())
    builds, pairs = s.nlist.builds, s.nlist.pairs.copy()
    surrogate.hertz_energy(s, x + 0.3 * s.skin)
    assert s.nlist.builds == builds and np.array_equal(s.nlist.pairs, pairs)


@pytest.mark.slow
@pytest.mark.parametrize("container", ["walls", "periodic"])
def test_a_run_with_the_surrogate_resumes_to_the_uninterrupted_record(tiny_scene, tiny_packing,
                                                                      tmp_path, container):
    """Whether a step starts unjammed is a function of its checkpoint: stopped after the
    surrogate's first step and resumed, the record equals the uninterrupted one, and its
    unjammed steps cost fewer evaluations than without the surrogate in all (tiny's die,
    between walls and in the periodic cell).  The first jammed step may move: the surrogate
    leaves other unjammed configurations than the Hertz relaxation (docs/jamming.md); on one
    sample of tiny's path both jammed at eps33 = 0.04, on another the surrogate's at 0.06."""
    from gma import paths
    if container == "periodic":
        tiny_scene = paths.member_scene(tiny_scene, 0.0, "periodic").with_changes(
            pma={"probes": "hessian"})
    sc = tiny_scene.with_changes(pma={"unjammed_surrogate": 20000})
    packing = tmp_path / "packing.npz"
    tiny_packing.save(packing)
    whole, split, plain = tmp_path / "whole", tmp_path / "split", tmp_path / "plain"
    driver.compact(sc, packing, whole, log=lambda line: None)
    driver.compact(sc, packing, split, log=lambda line: None, stop_after=3)
    driver.compact(sc, packing, split, log=lambda line: None)
    assert [d for d in compare_records(whole, split) if not d.startswith("meta.json resumes")] \
        == []
    assert [r["after_step"] for r in json.loads((split / "meta.json").read_text())["resumes"]] \
        == [3]
    driver.compact(tiny_scene, packing, plain, log=lambda line: None)
    a, b = pd.read_csv(whole / "steps.csv"), pd.read_csv(plain / "steps.csv")
    unjammed = b["state"] == geometry.STATE_UNJAMMED
    assert (a["state"][unjammed] == geometry.STATE_UNJAMMED).all()
    assert a["first_order_evaluations"][unjammed].sum() < b["first_order_evaluations"][unjammed].sum()
