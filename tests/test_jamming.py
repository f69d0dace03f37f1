"""The jamming transition: the unjammed state named, a just-jammed packing converged, the
exponent fit, and the bisection of the onset on two spheres between walls."""
from __future__ import annotations

import numpy as np
import pytest

from gma import geometry, hertz, jamming
from gma.fitrun import fit_row
from gma.pma import driver, kernel, minimize
from gma.pma.system import System

E_, NU, R = 7e9, 0.3, 250e-6
LAW = kernel.Law.from_material(E_, NU, R)
N_H = hertz.hertz_constant(E_, NU, R)


def _system(box, radii, eps=0.0):
    A, c = geometry.compaction_box(box, eps)
    return A, c, System(np.asarray(radii, float), LAW, *geometry.walls(A, c), c)


# --------------------------------------------------------------------------
# classification

def test_dilute_packing_is_unjammed_with_zero_stiffness_and_no_fit(tiny_scene, tiny_packing):
    """The loose tiny packing slightly compacted: its relaxation stops below the energy floor,
    the state is 'unjammed', the tangent is exactly zero with the flag, the probe rows carry
    the state's own energy with the flag, and the fit of that point is 'no_load_bearing'
    with every parameter 0."""
    sc = tiny_scene
    Ap, cp, _, _ = driver.compaction_die(sc.box0, 0.0)
    A, c, pts, nrm = driver.compaction_die(sc.box0, 0.02)
    x = driver.map_to_die(Ap, cp, tiny_packing.positions, A, c)
    s = System(tiny_packing.radii, kernel.Law.from_scene(sc), pts, nrm, c)
    V = geometry.volume(A)
    xr, m, state = driver.relax_state(s, x, sc, V)
    assert state == geometry.STATE_UNJAMMED
    assert m["energy"] < driver.unjammed_floor(s)
    t = driver.unjammed_tangent(s, xr, V)
    assert t.flags == ["unjammed"] and not t.hessian.any()
    rows = driver.unjammed_probe_rows(s, A, c, xr, 2, sc, m)
    assert len(rows) == 18 and all(r["flag"] == "unjammed" for r in rows)
    assert all(r["energy"] == m["energy"] for r in rows)
    import pandas as pd
    step_row = {"step": 2, "eps33": 0.02, "rel_density": sc.particle_volume / V, "volume": V,
                "energy": m["energy"], "sigma11": 0.0, "sigma22": 0.0, "sigma33": 0.0}
    row, _ = fit_row(step_row, pd.DataFrame(rows), "central")
    assert "no_load_bearing" in row["flags"].split(";")
    assert all(row[k] == 0.0 for k in ("Kn", "Ks", "a20", "a40", "a20p"))
    # the same from the Hessian-tangent path of gma.fitrun (pma.probes = 'hessian')
    row, _ = fit_row(step_row, None, C_hessian=t.hessian)
    assert "no_load_bearing" in row["flags"].split(";")


def test_classify_state_order():
    """The energy test comes first; then the residual against the tolerance."""
    floor = geometry.unjammed_energy_floor(100, N_H, R)
    assert geometry.classify_state(0.5 * floor, 100, N_H, R, 1.0, 1e-9) == "unjammed"
    assert geometry.classify_state(2 * floor, 100, N_H, R, 1e-10, 1e-9) == "jammed"
    assert geometry.classify_state(2 * floor, 100, N_H, R, 1e-8, 1e-9) == "not_converged"


def test_minimisers_stop_at_the_energy_floor():
    """minimize and fire stop once the energy is below energy_floor (a sum of contact energies
    only falls further on the way), flagged below_floor, not converged in residual."""
    box = (4 * R, 4 * R, 8 * R)
    A, c, s = _system(box, [R, R])
    # overlapping by 1e-4 R, far from the walls: they part, the energy falls towards zero
    x0 = np.array([[2 * R, 2 * R, 3 * R + 0.5e-4 * R], [2 * R, 2 * R, 5 * R - 0.5e-4 * R]])
    floor = 1e-6 * 0.4 * N_H * (1e-4 * R) ** 2.5
    assert s.fun(x0.ravel())[0] > 1e5 * floor
    for r in (s.relax(x0, 1e-14, minimize.NewtonOptions(energy_floor=floor)),
              minimize.fire(s.fun, x0.ravel(), s.residual, 1e-14,
                            minimize.FireOptions(energy_floor=floor), hess=s.hess_psd,
                            max_step=0.25 * R)):
        assert r.below_floor and r.energy < floor, r.message


# --------------------------------------------------------------------------
# just above jamming

def test_just_jammed_packing_converges_with_positive_definite_tangent(tiny_scene, tiny_packing):
    """The tiny path through its jamming transition (increments of 0.005): every state is
    classified (none left not converged), and the first jammed state above the last
    unjammed one is converged to the tolerance, its network Hessian positive definite (no
    'hessian_not_positive_definite', the flag of the unconverged states at the paper's
    jamming steps before) and its normal stiffness block C11..C33 positive definite.

    Not the full 6x6 C: with prestress, in a walled box of 150 spheres, the shear and
    normal-shear entries of d2E/de2 / V make it indefinite at most jammed states up to
    eps33 = 0.08 (smallest eigenvalue -1e5..-6e6 Pa against C33 = 1.6e7..9e7 Pa, measured
    along this path), although every one of them is a converged stable equilibrium."""
    sc = tiny_scene
    law = kernel.Law.from_scene(sc)
    x = tiny_packing.positions.copy()
    Ap, cp, pts, nrm = driver.compaction_die(sc.box0, 0.0)
    s = System(tiny_packing.radii, law, pts, nrm, cp)
    states, first = [], None
    for e in np.arange(0.005, 0.0801, 0.005):
        A, c, pts, nrm = driver.compaction_die(sc.box0, e)
        x = driver.map_to_die(Ap, cp, x, A, c)
        s.set_walls(pts, nrm, c)
        x, m, state = driver.relax_state(s, x, sc, geometry.volume(A))
        states.append(state)
        Ap, cp = A, c
        if state == geometry.STATE_JAMMED and geometry.STATE_UNJAMMED in states and first is None:
            first = (e, x.copy(), A, m)
            break
    assert geometry.STATE_NOT_CONVERGED not in states, states
    assert first is not None, states
    e, xj, A, m = first
    assert m["residual"] <= sc.pma.tolerance
    t = s.tangent(xj, geometry.volume(A))
    assert t.flags == [], t.flags
    C = 0.5 * (t.hessian + t.hessian.T)
    w = np.linalg.eigvalsh(C[:3, :3])
    assert w.min() > 0, w


# --------------------------------------------------------------------------
# exponents

def test_exponent_fit_recovers_synthetic_power_laws():
    """Five 'seeds' of y = A dphi^beta with 2 % log-normal scatter over dphi 1e-5..1e-1:
    each Hertz exponent is recovered within its interval (which is narrow), and so is each
    decade's local exponent.  At 99.9 % confidence, so that 25 intervals all holding is not
    luck (at 95 % about one in four seeds of the scatter would miss one)."""
    rng = np.random.default_rng(3)
    dphi = np.logspace(-5, -1, 41)
    for q, beta in jamming.HERTZ_EXPONENTS.items():
        samples = [(dphi, 2.0 * dphi ** beta * np.exp(0.02 * rng.standard_normal(dphi.size)))
                   for _ in range(5)]
        f = jamming.exponent_fit(samples, q, expected=beta, confidence=0.999)
        assert f.agrees, (q, f.beta, f.low, f.high)
        assert f.high - f.low < 0.02 and abs(f.beta - beta) < 0.01
        f95 = jamming.exponent_fit(samples, q, expected=beta)
        assert f95.low > f.low and f95.high < f.high    # narrower at 95 %
        assert f.prefactor == pytest.approx(2.0, rel=0.05)
        assert [d["lo"] for d in f.decades] == pytest.approx([1e-5, 1e-4, 1e-3, 1e-2])
        for d in f.decades:
            assert d["low"] <= beta <= d["high"] and d["n_samples"] == 5


def test_exponent_fit_per_decade_sees_a_crossover():
    """y = dphi^1.5 + 100 dphi^2.5 (a correction to scaling): one fit over four decades gives
    a wrong exponent, the decade nearest jamming the asymptotic 1.5, the farthest one near
    2.5; one sample: the interval is the regression's."""
    dphi = np.logspace(-5, -1, 41)
    y = dphi ** 1.5 + 100 * dphi ** 2.5
    f = jamming.exponent_fit([(dphi, y)], "pressure", expected=1.5)
    assert f.n_samples == 1 and f.beta > 1.6 and not f.agrees
    assert f.decades[0]["beta"] == pytest.approx(1.5, abs=0.01)
    assert f.decades[-1]["beta"] > 2.0
    local = [d["beta"] for d in f.decades]
    assert local == sorted(local)


# --------------------------------------------------------------------------
# bisection

def test_bisection_finds_the_onset_of_two_spheres_between_walls(tiny_scene):
    """Two spheres stacked in a die exactly two diameters wide: they cannot slip past each
    other, so they carry load from lz = 4R on, eps33* = 1 - 4R/lz0.  With the energy floor
    the classification switches where the three equal overlaps (4R - lz)/3 reach the
    floor's energy, a few 1e-6 above eps33*: the bisection's bracket (width <= 1e-4)
    holds both, and the jammed end has the analytic Hertz energy."""
    lz0 = 4.4 * R
    box = (2 * R, 2 * R, lz0)
    eps_star = 1 - 4 * R / lz0
    # the floor's onset: 3 contacts with overlap g, 3 * 0.4 n_H g^2.5 = floor
    floor = geometry.unjammed_energy_floor(2, N_H, R)
    g_floor = (floor / (1.2 * N_H)) ** 0.4
    eps_floor = 1 - (4 * R - 3 * g_floor) / lz0
    assert 0 < eps_floor - eps_star < 1e-4
    A, c, s = _system(box, [R, R], 0.0)
    x0 = np.array([[R, R, 1.1 * R], [R, R, 3.3 * R]])     # apart, gaps 0.1 R

    def relax(system, x, volume):      # the tiny scene's pma settings (tolerance 1e-9)
        return driver.relax_state(system, x, tiny_scene, volume)

    with_surrogate = tiny_scene.with_changes(pma={"unjammed_surrogate": 5000})

    def relax_surrogate(system, x, volume):   # the trials' start is the unjammed lower end
        return driver.relax_state(system, x, with_surrogate, volume, start_unjammed=True)

    on_s = jamming.bisect_onset(s, box, x0, 0.0, 0.15, relax_surrogate, tol=1e-4)
    on = jamming.bisect_onset(s, box, x0, 0.0, 0.15, relax, tol=1e-4)
    # the onset is geometric: the surrogate's trials bracket the same strains
    assert (on_s.eps33_unjammed, on_s.eps33_jammed) == (on.eps33_unjammed, on.eps33_jammed)
    assert on_s.energy == pytest.approx(on.energy, rel=1e-9)
    assert on.eps33_jammed - on.eps33_unjammed <= 1e-4
    assert on.eps33_unjammed <= eps_star <= on.eps33_jammed
    assert on.eps33_unjammed <= eps_floor <= on.eps33_jammed
    g = (4 * R - lz0 * (1 - on.eps33_jammed)) / 3
    assert on.energy == pytest.approx(1.2 * N_H * g ** 2.5, rel=1e-6)
    assert all(t["state"] != "not_converged" for t in on.trials)
    assert len(on.trials) <= 2 + int(np.ceil(np.log2(0.15 / 1e-4)))
    # two spheres, each with a wall and the other: both rattlers by the four-contact rule
    assert on.n_rattlers == 2 and on.coordination == 0.0
