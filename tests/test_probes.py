"""gma.probes: C_ij from probe energies against synthetic energies with known C."""
from __future__ import annotations

import itertools

import numpy as np
import pandas as pd
import pytest

from gma import probes
from gma.conventions import PROBE_SETS, STRAIN_COLUMNS
from gma.probes import (ORTHO9, FULL21, TaylorEnergy, magnitude_error_curve, random_network,
                        stiffness_from_probes, synthetic_rows)

# Exact recovery of a pure quadratic energy: the solve is a 9x9 (or 21) system
# of condition ~10 on energies of relative size h^2 C / W0; what is left is
# the round-off of E - E0 (1e-16 E0 / (h^2 C)), far below this.
EXACT = 1e-10
H = 1e-4
V = 2.0e-6


def _spd(rng, n=6, scale=1e9):
    a = rng.normal(size=(n, n))
    return scale * (a @ a.T / n + np.eye(n))


def _ortho_C(rng):
    C = np.zeros((6, 6))
    C[:3, :3] = _spd(rng, 3)
    C[3:, 3:] = np.diag(rng.uniform(0.2e9, 1e9, 3))
    return C


def _sigma(rng, shear=True):
    s = rng.uniform(1e6, 5e6, 6)
    if not shear:
        s[3:] = 0.0
    else:
        s[3:] *= 0.1
    return s


def _sym3(rng, scale):
    t = rng.normal(size=(6, 6, 6)) * scale
    return sum(t.transpose(p) for p in
               [(0, 1, 2), (0, 2, 1), (1, 0, 2), (1, 2, 0), (2, 0, 1), (2, 1, 0)]) / 6


def _energy(C, sigma, T3=None, E0=1.0):
    return TaylorEnergy(E0=E0, V=V, sigma=sigma, C=C, T3=T3)


def _ortho_vec(res):
    return np.array([res.components[k] for k in ORTHO9])


def _ref_vec(C):
    return np.array([C[i, j] for i, j in probes._ORTHO9_IJ])


@pytest.mark.parametrize("scheme", ["one-sided", "central", "lstsq"])
def test_orthotropic_quadratic_exact(scheme):
    rng = np.random.default_rng(1)
    C, sig = _ortho_C(rng), _sigma(rng)
    en = _energy(C, sig)
    rows, E0 = synthetic_rows(en, "paper9", H, "one-sided" if scheme == "one-sided" else "central")
    res = stiffness_from_probes(rows, E0, V, sigma=sig, scheme=scheme)
    ref = _ref_vec(C)
    assert np.max(np.abs(_ortho_vec(res) - ref)) / np.abs(ref).max() < EXACT
    assert res.unknowns == ORTHO9
    assert np.allclose(res.C, C, rtol=0, atol=EXACT * np.abs(C).max())
    assert res.flags == ()
    assert np.isfinite(res.condition) and res.condition < 100


def test_central_stress_by_product_matches_wall():
    rng = np.random.default_rng(2)
    C, sig = _ortho_C(rng), _sigma(rng)
    rows, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "central")
    res = stiffness_from_probes(rows, E0, V, sigma=sig)           # auto: central
    assert res.scheme == "central" and res.sigma_source == "probes"
    assert res.sigma_known.all()
    assert np.allclose(res.sigma, sig, rtol=1e-9)
    assert res.sigma_mismatch < 1e-9
    # Without a wall stress it still works (sigma is a by-product).
    res2 = stiffness_from_probes(rows, E0, V)
    assert np.allclose(_ortho_vec(res2), _ortho_vec(res), rtol=1e-12)
    # A wall stress off by 10 %: flagged.
    res3 = stiffness_from_probes(rows, E0, V, sigma=1.1 * sig)
    assert "stress_mismatch" in res3.flags


def test_lstsq_without_sigma_is_central():
    rng = np.random.default_rng(3)
    C, sig = _ortho_C(rng), _sigma(rng)
    rows, E0 = synthetic_rows(_energy(C, sig, _sym3(rng, 1e11)), "paper9", 1e-3, "central")
    a = stiffness_from_probes(rows, E0, V, scheme="central")
    b = stiffness_from_probes(rows, E0, V, scheme="lstsq")
    assert np.allclose(_ortho_vec(a), _ortho_vec(b), rtol=1e-11)
    assert np.allclose(a.sigma, b.sigma, rtol=1e-11)


def test_shear_factors_by_hand():
    """de23 = h: sigma:de = 2 sigma23 h and de:C:de = 4 C2323 h^2."""
    C44, s23, E0 = 3.0e8, 2.0e6, 1.0
    rows = []
    for name, unit in PROBE_SETS["paper9"]:
        de = H * np.asarray(unit)
        dW = 2 * s23 * de[3] + 0.5 * 4 * C44 * de[3] ** 2 + 0.5 * 1e9 * (de[:3] ** 2).sum()
        rows.append({"probe": name, "sign": 1, **dict(zip(STRAIN_COLUMNS, de)),
                     "energy": E0 + V * dW, "flag": ""})
    res = stiffness_from_probes(rows, E0, V, sigma=[0, 0, 0, s23, 0, 0], scheme="one-sided")
    assert res.components["C44"] == pytest.approx(C44, rel=1e-9)
    assert res.components["C11"] == pytest.approx(1e9, rel=1e-9)
    assert abs(res.components["C55"]) < 1e-9 * C44
    assert res.ti["C44"] == pytest.approx(C44 / 2, rel=1e-9)   # (C44 + C55) / 2


@pytest.mark.parametrize("scheme", ["central", "lstsq"])
def test_full_anisotropic_21(scheme):
    rng = np.random.default_rng(4)
    C, sig = _spd(rng), _sigma(rng)
    rows, E0 = synthetic_rows(_energy(C, sig), "full21", H, "central")
    res = stiffness_from_probes(rows, E0, V, sigma=sig, scheme=scheme)
    assert res.unknowns == FULL21
    assert np.max(np.abs(res.C - C)) / np.abs(C).max() < EXACT
    assert len(res.full) == 21
    # Asked for the nine only: an over-determined least-squares fit with
    # residuals (C is not orthotropic), so a residual error estimate > 0.
    r9 = stiffness_from_probes(rows, E0, V, sigma=sig, scheme=scheme, unknowns="ortho9")
    assert r9.unknowns == ORTHO9 and r9.n_equations > 9
    assert all(r9.error_parts["residual"][k] > 0 for k in ORTHO9)


def test_one_sided_full21_overdetermined_lstsq():
    rng = np.random.default_rng(5)
    C, sig = _spd(rng), _sigma(rng)
    rows, E0 = synthetic_rows(_energy(C, sig), "full21", H, "one-sided")
    res = stiffness_from_probes(rows, E0, V, sigma=sig, scheme="lstsq")
    assert res.unknowns == FULL21
    assert np.max(np.abs(res.C - C)) / np.abs(C).max() < EXACT


def test_cubic_biases_one_sided_not_central():
    rng = np.random.default_rng(6)
    C, sig = _ortho_C(rng), _sigma(rng)
    en = _energy(C, sig, _sym3(rng, 3e10))
    ref = _ref_vec(C)
    errs = {}
    for h in (1e-3, 5e-4):
        rows, E0 = synthetic_rows(en, "paper9", h, "central")
        one = stiffness_from_probes(rows, E0, V, sigma=sig, scheme="one-sided")
        cen = stiffness_from_probes(rows, E0, V, sigma=sig, scheme="central")
        e_one = np.abs(_ortho_vec(one) - ref)
        e_cen = np.abs(_ortho_vec(cen) - ref)
        assert np.max(e_cen) / np.abs(ref).max() < EXACT          # cubic cancels exactly
        assert np.max(e_one) / np.abs(ref).max() > 1e-3            # one-sided is biased
        # The asymmetry estimate is that bias (exact for a cubic energy).
        est = np.array([one.error_parts["third_order"][k] for k in ORTHO9])
        assert np.allclose(est, e_one, rtol=1e-6, atol=1e-9 * np.abs(ref).max())
        errs[h] = e_one
    # ... and the bias is O(h).
    assert np.allclose(errs[1e-3] / errs[5e-4], 2.0, rtol=1e-6)


def test_rearrangement_flags():
    rng = np.random.default_rng(7)
    C, sig = _ortho_C(rng), _sigma(rng, shear=False)
    rows, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "central")
    assert "rearrangement" not in stiffness_from_probes(rows, E0, V, sigma=sig).flags
    # An energy drop on the -h side of '11' (a contact network that gave way).
    bad = [dict(r) for r in rows]
    k = next(i for i, r in enumerate(bad) if r["probe"] == "11" and r["sign"] == -1)
    q = (bad[k]["energy"] - E0) + (bad[k - 1]["energy"] - E0)
    bad[k]["energy"] -= 2 * q
    res = stiffness_from_probes(bad, E0, V, sigma=sig)
    assert "rearrangement" in res.flags
    assert any("energy drop" in n for n in res.notes)
    # Without the wall stress the odd parts still give it away.
    assert "rearrangement" in stiffness_from_probes(bad, E0, V).flags
    # A milder asymmetry: q+ and q- differ by a factor 3.
    mild = [dict(r) for r in rows]
    mild[k]["energy"] -= 0.5 * q
    assert "rearrangement" in stiffness_from_probes(mild, E0, V, sigma=sig).flags
    # One-sided: the energy falls below the linear term.
    one = [dict(r) for r in rows if r["sign"] == 1]
    j = next(i for i, r in enumerate(one) if r["probe"] == "33")
    one[j]["energy"] = E0 + V * (sig[2] * H) - 1e-3 * V * C[2, 2] * H ** 2
    assert "rearrangement" in stiffness_from_probes(one, E0, V, sigma=sig,
                                                    scheme="one-sided").flags


def test_engine_flags_propagate():
    rng = np.random.default_rng(8)
    C, sig = _ortho_C(rng), _sigma(rng)
    rows, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "central")
    rows[3]["flag"] = "not_converged"
    assert "probe:not_converged" in stiffness_from_probes(rows, E0, V).flags


# --- checks that could not be done are flagged ---------------------------------------------

SKIP_FLAGS = ("central_incomplete", "third_order_unestimated", "rearrangement_unchecked")


def _central_rows_without(name, sign, seed=12):
    """A central paper9 record of a quadratic energy with the row (name, sign) left out."""
    rng = np.random.default_rng(seed)
    C, sig = _ortho_C(rng), _sigma(rng)
    rows, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "central")
    kept = [dict(r) for r in rows if not (r["probe"] == name and r["sign"] == sign)]
    assert len(kept) == len(rows) - 1
    return kept, E0, C, sig


def test_complete_and_one_sided_records_raise_no_skip_flag():
    rng = np.random.default_rng(13)
    C, sig = _ortho_C(rng), _sigma(rng)
    for kind in ("central", "one-sided"):
        rows, E0 = synthetic_rows(_energy(C, sig), "paper9", H, kind)
        res = stiffness_from_probes(rows, E0, V, sigma=sig)          # scheme chosen: auto
        assert res.scheme == kind
        assert not set(SKIP_FLAGS) & set(res.flags), (kind, res.flags)


def test_central_record_with_a_missing_row_is_flagged_one_sided():
    rows, E0, C, sig = _central_rows_without("22", -1)
    res = stiffness_from_probes(rows, E0, V, sigma=sig)
    assert res.scheme == "one-sided"
    assert "central_incomplete" in res.flags
    assert any("evaluated one-sided" in n and "'22'" in n for n in res.notes)
    # the estimate itself is still right (a quadratic energy: one-sided is exact)
    assert np.max(np.abs(_ortho_vec(res) - _ref_vec(C))) / np.abs(C).max() < EXACT
    # without a stress the one-sided scheme cannot run: an error, not a silent answer
    with pytest.raises(ValueError, match="needs sigma"):
        stiffness_from_probes(rows, E0, V)


def test_third_order_part_missing_is_flagged():
    # eight '-' rows cannot determine nine components: no C- to compare C+ with
    rows, E0, _, sig = _central_rows_without("33", -1)
    for scheme in (None, "lstsq"):
        res = stiffness_from_probes(rows, E0, V, sigma=sig, scheme=scheme)
        assert "third_order_unestimated" in res.flags, scheme
        assert not any(res.error_parts["third_order"].values())
        assert any("third-order error not estimated" in n for n in res.notes)
    # the scheme was asked for, so no fallback is flagged
    assert "central_incomplete" not in stiffness_from_probes(rows, E0, V, sigma=sig,
                                                             scheme="lstsq").flags
    # complete pairs with a cubic energy: the part is there and not flagged
    rng = np.random.default_rng(14)
    C, sig = _ortho_C(rng), _sigma(rng)
    full, E0 = synthetic_rows(_energy(C, sig, _sym3(rng, 3e10)), "paper9", 1e-3, "central")
    res = stiffness_from_probes(full, E0, V, sigma=sig, scheme="lstsq")
    assert "third_order_unestimated" not in res.flags
    assert all(v > 0 for v in res.error_parts["third_order"].values())


def test_rearrangement_unchecked_names_the_unpaired_probe():
    rows, E0, _, sig = _central_rows_without("13", 1)
    for scheme, s in ((None, sig), ("lstsq", sig), ("lstsq", None)):
        res = stiffness_from_probes(rows, E0, V, sigma=s, scheme=scheme)
        assert "rearrangement_unchecked" in res.flags, (scheme, s)
        assert "rearrangement" not in res.flags
        assert any("no +/- pair test for probe(s) 13 " in n for n in res.notes), res.notes


def test_rearrangement_on_the_complete_pairs_of_an_incomplete_record():
    """A drop on the '-' side of '11' is found although '22' lacks its '-' row (the pair test
    runs on the complete pairs; before, a missing row skipped it)."""
    rows, E0, _, sig = _central_rows_without("22", -1)
    k = next(i for i, r in enumerate(rows) if r["probe"] == "11" and r["sign"] == -1)
    kp = next(i for i, r in enumerate(rows) if r["probe"] == "11" and r["sign"] == 1)
    q = (rows[k]["energy"] - E0) + (rows[kp]["energy"] - E0)
    rows[k]["energy"] -= 2 * q
    for scheme, s in ((None, sig), ("lstsq", sig), ("lstsq", None)):
        res = stiffness_from_probes(rows, E0, V, sigma=s, scheme=scheme)
        assert "rearrangement" in res.flags, (scheme, s)
        assert "rearrangement_unchecked" in res.flags
        assert any("energy drop" in n and "11" in n for n in res.notes)


def test_rearrangement_test_that_cannot_run_is_flagged():
    rng = np.random.default_rng(15)
    C, sig = _ortho_C(rng), _sigma(rng)
    # '+' rows only at two magnitudes (which separate sigma from C) and no stress (lstsq solves
    # for it): no pair, and no given linear term to test against
    plus, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "one-sided")
    plus += synthetic_rows(_energy(C, sig), "paper9", 2 * H, "one-sided")[0]
    res = stiffness_from_probes(plus, E0, V, scheme="lstsq", unknowns="ortho9")
    assert np.max(np.abs(_ortho_vec(res) - _ref_vec(C))) / np.abs(C).max() < EXACT
    assert "rank_deficient" not in res.flags
    assert "rearrangement_unchecked" in res.flags
    assert any("no rearrangement test: one sign only" in n for n in res.notes), res.notes
    # the same rows with the wall stress: the drop below the linear term is tested
    assert "rearrangement_unchecked" not in stiffness_from_probes(
        plus, E0, V, sigma=sig, scheme="lstsq", unknowns="ortho9").flags
    # complete pairs, no stress, single probes only: the drop is tested, the asymmetry is not
    rows, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "central")
    singles = [r for r in rows if "+" not in r["probe"]]
    res = stiffness_from_probes(singles, E0, V, scheme="central", unknowns="ortho9")
    assert "rearrangement_unchecked" in res.flags
    assert any("no asymmetry test" in n for n in res.notes), res.notes
    # with the pair probes the asymmetry is tested: nothing to flag
    assert not set(SKIP_FLAGS) & set(stiffness_from_probes(rows, E0, V).flags)


def test_skip_flags_reach_the_fit_table():
    """A central record with a missing row: the fit row says it was evaluated one-sided and
    which rearrangement test did not run (fit.csv 'flags', shown by the report)."""
    from gma.fitrun import fit_row

    rows, E0, C, sig = _central_rows_without("22", -1)
    step = {"step": 7, "eps33": 0.2, "rel_density": 0.7, "energy": E0, "volume": V,
            "sigma11": sig[0], "sigma22": sig[1], "sigma33": sig[2]}
    row, _ = fit_row(step, pd.DataFrame(rows), scheme="central")
    flags = row["flags"].split(";")
    assert "central_incomplete" in flags and "rearrangement_unchecked" in flags, flags
    assert row["probe_scheme"] == "one-sided"
    full, E0 = synthetic_rows(_energy(C, sig), "paper9", H, "central")
    row, _ = fit_row(dict(step, energy=E0), pd.DataFrame(full), scheme="central")
    assert not set(SKIP_FLAGS) & set(row["flags"].split(";")), row["flags"]
    assert row["probe_scheme"] == "central"
    # every '-' row lost: the central scheme is refused outright and the point stands on the
    # '+' rows; the fit row says so as well
    plus = [dict(r) for r in full if r["sign"] == 1]
    row, notes = fit_row(dict(step, energy=E0), pd.DataFrame(plus), scheme="central")
    assert row["probe_scheme"] == "one-sided"
    assert "central_incomplete" in row["flags"].split(";"), (row["flags"], notes)


@pytest.mark.parametrize("E0", [0.0, 1e-30])
def test_unjammed_no_load_bearing(E0):
    rows, _ = synthetic_rows(_energy(np.zeros((6, 6)), np.zeros(6), E0=E0), "paper9", H,
                             "central")
    res = stiffness_from_probes(rows, E0, V, sigma=np.zeros(3))
    assert "no_load_bearing" in res.flags
    assert not res.C.any()
    vals = (list(res.components.values()) + list(res.ti.values()) + list(res.error.values())
            + [res.symmetry_defect, res.sigma_mismatch])
    assert np.all(np.isfinite(vals)) and not np.any(vals)


def test_normal6_determines_normal_part():
    rng = np.random.default_rng(9)
    C, sig = _ortho_C(rng), _sigma(rng, shear=False)
    rows, E0 = synthetic_rows(_energy(C, sig), "normal6", H, "central")
    res = stiffness_from_probes(rows, E0, V, sigma=sig)
    for k in ("C11", "C22", "C33", "C12", "C13", "C23"):
        i, j = int(k[1]) - 1, int(k[2]) - 1
        assert res.components[k] == pytest.approx(C[i, j], rel=EXACT)
    assert res.components["C44"] == 0.0
    assert list(res.sigma_known) == [True] * 3 + [False] * 3
    assert "rank_deficient" not in res.flags
    assert any("not excited" in n for n in res.notes)


def test_noise_error_part_matches_scatter():
    """The noise part of the error is the sd of C over noise draws."""
    rng = np.random.default_rng(10)
    C, sig = _ortho_C(rng), _sigma(rng)
    en = _energy(C, sig)
    noise = 1e-9
    draws = []
    for seed in range(300):
        rows, E0 = synthetic_rows(en, "paper9", H, "central", noise=noise, rng=seed)
        draws.append(_ortho_vec(stiffness_from_probes(rows, E0, V, energy_noise=noise)))
    sd = np.std(draws, axis=0)
    est = np.array([stiffness_from_probes(rows, E0, V, energy_noise=noise)
                    .error_parts["noise"][k] for k in ORTHO9])
    assert np.allclose(sd, est, rtol=0.2)


# --- the magnitude study -----------------------------------------------------------

def test_magnitude_curve_interior_minimum_and_default():
    """Default assumptions (docs/notes_fit.md): central scheme, energy noise sd
    1e-10 E0 (a YADE-like relaxation), the synthetic Hertz network at mean
    overlap strain 1e-2.  The minimum is interior and h = 1e-4 is within
    a factor 1.5 of the best error."""
    curve = magnitude_error_curve()
    k = int(np.argmin(curve.error))
    assert 0 < k < len(curve.magnitudes) - 1
    assert curve.error[0] > 10 * curve.best_error            # round-off side
    assert curve.error[-1] > 10 * curve.best_error           # truncation side
    assert curve.noise == 1e-10 and curve.scheme == "central"
    assert curve.ratio_at(1e-4) < 1.5
    assert np.all(np.isfinite(curve.error))


def test_magnitude_curve_slopes_smooth_energy():
    """Truncation ~ h (one-sided), ~ h^2 (central); round-off ~ 1/h^2."""
    rng = np.random.default_rng(11)
    C, sig = _ortho_C(rng), _sigma(rng)
    T4 = rng.normal(size=(6,) * 4) * 1e13
    T4 = sum(T4.transpose(p) for p in itertools.permutations(range(4))) / 24
    # A polynomial energy: the central error is exactly O(h^2), the
    # one-sided one O(h) + O(h^2) (T3 chosen to dominate).
    en = TaylorEnergy(E0=1e-3, V=V, sigma=sig, C=C, T3=_sym3(rng, 1e12), T4=T4)
    hs = np.logspace(-5, -3, 5)
    for scheme, order in (("one-sided", 1), ("central", 2)):
        c = magnitude_error_curve(hs, energy=en, scheme=scheme, noise=1e-10)
        s_t = np.polyfit(np.log(hs), np.log(c.truncation), 1)[0]
        s_r = np.polyfit(np.log(hs), np.log(c.roundoff), 1)[0]
        assert s_t == pytest.approx(order, abs=0.05)
        assert s_r == pytest.approx(-2, abs=1e-6)


def test_magnitude_curve_monte_carlo_agrees():
    net = random_network(n_contacts=500, seed=3)
    hs = np.array([1e-6, 1e-5, 1e-4])
    a = magnitude_error_curve(hs, energy=net, n_samples=200, seed=1)
    assert np.allclose(a.mc_error, a.error, rtol=0.25)
    u = magnitude_error_curve(hs, energy=net, noise_model="uniform", n_samples=200, seed=2)
    assert np.allclose(u.mc_error, u.error, rtol=0.25)

    def spiky(rng, E, E0):          # user noise model: Monte Carlo only
        return E + 1e-10 * E0 * rng.standard_t(5, size=E.shape), E0
    s = magnitude_error_curve(hs, energy=net, noise_model=spiky, n_samples=50)
    assert np.array_equal(s.error, s.mc_error) and np.all(np.isfinite(s.error))


def test_network_derivatives_consistent():
    """The analytic sigma and C of the synthetic network against finite differences."""
    net = random_network(n_contacts=300, eps_c=1e-2, seed=5)
    h = 1e-6
    rng = np.random.default_rng(0)
    for _ in range(3):
        u = rng.normal(size=6)
        g = probes.engineering(u)
        Ep, Em, E0 = net.energy(h * u)[0], net.energy(-h * u)[0], net.E0
        assert (Ep - Em) / (2 * h) / net.V == pytest.approx(g @ net.sigma, rel=1e-6)
        assert (Ep + Em - 2 * E0) / h ** 2 / net.V == pytest.approx(g @ net.C @ g, rel=1e-4)


def test_scheme_choice_falls_back_to_one_sided_and_says_why():
    rows, _ = synthetic_rows(random_network(200, seed=1), "paper9", 1e-4, "central")
    flags, notes = [], []
    data = probes.ProbeData.from_rows(rows)
    assert probes._choose_scheme(data, None, flags, notes) == "central" and not flags
    cut = probes.ProbeData.from_rows(rows[:-1])
    assert probes._choose_scheme(cut, None, flags, notes) == "one-sided"
    assert flags == ["central_incomplete"] and notes[0].startswith("evaluated one-sided")
    with pytest.raises(ValueError):
        probes._choose_scheme(data, "two-sided", [], [])


def test_energy_drop_is_noted_only_beyond_the_noise_of_its_energies():
    rows, E0 = synthetic_rows(random_network(200, seed=1), "paper9", 1e-4, "central")
    data = probes.ProbeData.from_rows(rows)
    ev = probes._Evaluation(data, E0, 1.0, None, np.zeros(6, bool), "central", noise_sd=1.0)
    rows_idx = np.arange(2)
    limit = ev.tol_E * np.sqrt(6.0)
    assert not probes._energy_drop(ev, np.array([-0.99 * limit, 0.0]), rows_idx, 6.0, "drop ")
    assert ev.notes == []
    assert probes._energy_drop(ev, np.array([0.0, -1.01 * limit]), rows_idx, 6.0, "drop ")
    assert ev.notes == ["drop " + data.names[1]]
