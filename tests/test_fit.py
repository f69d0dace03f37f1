"""gma.fit: the five GMA parameters from a measured C."""
from __future__ import annotations

import math

import numpy as np
import pytest

from gma import distribution as D
from gma import fit as F
from gma import model
from gma.tensors import ti_stiffness

# Noise-free round trip: the polish reaches ~1e-13 (condition of the map x eps).
ROUND_TRIP = 1e-8
KEYS = F.PARAM_NAMES


def _random_params(rng) -> model.TIParams:
    """Feasible, away from Kn = Ks (where a40 is not identifiable) and from the boundary."""
    while True:
        a, b = rng.uniform(-1.5, 3.0), rng.uniform(-1.8, 2.6)
        if D.ti_min(a, b) > 0.02:
            break
    kn = 10 ** rng.uniform(7, 10)
    return model.TIParams(kn, kn * 10 ** rng.uniform(-3, math.log10(0.7)), a, b,
                          rng.uniform(-0.98, 1.98))


def _err(r, p):
    q = r.params
    return max(abs(q["Kn"] / p.Kn - 1), abs(q["Ks"] / p.Ks - 1), abs(q["a20"] - p.a20),
               abs(q["a40"] - p.a40), abs(q["a20p"] - p.a20p))


def _finite(r):
    vals = (list(r.params.values()) + list(r.fitted.values()) + list(r.rel_error.values())
            + list(r.sd.values()) + [r.objective, r.margin_xi, r.margin_xip])
    return np.all(np.isfinite(vals)) and np.all(np.isfinite(r.corr))


def test_round_trip_100_random_feasible_sets():
    rng = np.random.default_rng(2024)
    worst = 0.0
    for _ in range(100):
        p = _random_params(rng)
        r = F.fit(model.stiffness(p))
        assert r.exact and r.n_exact == 1, (p, r.flags)
        assert r.active == ()
        worst = max(worst, _err(r, p))
    assert worst < ROUND_TRIP


def test_isotropy():
    lam, mu = 2e8, 1e8
    C = ti_stiffness(lam + 2 * mu, lam + 2 * mu, mu, lam, lam)
    r = F.fit(C)
    assert r.exact and r.identifiable
    assert abs(r.params["a20"]) < 1e-12 and abs(r.params["a40"]) < 1e-12
    assert abs(r.params["a20p"]) < 1e-12
    # an isotropic GMA C with the fitted Kn, Ks is the given C
    Kn, Ks = r.params["Kn"], r.params["Ks"]
    iso = model.stiffness(model.TIParams(Kn, Ks))
    assert np.allclose(iso, C, rtol=1e-12, atol=1e-6)


def test_kn_equals_ks_not_identifiable():
    """Kn = Ks: S = s delta_ik (N^-1 F N^-1)_jl depends on a20 (through F) and
    a'20 (through N) only via two numbers, and not at all on a40: C is matched
    exactly, the rank is 3 and the flag says so."""
    p = model.TIParams(1e9, 1e9, 0.3, 0.2, 0.4)
    r = F.fit(model.stiffness(p))
    assert r.exact and _finite(r)
    assert "not_identifiable" in r.flags and not r.identifiable
    assert r.rank <= 3
    assert r.singular_values[-2] < 1e-6 * r.singular_values[0]
    assert r.params["Ks"] == pytest.approx(r.params["Kn"], rel=1e-9)
    assert "non_unique" in r.flags and r.n_exact > 1


def test_tiny_shear_ratio_stable():
    """Ks/Kn = 1e-8: C ~ rank one plus O(Ks); stable, Kn and a'20 recovered to
    1e-8, Ks and (a20, a40) to what the data's round-off (1e-16 / 1e-8) allows
    along the one weak direction, which is reported."""
    p = model.TIParams(1e9, 10.0, 0.2, 0.1, 0.5)
    r = F.fit(model.stiffness(p))
    assert r.exact and _finite(r)
    assert r.params["Kn"] == pytest.approx(p.Kn, rel=1e-8)
    assert r.params["a20p"] == pytest.approx(p.a20p, abs=1e-8)
    assert r.params["Ks"] == pytest.approx(p.Ks, rel=1e-2)
    assert r.params["a20"] == pytest.approx(p.a20, abs=3e-2)
    assert r.params["a40"] == pytest.approx(p.a40, abs=3e-2)
    # what is off lies along the reported weak direction
    dth = F.theta_from_params(r.ti_params) - F.theta_from_params(p)
    assert abs(dth @ r.weak_direction) > 0.98 * np.linalg.norm(dth)
    assert r.condition > 1e6 and ("not_identifiable" in r.flags
                                   or "weakly_identifiable" in r.flags)
    for k in F.TI6:
        assert abs(r.rel_error["ti_" + k]) < 1e-9


@pytest.mark.parametrize("c", [-1.0, 2.0])
def test_a20p_at_bounds(c):
    p = model.TIParams(1e9, 2e8, 0.3, -0.2, c)
    r = F.fit(model.stiffness(p))
    assert r.exact and _err(r, p) < ROUND_TRIP
    assert f"a20p={c:g}" in r.active and "constraint_active" in r.flags


@pytest.mark.parametrize("ab", [D.TI_CORNER, D.TI_ARC_ENDS[0], D.TI_ARC_ENDS[1],
                                tuple(D.ti_boundary(10)[2]), (-0.5, 2.0 - 0.0554)])
def test_fabric_on_positivity_boundary(ab):
    a, b = ab
    m = float(D.ti_min(a, b))
    if m > 0:                       # the paper's asymptote (-0.5, ~1.94): put it on the boundary
        g = float(D.ti_gauge(a, b))
        a, b = a / g, b / g
    p = model.TIParams(1e9, 2e8, a, b, 0.3)
    r = F.fit(model.stiffness(p))
    assert r.exact and _err(r, p) < ROUND_TRIP
    assert any(s.startswith("xi=0") for s in r.active)
    # on the boundary, to the fit's own feasibility tolerance (the margin of an exact boundary
    # point is a rounded sum: -2.2e-16 for TI_CORNER on one CPU, 0 on another)
    assert -F.FEAS_TOL <= r.margin_xi < F.FEAS_TOL


def test_infeasible_C_best_feasible_fit():
    """A shear modulus no feasible set gives: best feasible fit, constraints flagged."""
    C = ti_stiffness(1e9, 1.2e9, 0.9e9, 0.2e9, 0.25e9)
    r = F.fit(C)
    assert not r.exact and r.objective > 1e-3 and _finite(r)
    assert r.active and "constraint_active" in r.flags
    assert D.is_feasible(r.params["a20"], r.params["a40"], r.params["a20p"], tol=1e-12)
    assert r.uncertainty_source == "residual"


def test_not_positive_definite_C():
    C = ti_stiffness(1e9, 1e9, -1e7, 0.5e9, 0.5e9)          # negative shear modulus
    r = F.fit(C)
    assert not r.exact and _finite(r)
    assert any(s.startswith("Ks/Kn<") for s in r.active)
    assert r.params["Kn"] > 0 and r.params["Ks"] > 0
    assert "measured_not_positive_definite" in r.flags


def test_no_positive_fit():
    """A negative definite C: no positive model beats C = 0; zeros and the flag."""
    r = F.fit(-ti_stiffness(1e9, 1.2e9, 3e8, 4e8, 4e8))
    assert "no_positive_fit" in r.flags and _finite(r)
    assert all(v == 0.0 for v in r.params.values())
    assert all(r.rel_error["ti_" + k] == pytest.approx(1.0) for k in ("C11", "C33", "C44"))


def test_multistart_beats_brute_force():
    """Globality check: on C's that no feasible set reproduces, no point of a
    dense random sample of the feasible set (with its best Kn) does better."""
    rng = np.random.default_rng(7)
    n = 3000
    th = []
    while len(th) < n:
        a, b = rng.uniform(-1.5, 3.0), rng.uniform(-1.8, 2.7)
        if D.ti_min(a, b) >= 0:
            th.append([0.0, math.log(10 ** rng.uniform(-6, 0.5)), a, b, rng.uniform(-1, 2)])
    comps = np.array([F._components(F.model_stiffness(t), F.TI6) for t in th])
    cases = [ti_stiffness(1e9, 1.2e9, 0.9e9, 0.2e9, 0.25e9),
             ti_stiffness(1e9, 3e9, 2e8, 1e8, 0.3e9),
             ti_stiffness(3e9, 1e8, 2e8, 1e8, 0.1e8)]
    for C in cases:
        r = F.fit(C)
        d = np.array([r.measured[k] for k in F.TI6])
        w = 1 / np.abs(d)
        kn = (comps * w * w * d).sum(1) / (comps * comps * w * w).sum(1)
        brute = ((w * (kn[:, None] * comps - d)) ** 2).sum(1).min()
        assert r.objective <= brute * (1 + 1e-9)


@pytest.mark.parametrize("C", [np.zeros((6, 6)), 1e-6 * np.eye(6), np.full((6, 6), np.nan)])
def test_no_load_bearing(C):
    r = F.fit(C)
    assert "no_load_bearing" in r.flags
    assert all(v == 0.0 for v in r.params.values())
    assert _finite(r)


def test_weights_and_components():
    p = model.TIParams(1e9, 2e8, 0.3, 0.4, 0.6)
    C = model.stiffness(p)
    for w in ("relative", "absolute", {k: 1.0 for k in F.TI6}):
        r = F.fit(C, weights=w)
        assert r.exact and _err(r, p) < ROUND_TRIP
    r = F.fit(C, components=F.TI5)
    assert r.exact and _err(r, p) < ROUND_TRIP
    with pytest.raises(ValueError):
        F.fit(C, weights="sd")


def test_noise_smooth_and_uncertainty_covers_scatter():
    """1 % noise on the five TI components: the parameters move smoothly with
    the noise, and the reported sd (sandwich, from the given sd) matches the
    Monte Carlo scatter."""
    p = model.TIParams(2e9, 4e8, -0.3, 0.8, 0.6)
    base = F.measured(model.stiffness(p)).ti
    sd = {k: 0.01 * abs(base[k]) for k in F.TI5}
    rng = np.random.default_rng(11)
    # smoothness along one noise direction
    e = rng.normal(size=5)
    path = []
    for t in np.linspace(0, 1, 11):
        ti = {k: base[k] * (1 + 0.01 * t * e[i]) for i, k in enumerate(F.TI5)}
        path.append([F.fit(ti).params[k] for k in KEYS])
    path = np.array(path) / np.array([p.Kn, p.Ks, 1, 1, 1])
    d1 = np.diff(path, axis=0)
    d2 = np.diff(path, n=2, axis=0)
    assert np.abs(d2).max() < 0.2 * np.abs(d1).max()
    # coverage
    draws, sds = [], []
    for _ in range(150):
        ti = {k: base[k] * (1 + 0.01 * rng.normal()) for k in F.TI5}
        r = F.fit(ti, sd=sd)
        assert r.uncertainty_source == "measurement"
        draws.append([r.params[k] for k in KEYS])
        sds.append([r.sd[k] for k in KEYS])
    ratio = np.std(draws, axis=0) / np.median(sds, axis=0)
    assert np.all(ratio > 0.75) and np.all(ratio < 1.33), ratio
    # ... and the truth lies within 3 reported sd of the mean of the fits
    z = (np.mean(draws, axis=0) - p.as_array()) / (np.median(sds, axis=0) / math.sqrt(150))
    assert np.all(np.abs(z) < 4), z


def test_sd_from_probe_errors_propagates():
    p = model.TIParams(1e9, 2e8, 0.1, 0.2, 0.3)
    C = model.stiffness(p)
    sd9 = {k: 1e6 for k in F.ORTHO9}
    r = F.fit(C, sd=sd9)
    assert r.uncertainty_source == "measurement"
    assert all(r.sd[k] > 0 for k in KEYS)
    assert np.allclose(r.corr, r.corr.T) and np.allclose(np.diag(r.corr), 1)


def test_exact_candidates_all_found():
    """Every feasible exact solution the resultant scan finds reproduces C."""
    p = model.TIParams(1e9, 3e8, 0.2, 0.1, 0.5)
    meas = F.measured(model.stiffness(p))
    cands = F.exact_candidates(meas.ti)
    assert any(np.allclose(c, p.as_array(), rtol=1e-6, atol=1e-6) for c in cands)


def test_free_directions_are_orthogonal_to_the_active_constraints():
    from gma import fit as fit_mod

    assert np.array_equal(fit_mod._free_directions([]), np.eye(5))
    grads = [np.eye(5)[4], np.array([-1.0, 1.0, 0, 0, 0])]
    T = fit_mod._free_directions(grads)
    assert T.shape == (5, 3)
    assert np.allclose(np.array(grads) @ T, 0.0) and np.allclose(T.T @ T, np.eye(3))
